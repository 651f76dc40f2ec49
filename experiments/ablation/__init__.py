"""The model-fidelity ablation on ``paper-train``: which model do rollouts trust?

``python -m experiments.ablation`` (`__main__`) runs it. `design`: its cells, the
baseline and the selection rule, fixed before any run; `study`: its config, CLI, output
directory and the cells' runs, checkpointed and resumable; `report`: ``ablation.md``
and the rule's decision, a pure function of the checkpoint."""
