"""The headroom study: how much could any controller of K gain over the best schedule,
measured by forking real runs (`rlmeta.forking`).

    python -m experiments.headroom --env acrobot --out runs/headroom-acrobot-pilot \\
        --decisions 5 --runs 16 --replicates 4                   # a pilot at one decision
    python -m experiments.headroom --env acrobot --pilot runs/headroom-acrobot-pilot \\
        --stage prepare                                           # the design, recorded
    python -m experiments.headroom --env acrobot --pilot runs/headroom-acrobot-pilot
    python -m experiments.headroom --env gymnax:CartPole-v1 --preset smoke --schedule K=16

N base runs of the schedule (default the env's best in Table 1: Acrobot INC-DEC,
MountainCar K=32) on the env's training split (``paper-train``: META's training env; or
``--split test``), seeds no study uses (`HEADROOM_SEED`). At each decision of
``--decisions`` every run is forked into each K of the set (default `rollout_length_set`:
0, 8, 32 and the schedule's own K, 16 and then 2 added up to four) for that one phase,
``--replicates`` continuation keys each (with ``--common-random-numbers``, the same keys
for every K of a run); after it each branch follows the schedule to the end and is
scored as a study scores a run (its final greedy evaluation). `analysis` turns the
scores into the answers per decision (a-e: mean effect of each K, the state's share of
the outcome, heterogeneity, the cross-fitted oracle gain, the cross-fitted feature
gain), `study` runs the forks (checkpointed after every batch, locked, fingerprinted,
resumable; ``--stage status``), and `report` writes ``headroom.md`` / ``headroom.json``.

With ``--pilot DIR`` the runs and replicates come from the power rule
(`study.design_from_pilot`) applied to a pilot's noise, and config.json records the
pilot's noise, the power calculation and the rule before the first main fork
(``--stage prepare`` stops there, so the record can be committed first).
"""
