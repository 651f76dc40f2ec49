"""The whole study: train the metareasoner, score every approach, report.

    python -m experiments.run --env acrobot                  # the paper protocol
    python -m experiments.run --env mountaincar --preset small
    python -m experiments.run --env acrobot --preset smoke --out /tmp/smoke
    python -m experiments.run --env gymnax:CartPole-v1 --test-env-params gravity=12.0
    python -m experiments.run --help                         # every option

Stages (``--stage``): ``train`` (2000 meta-episodes on ``paper-train`` in vmapped
batches of B inner runs), ``evaluate`` (each approach: 100 inner runs on ``paper-test``),
``report`` (table, CSV/JSON, figures); ``all`` runs them in order; ``status`` prints how
far the study in ``--out`` is. Each stage checkpoints after every batch (atomic write)
and rerunning the same command resumes where it stopped, with exactly the results of an
uninterrupted run. A preset is only a set of defaults: every field can be overridden
(``--dyna.total-steps 30000``). ``--env gymnax:<id>`` runs any gymnax env with discrete
actions and a flat observation (presets ``small``, the default there, and ``smoke``),
trained and tested on gymnax's default params as changed by ``--train-env-params`` and
``--test-env-params`` (``NAME=VALUE ...``; these also apply to our envs' paper presets).

Every option is range-checked before anything is written (exit 2). One process at a
time works on a results directory (``<out>/.lock``), and a study is resumed only under
the code that started it unless ``--allow-code-change`` (docs/studies.md).
Exit status: 0 done, 2 bad input / output directory / lock / code change, 3 a checkpoint
that cannot be trusted or written (no space left), 130 interrupted.
"""

from __future__ import annotations

import contextlib
import dataclasses
import inspect
import json
import os
import subprocess
import sys
import time
from typing import Literal

APPROACHES = ("K=0", "K=16", "K=32", "DEC", "INC", "INC-DEC", "META")
Approach = Literal["K=0", "K=16", "K=32", "DEC", "INC", "INC-DEC", "META"]
ENVS = ("mountaincar", "acrobot")
PRESETS = ("paper", "paper-literal", "small", "smoke")
PAPER_PRESETS = ("paper", "paper-literal")  # the full protocol, our envs only

# One XLA CPU device per core, so a batch of runs is split over the cores
# (rlmeta.parallel); must happen before jax initialises its backend.
from rlmeta.parallel import host_device_flag  # noqa: E402

host_device_flag()

# The config classes are needed for --help and validation; nothing is compiled for them.
from rlmeta import config_checks as cc  # noqa: E402
from rlmeta.dqn import DQNConfig  # noqa: E402
from rlmeta.dyna import DynaConfig  # noqa: E402
from rlmeta.meta import MetaConfig  # noqa: E402
from rlmeta.model import ModelConfig  # noqa: E402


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


def preset_config(env: str, preset: str) -> StudyConfig:
    """The defaults of ``preset`` for ``env`` (ValueError: an unknown env, or a preset the
    env does not have)."""
    from rlmeta.envs import is_gymnax

    if is_gymnax(env):
        return _gymnax_preset_config(env, preset)
    from rlmeta.envs import make

    make(env)  # an unknown name: ValueError listing the valid ones
    if preset in PAPER_PRESETS:
        dyna = DynaConfig.paper(env, literal=preset == "paper-literal")
        return StudyConfig(env=env, preset=preset, dyna=dyna,
                           meta=MetaConfig(batch_size=10, replay_capacity=2000 * dyna.num_phases))
    if preset == "small":
        # 40k steps, 10 decisions: Acrobot starts to learn (and K matters) within this
        # budget; MountainCar does not reach the goal this early under any K.
        dyna = DynaConfig(total_steps=40_000, phase_steps=4_000, epsilon_decay_begin=4_000,
                          epsilon_decay_steps=4_000, curve_eval_episodes=5,
                          final_eval_episodes=20, model=ModelConfig(max_epochs=10))
        return StudyConfig(env=env, preset=preset, dyna=dyna, meta_episodes=96,
                           eval_runs=16, eval_batch_size=16,
                           meta=MetaConfig(batch_size=16, replay_capacity=96 * 10,
                                           epsilon_decay_begin=16, epsilon_decay_episodes=32,
                                           target_copy_episodes=16))
    dyna = DynaConfig(total_steps=600, phase_steps=200, epsilon_decay_begin=200,
                      epsilon_decay_steps=200, max_episodes_per_phase=8,
                      curve_eval_episodes=2, final_eval_episodes=4,
                      model=ModelConfig(max_epochs=2))
    return StudyConfig(env=env, preset=preset, dyna=dyna, meta_episodes=4, eval_runs=2,
                       eval_batch_size=2,
                       meta=MetaConfig(batch_size=2, replay_capacity=4 * 3,
                                       epsilon_decay_begin=1, epsilon_decay_episodes=2,
                                       updates_per_transition=2))


