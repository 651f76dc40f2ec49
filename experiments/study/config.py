"""What a study is: `StudyConfig`, the checks every StudyConfig passes, its identity.

`StudyConfig` is the whole study's configuration (the CLI's options, `experiments.run`);
its ``__post_init__`` calls `validate`, so no invalid one can be built. `study_env` builds
a split's env from it. `identity` is what a study records as the fields that define its
results, and `identity_differences` compares a recorded identity with a config (on resume).
The presets' values are in `experiments.study.presets`.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Literal

# The config classes are needed for --help and validation; nothing is compiled for them.
from rlmeta import config_checks as cc
from rlmeta.dyna import DynaConfig
from rlmeta.meta import MetaConfig

APPROACHES = ("K=0", "K=16", "K=32", "DEC", "INC", "INC-DEC", "META")
Approach = Literal["K=0", "K=16", "K=32", "DEC", "INC", "INC-DEC", "META"]
ENVS = ("mountaincar", "acrobot")
PRESETS = ("paper", "paper-literal", "small", "smoke")
PAPER_PRESETS = ("paper", "paper-literal")  # the full protocol, our envs only


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """One study: metareasoner training, evaluation of every approach, report."""

    env: str = "acrobot"
    """Environment: mountaincar or acrobot (trained on its paper-train preset, scored on
    paper-test), or gymnax:<id> for a gymnax env with discrete actions and a flat
    observation (Acrobot-v1, CartPole-v1, MountainCar-v0, ...; trained and scored on
    gymnax's default params, changed by --train-env-params / --test-env-params). What
    each env declares for the model-fidelity options: ours declare their observation
    structure and goal test; a gymnax env declares its observation space's bounds, for
    Acrobot-v1 also its (cos, sin) pairs and for MountainCar-v0 its left wall, but no goal
    test, so --dyna.known-termination is refused there. config.json records it."""
    preset: Literal["paper", "paper-literal", "small", "smoke"] = "paper"
    """Defaults: paper (full protocol, with the model variant the ablation picked:
    rlmeta.dyna.PAPER_MODEL_VARIANT; our envs only), paper-literal (full protocol with the
    paper's literal model), small (~20-25 min on 2 cores; the default for a gymnax env),
    smoke (~1-2 min). A gymnax env's presets scale with its episode step limit."""
    train_env_params: tuple[str, ...] = ()
    """Overrides of the training env's params, NAME=VALUE ... (e.g. gravity=9.8)."""
    test_env_params: tuple[str, ...] = ()
    """Overrides of the test env's params, NAME=VALUE ... (e.g. gravity=12.0 masspole=0.2)."""
    out: str | None = None
    """Results directory (default: runs/<env>-<preset>; the paper presets': see the
    function `output_dir`)."""
    stage: Literal["all", "train", "evaluate", "report", "status"] = "all"
    """Which stage(s) to run; ``status`` prints the progress of the study in --out and
    changes nothing (also while the study runs)."""
    seed: int = 0
    """Master seed: meta-training runs, the metareasoner, and the evaluation runs."""
    meta_episodes: int = 2000
    """Meta-episodes (inner runs) of metareasoner training; a multiple of meta.batch-size."""
    eval_runs: int = 100
    """Inner runs per approach on paper-test; a multiple of eval-batch-size."""
    eval_batch_size: int = 50
    """Inner runs evaluated together (one vmapped batch, one checkpoint)."""
    approaches: tuple[Approach, ...] = APPROACHES
    """Approaches to score (the paper's Table 1 columns)."""
    progress: bool = True
    """Show progress bars."""
    coordinator_address: str | None = None
    """Multi-host runs: host:port of process 0 (jax.distributed; see docs/scaling.md)."""
    num_processes: int = 1
    """Multi-host runs: number of processes (one per host), all with the same options."""
    process_id: int = 0
    """Multi-host runs: this process's index in [0, num-processes)."""
    dyna: DynaConfig = DynaConfig()
    """The inner Dyna-DQN run."""
    meta: MetaConfig = MetaConfig()
    """The metareasoner."""
    compare_to: str | None = None
    """After the report, compare this study's final scores with another study's (its
    results directory), approach by approach, then META's K schedules and the
    meta-training of both: comparison.md / .json here. E.g. the same evaluation at two
    revisions of the code, or two meta-batch sizes (docs/studies.md)."""
    allow_code_change: bool = False
    """Resume a study although rlmeta/, experiments/ or jax changed since it started; the
    change is recorded in its config.json (docs/studies.md)."""

    def __post_init__(self):
        for name in ("meta_episodes", "eval_runs", "eval_batch_size", "num_processes"):
            cc.check_count(name, getattr(self, name))
        cc.check_count("process_id", self.process_id, 0)
        cc.check_count("seed", self.seed, 0, MAX_SEED)
        validate(self)


# Fields that do not change results: a resumed command may differ in these.
_NOT_IDENTITY = ("out", "stage", "progress", "coordinator_address", "num_processes",
                 "process_id", "allow_code_change", "compare_to")
# Recorded but not compared on resume: a preset is only a set of defaults, and the fields
# it sets are compared (so --preset paper-literal resumes runs/<env>-paper, recorded under
# the paper preset before that preset had a model variant).
_DEFAULTS_ONLY = ("preset",)
# Evaluation keys use seed + study.EVAL_SEED_OFFSET (1_000_003), and jax.random.PRNGKey
# keeps 32 bits of a seed: larger seeds would repeat smaller ones.
MAX_SEED = 2**32 - 1 - 1_000_003


def check_gymnax_preset(env: str, preset: str) -> None:
    """ValueError for the paper preset on a gymnax env (it has small and smoke only)."""
    if preset in PAPER_PRESETS:
        raise ValueError(f"the paper preset is the paper's protocol for mountaincar and "
                         f"acrobot only; use --preset small or smoke for {env}")


def validate(config: StudyConfig) -> None:
    """Raise ValueError (one line) for a config no study can run.

    The checks that involve several fields or only matter for a study (each field's own
    range is checked by its dataclass's ``__post_init__``). `StudyConfig.__post_init__`
    calls it, so no invalid StudyConfig can be built.
    """
    check_env(config)
    # A learning rate of 0 is a valid DQNConfig (a frozen network) but learns nothing.
    cc.check_positive("dyna.dqn.learning_rate", config.dyna.dqn.learning_rate)
    cc.check_positive("meta.dqn.learning_rate", config.meta.dqn.learning_rate)
    if config.meta_episodes % config.meta.batch_size:
        raise ValueError(f"meta-episodes ({config.meta_episodes}) must be a multiple of "
                         f"meta.batch-size ({config.meta.batch_size})")
    if config.eval_runs % config.eval_batch_size:
        raise ValueError(f"eval-runs ({config.eval_runs}) must be a multiple of "
                         f"eval-batch-size ({config.eval_batch_size})")
    if not config.approaches or len(set(config.approaches)) != len(config.approaches):
        raise ValueError("approaches must be a non-empty list without repeats")
    if config.num_processes < 1 or not 0 <= config.process_id < config.num_processes:
        raise ValueError(f"need 0 <= process-id < num-processes, got {config.process_id} "
                         f"and {config.num_processes}")
    if config.num_processes > 1 and not config.coordinator_address:
        raise ValueError("num-processes > 1 needs --coordinator-address host:port")
    for name, size in (("meta.batch-size", config.meta.batch_size),
                       ("eval-batch-size", config.eval_batch_size)):
        if size % config.num_processes:
            raise ValueError(f"{name} ({size}) must be a multiple of num-processes "
                             f"({config.num_processes}): every process runs a part of a batch")
    population = config.meta.population
    if config.meta.members_in_parallel > population:
        raise ValueError(f"meta.members_in_parallel ({config.meta.members_in_parallel}) "
                         f"must be at most meta.population ({population})")
    if config.seed + population - 1 > MAX_SEED:
        raise ValueError(f"seed + meta.population - 1 must be at most {MAX_SEED} (member s "
                         f"draws the streams of seed + s), got {config.seed + population - 1}")
    if population > 1 and "META" in config.approaches and config.stage in (
            "all", "evaluate", "report"):
        raise ValueError(f"meta.population {population}: a population is meta-trained "
                         "here (--stage train, or --stage status); its members are scored "
                         "with python -m tools.meta_probe")
    # The metareasoner keeps every meta-transition (one per decision) of its training.
    needed = config.meta_episodes * config.dyna.num_phases
    if config.meta.replay_capacity < needed:
        raise ValueError(
            f"meta.replay_capacity ({config.meta.replay_capacity}) must hold every "
            f"meta-transition: >= meta_episodes x dyna.num_phases (dyna.total_steps / "
            f"dyna.phase_steps) = {config.meta_episodes} x {config.dyna.num_phases} = "
            f"{needed} (--meta.replay-capacity {needed})")


def study_env(config: StudyConfig, split: str):
    """``(env, params)`` of the study's ``split`` ("train" or "test"): the env's study
    preset (`rlmeta.envs.study_presets`) with that split's params overrides."""
    from rlmeta.envs import make, override, study_presets

    train, test = study_presets(config.env)
    env, params = make(config.env, train if split == "train" else test)
    changes = config.train_env_params if split == "train" else config.test_env_params
    try:
        return env, override(params, changes)
    except ValueError as e:
        raise ValueError(f"--{split}-env-params: {e}") from None


def env_declares(env) -> dict:
    """What ``env`` declares for the model-fidelity options (for config.json)."""
    structure = env.observation_structure
    return {"observation_structure": structure.describe() if structure else "nothing",
            "known_termination": env.is_terminal_observation is not None}


def check_env(config: StudyConfig) -> None:
    """ValueError (one line) for an env, preset, params override or fidelity option the
    study's env cannot take (builds the env's params; compiles nothing)."""
    from rlmeta.envs import is_gymnax

    if is_gymnax(config.env):
        check_gymnax_preset(config.env, config.preset)
    env, _ = study_env(config, "train")
    study_env(config, "test")
    if config.dyna.project_observations and env.observation_structure is None:
        raise ValueError(f"dyna.project_observations: {config.env} declares no "
                         "observation structure")
    if config.dyna.known_termination and env.is_terminal_observation is None:
        raise ValueError(f"dyna.known_termination: {config.env} declares no goal test on "
                         "observations (only mountaincar and acrobot do)")
    from rlmeta.envs.randomisation import has_distribution

    if config.meta.domain_randomisation and not has_distribution(config.env):
        raise ValueError(f"meta.domain_randomisation: {config.env} declares no "
                         "randomisation distribution (only mountaincar and acrobot do)")
    if config.meta.model_error_features and not config.dyna.diagnostics:
        raise ValueError("meta.model_error_features needs the model diagnostics: drop "
                         "--dyna.diagnostics False")


def identity(config: StudyConfig) -> dict:
    """The fields that define a study's results (JSON-ready)."""
    d = dataclasses.asdict(config)
    for field in _NOT_IDENTITY:
        d.pop(field)
    return json.loads(json.dumps(d))


def _default(field: dataclasses.Field):
    if field.default is not dataclasses.MISSING:
        return field.default
    if field.default_factory is not dataclasses.MISSING:
        return field.default_factory()
    return dataclasses.MISSING


def _json(value):
    if dataclasses.is_dataclass(value):
        value = dataclasses.asdict(value)
    return json.loads(json.dumps(value))


def identity_differences(recorded: dict, config, prefix: str = "") -> list[str]:
    """Dotted names of the identity fields where ``config`` differs from ``recorded``.

    ``recorded`` is a study's saved `identity`. A field *absent* from it (a field added
    to a config dataclass after the study was recorded, such as a new nested config)
    matches when ``config`` holds that field's default (the dataclass field default; for
    a nested dataclass the whole default instance), since the study was computed by code
    that behaved as that default does. A recorded field the dataclass no longer has is a
    difference. Nested configs are compared field by field. The preset is not compared
    (`_DEFAULTS_ONLY`): the fields it set are.
    """
    differences, names = [], set()
    for field in dataclasses.fields(config):
        if not prefix and field.name in _NOT_IDENTITY + _DEFAULTS_ONLY:
            continue
        names.add(field.name)
        value, path = getattr(config, field.name), prefix + field.name
        if field.name not in recorded:
            default = _default(field)
            if default is dataclasses.MISSING or _json(default) != _json(value):
                differences.append(path)
        elif dataclasses.is_dataclass(value) and isinstance(recorded[field.name], dict):
            differences += identity_differences(recorded[field.name], value, path + ".")
        elif recorded[field.name] != _json(value):
            differences.append(path)
    return differences + [prefix + k for k in recorded
                          if k not in names and (prefix or k not in _DEFAULTS_ONLY)]
