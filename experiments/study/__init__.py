"""The study harness: how any study runs, whatever question it answers.

`config` (`StudyConfig`, its checks and identity) and `presets`; `cli` (parsing that
refuses in one line, exit statuses, the orchestrators' CLI); `output` (the output
directory and its record, config.json), `lock` (one process per directory),
`fingerprint` (the code and the machine), `resume` (what is left, and whether this code
may compute it); `checkpoint` (atomic, one generation back) and `records` (a batch's
per-run records); `stages` (train, evaluate, report, status: driven by
`experiments.run`); `report` (Table 1, statistics, figures: a pure function of the
checkpoints). The campaigns beside it (`experiments.run`, `experiments.ablation`,
`experiments.probe`, `experiments.screen`, `experiments.population`,
`experiments.testbed`, `experiments.headroom`) import it; it imports none of them."""