def _check_gymnax_preset(env: str, preset: str) -> None:
    """ValueError for the paper preset on a gymnax env (it has small and smoke only)."""
    if preset in PAPER_PRESETS:
        raise ValueError(f"the paper preset is the paper's protocol for mountaincar and "
                         f"acrobot only; use --preset small or smoke for {env}")


def _gymnax_preset_config(env: str, preset: str) -> StudyConfig:
    """A gymnax env's ``small`` or ``smoke`` preset: ours, with phases scaled to its
    episode step limit L (small: 10 phases of 8 L real steps, so a 500-step env such as
    CartPole-v1 gets our small preset's 4000-step phases; smoke: 3 phases of L steps)."""
    from rlmeta.envs import make

    _check_gymnax_preset(env, preset)
    limit = int(make(env)[1].max_steps_in_episode)
    base = preset_config("acrobot", preset)
    phase = 8 * limit if preset == "small" else limit
    dyna = dataclasses.replace(base.dyna, total_steps=(10 if preset == "small" else 3) * phase,
                               phase_steps=phase, epsilon_decay_begin=phase,
                               epsilon_decay_steps=phase)
    return dataclasses.replace(base, env=env, preset=preset, dyna=dyna)


def _prescan(argv, flag, valid, default):
    """The value of ``--flag`` in argv if valid (tyro reports invalid ones)."""
    for i, arg in enumerate(argv):
        if arg == f"--{flag}" and i + 1 < len(argv):
            value = argv[i + 1]
        elif arg.startswith(f"--{flag}="):
            value = arg.split("=", 1)[1]
        else:
            continue
        return value if valid is None or value in valid else default
    return default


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
    # The metareasoner keeps every meta-transition (one per decision) of its training.
    needed = config.meta_episodes * config.dyna.num_phases
    if config.meta.replay_capacity < needed:
        raise ValueError(
            f"meta.replay_capacity ({config.meta.replay_capacity}) must hold every "
            f"meta-transition: >= meta_episodes x dyna.num_phases = {config.meta_episodes} "
            f"x {config.dyna.num_phases} = {needed} (--meta.replay-capacity {needed})")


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
        _check_gymnax_preset(config.env, config.preset)
    env, _ = study_env(config, "train")
    study_env(config, "test")
    if config.dyna.project_observations and env.observation_structure is None:
        raise ValueError(f"dyna.project_observations: {config.env} declares no "
                         "observation structure")
    if config.dyna.known_termination and env.is_terminal_observation is None:
        raise ValueError(f"dyna.known_termination: {config.env} declares no goal test on "
                         "observations (only mountaincar and acrobot do)")


def identity(config: StudyConfig) -> dict:
    """The fields that define a study's results (JSON-ready)."""
    d = dataclasses.asdict(config)
    for field in _NOT_IDENTITY:
        d.pop(field)
    return json.loads(json.dumps(d))


class _Rejected(Exception):
    """A config dataclass refused its values while tyro built it (carries the message)."""


def _cli(argv, default, description=__doc__):
    """``tyro.cli`` of ``type(default)`` where a ValueError of a ``__post_init__`` becomes
    `_Rejected`.

    tyro prints such errors in a box and exits; its parse-error hook (tyro._errors,
    private, present in tyro 1.0) lets us report them as one line instead. Without the
    hook tyro's box is printed (still exit 2).
    """
    import tyro

    try:
        from tyro import _errors

        on_parse_error, failure = _errors.on_parse_error, _errors.InstantiationFailure
    except (ImportError, AttributeError):  # another tyro: its own error box
        with _dedented_field_docstrings():
            return tyro.cli(type(default), default=default, args=argv,
                            description=description)

    def hook(event):
        if isinstance(event, failure):
            raise _Rejected(event.message)

    with on_parse_error(hook), _dedented_field_docstrings():
        return tyro.cli(type(default), default=default, args=argv, description=description)


@contextlib.contextmanager
def _dedented_field_docstrings():
    """While tyro builds the CLI, field docstrings reach it dedented, so that ``--help``
    rewraps each one as a paragraph at the terminal's width.

    tyro (1.0.17) takes a field's docstring from ``docstring_parser.parse_from_object``,
    which keeps the source's indentation on continuation lines, and joins single line
    breaks only before a letter, so each source line became a help line (ragged at 80
    columns). `inspect.cleandoc` on each description restores what tyro expects. A line
    break before a non-letter tyro keeps (for lists), so a continuation line of a
    field's help starts with a letter.
    """
    import docstring_parser

    parse = docstring_parser.parse_from_object

    def parse_dedented(obj):
        parsed = parse(obj)
        for param in parsed.params:
            if param.description:
                param.description = inspect.cleandoc(param.description)
        return parsed

    docstring_parser.parse_from_object = parse_dedented
    try:
        yield
    finally:
        docstring_parser.parse_from_object = parse


def _qualify(message: str, argv) -> str:
    """``dqn.learning_rate must ...`` -> ``dyna.dqn.learning_rate must ...`` when exactly
    one option in argv sets a field of that name (a config does not know where it sits)."""
    name = message.split(" ", 1)[0]
    if "." not in name:
        return message
    options = {a[2:].split("=", 1)[0].replace("-", "_") for a in argv if a.startswith("--")}
    matches = sorted(o for o in options if o.endswith("." + name))
    return matches[0] + message[len(name):] if len(matches) == 1 else message


def parse(argv) -> StudyConfig:
    """argv -> validated StudyConfig (ValueError / SystemExit on bad input)."""
    from rlmeta.envs import is_gymnax

    env = _prescan(argv, "env", None, "acrobot")
    preset = _prescan(argv, "preset", PRESETS, "small" if is_gymnax(env) else "paper")
    try:
        config = _cli(argv, preset_config(env, preset))
    except _Rejected as e:
        raise ValueError(_qualify(str(e), argv)) from None
    validate(config)
    return config


def output_dir(config: StudyConfig) -> str:
    """The results directory: ``--out``, or ``runs/<env>-<preset>``, except for the paper
    presets: ``runs/<env>-paper`` holds the study of the paper's literal model
    (paper-literal), and the paper preset's study is ``runs/<env>-paper-<variant>`` for
    its model variant (`rlmeta.dyna.PAPER_MODEL_VARIANT`; ``runs/<env>-paper`` while that
    is the literal "as-is")."""
    from rlmeta.dyna import PAPER_MODEL_VARIANT

    if config.out:
        return config.out
    name = config.env.replace(":", "-")
    if config.preset == "paper-literal" or (config.preset == "paper"
                                            and PAPER_MODEL_VARIANT == "as-is"):
        return os.path.join("runs", f"{name}-paper")
    if config.preset == "paper":
        return os.path.join("runs", f"{name}-paper-{PAPER_MODEL_VARIANT}")
    return os.path.join("runs", f"{name}-{config.preset}")


def _git(*args) -> str | None:
    try:
        here = os.path.dirname(os.path.abspath(__file__))
        return subprocess.run(["git", *args], cwd=here, capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def _git_commit() -> str | None:
    return _git("rev-parse", "HEAD")


def _git_clean_at(commit: str) -> bool:
    """Whether HEAD is ``commit`` and the fingerprinted sources have no local changes."""
    if not commit or _git_commit() != commit:
        return False
    from experiments import fingerprint

    status = _git("status", "--porcelain", "--", *fingerprint.SOURCE_DIRS)
    if status is None:
        return False
    dirty = [line[3:] for line in status.splitlines() if line[3:].endswith(".py")]
    return not [p for p in dirty if p not in fingerprint.EXCLUDED]


# What an output directory may hold besides a study (created by this program).
_TOLERATED = (".lock",)


def check_output_path(out: str) -> None:
    """Create ``out`` if needed; ValueError (one line) if it cannot hold a study.

    Refused: an existing non-directory, a path that cannot be created, a non-empty
    directory without a study's ``config.json`` (only ``.lock`` is tolerated there).
    An unwritable directory is found when the lock is taken (`experiments.lock`).
    """
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"--out {out} exists and is not a directory")
    if os.path.isdir(out):
        try:
            names = os.listdir(out)
        except OSError as e:
            raise ValueError(f"cannot read --out {out}: {e.strerror or e}") from None
        if "config.json" not in names and set(names) - set(_TOLERATED):
            raise ValueError(f"{out} is not empty and holds no study; use another --out")
        return
    try:
        os.makedirs(out)
    except OSError as e:
        raise ValueError(f"cannot create --out {out}: {e.strerror or e}") from None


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


def pending_work(config: StudyConfig, out: str) -> str | None:
    """The first batch this command's stages would compute in ``out``, or None.

    Read from the checkpoints: training is finished when its ``next_batch`` reaches
    ``meta_episodes / meta.batch_size`` (or META is not scored), evaluation when every
    approach has ``eval_runs`` scores. E.g. ``"train batch 55/200"``. A corrupted
    checkpoint raises `CheckpointError` (reported as such, exit 3).
    """
    from experiments import checkpoint, study

    if config.stage in ("all", "train") and "META" in config.approaches:
        num_batches = config.meta_episodes // config.meta.batch_size
        path = os.path.join(out, study.TRAIN_CKPT)
        try:
            done = int(checkpoint.load(path)["next_batch"]) if os.path.exists(path) else 0
        except (KeyError, TypeError, ValueError) as e:
            raise checkpoint.CheckpointError(
                f"{path} does not match this study ({e})") from None
        if done < num_batches:
            return f"train batch {done}/{num_batches}"
    if config.stage in ("all", "evaluate"):
        import numpy as np

        num_batches = config.eval_runs // config.eval_batch_size
        path = os.path.join(out, study.EVAL_CKPT)
        try:
            results = dict(checkpoint.load(path)["results"]) if os.path.exists(path) else {}
            for approach in config.approaches:
                scores = results.get(approach, {}).get("score", [])
                done = len(np.asarray(scores)) // config.eval_batch_size
                if done < num_batches:
                    return f"evaluate {approach} batch {done}/{num_batches}"
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise checkpoint.CheckpointError(
                f"{path} does not match this study ({e})") from None
    return None


def _short(items, limit=6) -> str:
    return ", ".join(items[:limit]) + (f" and {len(items) - limit} more"
                                        if len(items) > limit else "")


def check_code(config: StudyConfig, out: str, record: dict, pending: str | None) -> bool:
    """Compare the study's recorded code fingerprint with this code's (see docs/studies.md).

    ``pending``: `pending_work` of this command. Updates ``record`` (the loaded
    config.json) in place and returns whether it changed (then the caller writes it).
    ValueError if this command would compute a batch under code other than the study's and
    ``--allow-code-change`` is not given.
    """
    from experiments import fingerprint

    now = fingerprint.code_fingerprint()
    old = record.get("code_fingerprint")
    if old is not None and old.get("sha256") == now["sha256"]:
        return False
    if pending is None:
        return False  # nothing computed by this command: reporting is code-independent
    if old is None:
        commit = record.get("git_commit")
        if _git_clean_at(commit):
            record["code_fingerprint"] = now  # legacy record, same commit: record in place
            return True
        changed = [f"unknown: config.json predates code fingerprints (git_commit "
                   f"{commit or 'not recorded'}, this checkout {_git_commit() or 'unknown'})"]
    else:
        changed = fingerprint.changes(old, now)
    if not config.allow_code_change:
        raise ValueError(
            f"{out} was computed by other code ({_short(changed)}) and {pending} is still "
            "to compute: resuming would mix two programs' results; run it with the code "
            "that started it (docs/studies.md), start a fresh study with another --out, or "
            "pass --allow-code-change (recorded in its config.json)")
    record.setdefault("code_changes", []).append({
        "batch": pending, "fingerprint": now["sha256"], "changed": changed,
        "time": _utc_now()})
    record["code_fingerprint"] = now
    print(f"note: --allow-code-change: continuing {out} at {pending} under changed code "
          f"({_short(changed)}); recorded in its config.json", file=sys.stderr)
    return True


def _utc_now() -> str:
    """The time now, as config.json records it (``"2026-12-14T08:00:00Z"``)."""
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def note_machine(record: dict, pending: str | None) -> bool:
    """Append this machine to ``record["machines"]`` (config.json) if it differs from the
    last one listed; returns whether it did.

    Each entry is `experiments.fingerprint.machine` plus ``"from"`` (the first batch it
    computed, e.g. ``"train batch 120/200"``) and ``"time"``. The same code and seed give
    the same bits only on the same kind of CPU (docs/studies.md), so this list says which
    batches an exact rerun needs which machine for. ``pending`` None (nothing to compute:
    a report) records nothing.
    """
    from experiments import fingerprint

    if pending is None:
        return False
    now = fingerprint.machine()
    machines = record.setdefault("machines", [])
    last = machines[-1] if machines else None
    if last is not None and all(last.get(k) == v for k, v in now.items()):
        return False
    machines.append({"from": pending, **now, "time": _utc_now()})
    return True


def prepare_output(config: StudyConfig) -> str:
    """Check ``out`` holds this study (or nothing), then record the study there.

    A new study's ``config.json`` gets its identity, package versions, git commit, code
    fingerprint and machine (`note_machine`, also on every resume). An existing one must
    have the same identity (`identity_differences`) and pass `check_code`. ValueError (one
    line) if not; OSError if it cannot be written.
    The caller holds the directory's lock (`experiments.lock`).
    """
    from experiments import checkpoint, fingerprint

    out = output_dir(config)
    check_output_path(out)
    path = os.path.join(out, "config.json")
    if os.path.exists(path):
        try:
            with open(path) as f:
                record = json.load(f)
            old = record["study"]
            if not isinstance(old, dict):
                raise ValueError("its 'study' is not an object")
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{path} is unreadable ({e}); use another --out") from None
        diff = identity_differences(old, config)
        if diff:
            raise ValueError(f"{out} holds a different study (differs in: {_short(diff)}); "
                             "use another --out or the same options")
        pending = pending_work(config, out)
        changed = check_code(config, out, record, pending)
        if note_machine(record, pending) or changed:
            checkpoint.atomic_write_text(path, json.dumps(record, indent=2))
        return out
    import flax
    import jax
    import optax

    record = {
        "study": identity(config),
        "versions": {"jax": jax.__version__, "flax": flax.__version__,
                     "optax": optax.__version__, "python": sys.version.split()[0]},
        "git_commit": _git_commit(),
        "code_fingerprint": fingerprint.code_fingerprint(),
        "env_declares": env_declares(study_env(config, "train")[0]),
        "created": _utc_now(),
    }
    note_machine(record, pending_work(config, out))
    checkpoint.atomic_write_text(path, json.dumps(record, indent=2))
    return out


def check_comparison(other: str, out: str) -> None:
    """ValueError (one line) unless ``other`` (``--compare-to``) is another directory
    holding a study's evaluation results."""
    from experiments.study import EVAL_CKPT

    if os.path.realpath(other) == os.path.realpath(out):
        raise ValueError(f"--compare-to {other} is this study's own directory")
    if not os.path.exists(os.path.join(other, EVAL_CKPT)):
        raise ValueError(f"--compare-to {other}: no evaluation results there "
                         f"({EVAL_CKPT}); run its --stage evaluate first")


def _error_text(e: BaseException) -> str:
    """One line for an error (an OSError's strerror already names its file)."""
    text = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
    if isinstance(e, OSError) and e.filename and e.filename not in text:
        text = f"{e.filename}: {text}"
    return " ".join(text.split())


def _take_lock(config: StudyConfig):
    """Check the output path and lock it (process 0 only): the held `StudyLock`."""
    from experiments.lock import StudyLock

    out = output_dir(config)
    check_output_path(out)
    try:
        return StudyLock(out).acquire()
    except OSError as e:
        raise ValueError(f"cannot write to --out {out}: {_error_text(e)}") from None


def main(argv=None) -> int:
    """The CLI: parse, check and lock the output directory, run the stages; exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        config = parse(argv)
    except ValueError as e:
        print(f"error: {_error_text(e)}", file=sys.stderr)
        return 2
    if config.num_processes > 1:
        from rlmeta.parallel import initialize_distributed

        initialize_distributed(config.coordinator_address, config.num_processes,
                               config.process_id)
    locks = []  # the held StudyLock, released however the run ends (Ctrl-C included)
    try:
        return _run(config, locks)
    finally:
        for lock in locks:
            lock.release()


def _status(config: StudyConfig) -> int:
    """``--stage status``: print the study's progress (no lock: it only reads)."""
    from experiments.checkpoint import CheckpointError

    out = output_dir(config)
    if not os.path.exists(os.path.join(out, "config.json")):
        print(f"error: no study in {out} (no config.json)", file=sys.stderr)
        return 2
    from experiments import study

    try:
        text = study.status(out)
    except (CheckpointError, OSError, ValueError, KeyError, TypeError) as e:
        print(f"error: cannot read the study in {out}: {_error_text(e)}", file=sys.stderr)
        return 3
    if config.process_id == 0:
        print(text)
    return 0


def _run(config: StudyConfig, locks: list) -> int:
    """`main` after parsing: the output directory (lock appended to ``locks``), stages."""
    from experiments.checkpoint import CheckpointError

    if config.stage == "status":
        return _status(config)
    out, error, code = None, None, 2
    try:
        # Process 0 checks, locks and records the output directory; the others learn the
        # outcome.
        if config.process_id == 0:
            locks.append(_take_lock(config))
            out = prepare_output(config)
            if config.compare_to and config.stage in ("all", "report"):
                check_comparison(config.compare_to, out)
        else:
            out = output_dir(config)
    except ValueError as e:
        error = _error_text(e)
    except (CheckpointError, OSError) as e:  # a corrupted checkpoint; no space left
        error, code = _error_text(e), 3
    if config.num_processes > 1:
        import numpy as np
        from jax.experimental import multihost_utils

        failed = multihost_utils.broadcast_one_to_all(np.int32(error is not None))
        error = error or ("process 0 rejected the output directory" if failed else None)
    if error:
        print(f"error: {error}", file=sys.stderr)
        return code
    from experiments import study
    from experiments.study import DivergedError

    try:
        if config.stage in ("all", "train") and "META" in config.approaches:
            study.train(config, out)
        if config.stage in ("all", "evaluate"):
            study.evaluate(config, out)
        if config.stage in ("all", "report") and config.process_id == 0:
            study.report(config, out)
    except (CheckpointError, DivergedError, OSError) as e:
        # An untrusted checkpoint, a diverged run, no space left, ...
        print(f"error: {_error_text(e)}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("\ninterrupted: everything up to the last finished batch is saved; "
              "rerun the same command to resume", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
