"""The headroom study's configuration, design and forks (see `experiments.headroom`).

A study directory (``--out``, default ``runs/headroom-<env>[-test]``) holds
``config.json`` (the resolved design: decisions, K sets, runs, replicates, seeds, the
inner config; with ``--pilot`` the pilot's noise, the power calculation and the rule;
the code fingerprint and commit; the machines), ``checkpoint.msgpack`` (every finished
branch's score, the base runs' meta-state at each decision; atomic, one generation
back), ``.lock`` while a process works on it, and the report.

The forks of a decision are lanes ``(K, run, replicate)`` in that order, computed in
vmapped batches of ``--batch-size`` lanes split over the devices; each batch is
checkpointed. The base runs (the schedule's own runs up to each decision) are not
stored: they are recomputed on resume by the same programs from the same keys (the same
bits on the same kind of CPU), which costs a fraction of one run each.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from typing import Literal

from rlmeta import config_checks as cc
from rlmeta.dyna import DynaConfig

# Seed roots no other study uses (studies: 0 and 1_000_003; ablation: 2_000_029; probes:
# 3_000_017; validation envs: 4_000_037 and 5_000_011; testbed: 6_000_011; randomised
# meta-training: seed + 7_000_003).
HEADROOM_SEED = 8_000_009  # the pilots: --seed 9000011 (docs/studies.md)
# The best schedule on Table 1 (the projecting model's studies, paper-test): the
# baseline every branch returns to.
BEST_SCHEDULE = {"acrobot": "INC-DEC", "mountaincar": "K=32"}
CKPT = "checkpoint.msgpack"
# Folded into the root key to separate the base runs' keys from the branches'.
_BRANCH_SALT = 0xF02C
# The power rule (written before any main fork; `design_from_pilot`).
POWER_RULE = (
    "From the pilot's forks at one decision: the paired noise of a K against the "
    "schedule's own (the variance of replicate-paired differences, averaged over runs), "
    "under common random numbers (the pilot's design) and as independent keys would give "
    "it (the two cells' replicate variances added); the design takes whichever is "
    "smaller (common random numbers or not), and the largest over the pilot's K of that "
    "variance and of the heterogeneity variance. Replicates R = 4 (the fewest that give "
    "cross-fitted halves of 2; at fixed power extra runs are never dearer than extra "
    "replicates, since heterogeneity does not shrink with R). Runs N: the fewest, at "
    "least 32 and with N x R a multiple of the batch size, for which the paired mean "
    "effect of every K has SE <= effect / (z_0.975 + z_0.8) (10 points: two-sided 5%, 80% "
    "power), SE^2 = (heterogeneity + paired / R) / N. The pilot's noise stands for every "
    "decision (the report gives each decision's achieved SE). If the forks' cost, from "
    "the pilot's seconds per branch-phase, exceeds the budget (6 hours of this machine), "
    "middle decisions are dropped (the earliest and latest kept) until it fits: fewer "
    "decisions, not less power.")
ANALYSIS_PLAN = (
    "Per decision, with 95% CIs from a bootstrap over runs (a run keeps its replicates; "
    "percentile, 2000 resamples, fixed seed): a. each K's paired mean effect against the "
    "schedule's own K; b. the state's share of the final score's variance (intraclass "
    "correlation of one run's replicates, one-way random-effects components pooled over "
    "K); c. heterogeneity: the SD over runs of each K's per-run effect beyond the "
    "replicates' paired noise, pooled over K, and the runs x K F test against the "
    "within-run K x replicate residual; d. the oracle one-step gain, cross-fitted (K "
    "chosen on one half of a run's replicates, scored on the other, both ways); e. the "
    "feature one-step gain, cross-fitted over runs (leave one run out): a ridge "
    "regression (penalty 1 on standardised features) of each K's per-run effect on the "
    "meta-state at the decision picks the held-out run's K, scored on its replicates "
    "(its bootstrap refits the regressions in every resample); "
    "once with the paper's five features, once with the model-error meta-state "
    "(--meta.model-error-features), and once with none (the best constant deviation). "
    "Headline per env: the largest oracle gain and the largest feature gain over the "
    "decisions, with their CIs; if every CI covers 0, no controller that sees this "
    "state is shown to beat the schedule by deviating at one decision.")


@dataclasses.dataclass(frozen=True)
class HeadroomConfig:
    """One headroom study: base runs of a schedule, forked at decisions into other K."""

    env: str = "acrobot"
    """Environment: mountaincar, acrobot, or gymnax:<id> (as experiments.run takes)."""
    preset: Literal["paper", "paper-literal", "small", "smoke"] = "paper"
    """The inner run's defaults (experiments.run's presets: paper for our envs, small or
    smoke for a gymnax env)."""
    split: Literal["train", "test"] = "train"
    """The env the runs train on: the study's training split (paper-train, META's
    training env) or its test split (paper-test, where Table 1 is scored)."""
    env_params: tuple[str, ...] = ()
    """Overrides of the split's env params, NAME=VALUE ..."""
    schedule: str | None = None
    """The base schedule every branch returns to after its one phase: K=0, K=16, K=32,
    DEC, INC or INC-DEC (default: the env's best in Table 1, Acrobot INC-DEC and
    MountainCar K=32; required for other envs)."""
    decisions: tuple[int, ...] = ()
    """Decisions to fork at, 1-based (decision i comes after phase i); default four
    spread over the run, round(linspace(2, D - 1, 4)) (all of them for D < 5)."""
    rollout_lengths: tuple[int, ...] = ()
    """The K set of every decision (default per decision: 0, 8, the cap and the
    schedule's own K, with 16 and then 2 added up to four distinct values); must hold
    the schedule's own K at each decision."""
    runs: int = 32
    """Base runs N (replaced by the power rule's choice with --pilot)."""
    replicates: int = 4
    """Continuation keys R per run and K (even: the oracle is cross-fitted on halves;
    replaced by the power rule's choice with --pilot)."""
    common_random_numbers: bool = True
    """Replicate r of every K of a run shares its continuation key (replaced by the
    power rule's choice with --pilot)."""
    seed: int = HEADROOM_SEED
    """Seed root of the base runs and their forks (default one no other study uses)."""
    batch_size: int = 32
    """Forks per vmapped batch (one checkpoint each); base runs go in batches of at
    most this many."""
    pilot: str | None = None
    """A pilot's study directory: choose runs, replicates and common random numbers by
    the power rule from its noise, and record the calculation in config.json."""
    effect: float = 10.0
    """The mean one-step effect (points of final score) the design must detect at each
    decision (two-sided 5%, 80% power), with --pilot."""
    budget_hours: float = 6.0
    """With --pilot: the forks' estimated cost this machine may take; over it, middle
    decisions are dropped."""
    out: str | None = None
    """Study directory (default runs/headroom-<env>, -test for the test split)."""
    stage: Literal["all", "prepare", "run", "report", "status"] = "all"
    """prepare: resolve and record the design (config.json) and stop; run: the forks;
    report: headroom.md/json from the checkpoint; status: how far it is (read-only)."""
    progress: bool = True
    """Show a progress bar."""
    allow_code_change: bool = False
    """Resume although rlmeta/, experiments/ or jax changed since the study started (the
    change is recorded in config.json)."""
    dyna: DynaConfig = DynaConfig()
    """The inner Dyna-DQN run (the preset's)."""

    def __post_init__(self):
        cc.check_count("runs", self.runs, 2, _BRANCH_SALT - 1)  # run keys fold in 0..N-1
        cc.check_count("replicates", self.replicates, 2)
        if self.replicates % 2:
            raise ValueError(f"replicates must be even (the oracle is cross-fitted on "
                             f"halves), got {self.replicates}")
        cc.check_count("batch_size", self.batch_size)
        cc.check_count("seed", self.seed, 0, 2**31 - 1)
        if not self.effect > 0:
            raise ValueError(f"effect must be > 0, got {self.effect}")
        if not self.budget_hours > 0:
            raise ValueError(f"budget_hours must be > 0, got {self.budget_hours}")
        d = self.dyna.num_phases
        for decision in self.decisions:
            if not 1 <= decision <= d:
                raise ValueError(f"decisions: {decision} outside [1, {d}] (the run's "
                                 f"{d} decisions)")
        if len(set(self.decisions)) != len(self.decisions):
            raise ValueError(f"decisions: repeated values in {self.decisions}")
        for k in self.rollout_lengths:
            cc.check_count("rollout_lengths", k, 0, self.dyna.max_rollout_length)
        if self.rollout_lengths and len(set(self.rollout_lengths)) < 2:
            raise ValueError("rollout_lengths: need at least two distinct K")
        if self.schedule is not None:
            from rlmeta import schedules

            schedules.get(self.schedule)  # ValueError naming the valid ones


def default_decisions(num_phases: int) -> tuple[int, ...]:
    """Four decisions (1-based) spread over the run: one early, two in the middle, one
    late (all decisions when there are fewer than five)."""
    import numpy as np

    if num_phases < 5:
        return tuple(range(1, num_phases + 1))
    return tuple(int(x) for x in np.floor(np.linspace(2, num_phases - 1, 4) + 0.5))


def rollout_length_set(own: int, cap: int) -> tuple[int, ...]:
    """The default K set of a decision whose schedule K is ``own``: 0, 8, the cap and
    ``own``, with 16 and then 2 added until there are four (sorted; all under the cap)."""
    ks = {0, min(8, cap), cap, own}
    for extra in (16, 2, 1, 4):
        if len(ks) >= 4:
            break
        ks.add(min(extra, cap))
    return tuple(sorted(ks))


@dataclasses.dataclass(frozen=True)
class Design:
    """The resolved design of a study (what config.json records and resume compares)."""

    schedule: str
    schedule_rollout_lengths: tuple[int, ...]  # [D]
    decisions: tuple[int, ...]  # 1-based
    rollout_lengths: tuple[tuple[int, ...], ...]  # the K set of each decision
    runs: int
    replicates: int
    common_random_numbers: bool

    def own_index(self, j: int) -> int:
        """Index of the schedule's own K in decision j's K set."""
        return self.rollout_lengths[j].index(self.schedule_rollout_lengths[self.decisions[j] - 1])

    def lanes(self, j: int) -> int:
        """Branches forked at decision j: its K set x runs x replicates."""
        return len(self.rollout_lengths[j]) * self.runs * self.replicates


def resolve_schedule(config: HeadroomConfig) -> str:
    """The base runs' schedule: ``--schedule``, else the env's best schedule of Table 1
    (`BEST_SCHEDULE`); an env without one (any gymnax env) must name it."""
    from rlmeta.envs import is_gymnax

    if config.schedule is not None:
        return config.schedule
    if is_gymnax(config.env) or config.env not in BEST_SCHEDULE:
        raise ValueError(f"--schedule is required for {config.env} (defaults exist for "
                         f"{', '.join(BEST_SCHEDULE)})")
    return BEST_SCHEDULE[config.env]


def resolve_design(config: HeadroomConfig, runs: int | None = None,
                   replicates: int | None = None, crn: bool | None = None,
                   decisions: tuple[int, ...] | None = None) -> Design:
    """The design of ``config`` (defaults filled in), with the power rule's choices in
    place of the config's where given. ValueError for a K set without the schedule's K."""
    import numpy as np

    from rlmeta import schedules

    schedule = resolve_schedule(config)
    d, cap = config.dyna.num_phases, config.dyna.max_rollout_length
    ks = tuple(int(k) for k in np.asarray(schedules.rollout_lengths(schedule, d, cap)))
    chosen = decisions or config.decisions or default_decisions(d)
    chosen = tuple(sorted(chosen))
    sets = []
    for decision in chosen:
        own = ks[decision - 1]
        if config.rollout_lengths:
            if own not in config.rollout_lengths:
                raise ValueError(f"rollout_lengths {config.rollout_lengths} lack the "
                                 f"schedule's own K at decision {decision} ({own})")
            sets.append(tuple(sorted(set(config.rollout_lengths))))
        else:
            sets.append(rollout_length_set(own, cap))
    design = Design(schedule=schedule, schedule_rollout_lengths=ks, decisions=chosen,
                    rollout_lengths=tuple(sets), runs=runs or config.runs,
                    replicates=replicates or config.replicates,
                    common_random_numbers=(config.common_random_numbers if crn is None
                                           else crn))
    for j in range(len(chosen)):
        if (design.runs * design.replicates) % config.batch_size and \
                design.lanes(j) % config.batch_size:
            raise ValueError(f"batch_size {config.batch_size} must divide runs x replicates "
                             f"({design.runs} x {design.replicates}) or each decision's "
                             "forks")
    return design


def default_out(config: HeadroomConfig) -> str:
    """``runs/headroom-<env>`` (``-test`` appended on the test split), the default ``--out``."""
    name = config.env.replace(":", "-")
    return os.path.join("runs", f"headroom-{name}" + ("-test" if config.split == "test" else ""))


def study_env(config: HeadroomConfig):
    """``(env, params)`` of the study's split with its overrides."""
    from rlmeta.envs import make, override, study_presets

    train, test = study_presets(config.env)
    env, params = make(config.env, train if config.split == "train" else test)
    try:
        return env, override(params, list(config.env_params))
    except ValueError as e:
        raise ValueError(f"--env-params: {e}") from None


# ---- the power calculation from a pilot ---------------------------------------------


def load_scores(out: str) -> dict:
    """``{decision (1-based): scores [N, K, R]}`` of every finished decision of the
    study in ``out``, and its design (``"design"``) and base features (``"features"``:
    ``{decision: {name: [N, F]}}``), from its config.json and checkpoint."""
    import numpy as np

    with open(os.path.join(out, "config.json")) as f:
        record = json.load(f)
    design = design_from_record(record["design"])
    saved = _saved(out, readonly=True)
    scores, features = {}, {}
    for j, decision in enumerate(design.decisions):
        flat = np.asarray(saved["scores"].get(str(decision), []), np.float64)
        if flat.size == design.lanes(j) and np.all(np.isfinite(flat)):
            k = len(design.rollout_lengths[j])
            scores[decision] = flat.reshape(k, design.runs, design.replicates).transpose(1, 0, 2)
            features[decision] = {name: np.asarray(x, np.float64) for name, x in
                                  dict(saved["features"].get(str(decision), {})).items()}
    return {"scores": scores, "features": features, "design": design, "record": record,
            "seconds": {k: float(v) for k, v in saved["seconds"].items()}}


def design_from_record(d: dict) -> Design:
    """The `Design` a study's config.json records under ``design`` (its inverse is
    ``dataclasses.asdict``), so a resumed study forks exactly what it started with."""
    return Design(schedule=d["schedule"],
                  schedule_rollout_lengths=tuple(d["schedule_rollout_lengths"]),
                  decisions=tuple(d["decisions"]),
                  rollout_lengths=tuple(tuple(s) for s in d["rollout_lengths"]),
                  runs=int(d["runs"]), replicates=int(d["replicates"]),
                  common_random_numbers=bool(d["common_random_numbers"]))


def design_from_pilot(config: HeadroomConfig, pilot: str) -> tuple[Design, dict]:
    """The main design by `POWER_RULE` from the pilot in ``pilot``: ``(design, record)``,
    the record holding the pilot's noise, the calculation and the rule."""
    from experiments.headroom import analysis

    data = load_scores(pilot)
    if not data["scores"]:
        raise ValueError(f"--pilot {pilot}: no finished decision in the pilot")
    pilot_config = data["record"]["headroom"]
    pilot_design = data["design"]
    wanted = {"env": (pilot_config["env"], config.env),
              "split": (pilot_config["split"], config.split),
              "env params": (list(pilot_config["env_params"]), list(config.env_params)),
              "inner config": (pilot_config["dyna"],
                               json.loads(json.dumps(dataclasses.asdict(config.dyna)))),
              "schedule": (pilot_design.schedule, resolve_schedule(config))}
    differ = [name for name, (theirs, ours) in wanted.items() if theirs != ours]
    if differ:
        raise ValueError(f"--pilot {pilot}: another study than this one (differs in: "
                         f"{', '.join(differ)})")
    noises, seconds = {}, []
    for j, decision in enumerate(pilot_design.decisions):
        if decision not in data["scores"]:
            continue
        noise = analysis.pilot_noise(data["scores"][decision], pilot_design.own_index(j))
        noises[decision] = noise
        remaining = config.dyna.num_phases - decision + 1
        timed = data["seconds"].get(f"{decision}.forks", 0)
        if timed:  # CPU seconds over the machine's cores: seconds of the whole machine
            seconds.append(data["seconds"][str(decision)]
                           / (timed * remaining * (os.cpu_count() or 1)))
    crn_var = max(max(n["paired_variance"]) for n in noises.values())
    independent_var = max(max(n["independent_variance"]) for n in noises.values())
    crn_mean = sum(sum(n["paired_variance"]) for n in noises.values())
    ind_mean = sum(sum(n["independent_variance"]) for n in noises.values())
    # A pilot with independent keys measures no common-random-numbers pairing.
    crn = pilot_design.common_random_numbers and crn_mean <= ind_mean
    paired = crn_var if crn else independent_var
    tau2 = max(max(n["heterogeneity_variance"]) for n in noises.values())
    replicates = 4
    multiple = config.batch_size // math.gcd(config.batch_size, replicates)
    runs = max(analysis.required_runs(paired, tau2, replicates, config.effect, multiple),
               int(math.ceil(32 / multiple) * multiple))
    per_branch_phase = max(seconds) if seconds else None
    decisions = list(config.decisions or default_decisions(config.dyna.num_phases))
    template = resolve_design(config, runs, replicates, crn, tuple(decisions))

    def cost(design):
        if per_branch_phase is None:
            return None
        return sum(design.lanes(j) * (config.dyna.num_phases - dec + 1) * per_branch_phase
                   for j, dec in enumerate(design.decisions))

    design, dropped = template, []
    while cost(design) is not None and cost(design) > config.budget_hours * 3600 and \
            len(design.decisions) > 2:
        middle = list(design.decisions[1:-1])
        drop = middle[len(middle) // 2]  # the middle one (of two: the later)
        dropped.append(drop)
        design = resolve_design(config, runs, replicates, crn,
                                tuple(d for d in design.decisions if d != drop))
    se = config.effect / (analysis.Z_ALPHA + analysis.Z_POWER)
    # The interaction's error term: the within-run K x replicate residual, which with
    # independent keys is the replicates' own variance.
    residual = max((n["residual_variance"] if crn else n["within_sd"] ** 2)
                   for n in noises.values())
    detectable = analysis.detectable_heterogeneity(
        residual, runs, min(len(s) for s in design.rollout_lengths), replicates)
    record = {
        "pilot": pilot, "pilot_design": dataclasses.asdict(pilot_design),
        "pilot_noise": {str(k): v for k, v in noises.items()},
        "rule": POWER_RULE, "analysis": ANALYSIS_PLAN,
        "effect": config.effect, "target_se": se,
        "common_random_numbers": crn, "paired_variance_used": paired,
        "paired_variance_common_random_numbers": crn_var,
        "paired_variance_independent_keys": independent_var,
        "heterogeneity_variance_used": tau2,
        "replicates": replicates, "runs": runs,
        "predicted_se": math.sqrt((tau2 + paired / replicates) / runs),
        "detectable_interaction_sd": detectable,
        "detectable_per_run_effect_sd": math.sqrt(2.0) * detectable,
        "seconds_per_branch_phase": per_branch_phase,
        "estimated_hours": (cost(design) / 3600.0) if cost(design) is not None else None,
        "budget_hours": config.budget_hours, "dropped_decisions": dropped,
    }
    return design, record


# ---- the study directory --------------------------------------------------------------


def identity(config: HeadroomConfig, design: Design) -> dict:
    """What defines the study's results (compared on resume)."""
    return json.loads(json.dumps({
        "env": config.env, "split": config.split, "env_params": list(config.env_params),
        "seed": config.seed, "batch_size": config.batch_size,
        "dyna": dataclasses.asdict(config.dyna)}))


def prepare(config: HeadroomConfig, out: str) -> tuple[Design, dict]:
    """Resolve the design (from the pilot if given), check ``out`` holds this study or
    nothing, and record it; ``(design, record)``. ValueError if ``out`` holds another."""
    from experiments.study import checkpoint, fingerprint
    from experiments.study.output import check_output_path
    from experiments.study.resume import git_commit, utc_now

    check_output_path(out)
    path = os.path.join(out, "config.json")
    if os.path.exists(path):
        # A study's design is what its config.json recorded: a design from a pilot is
        # not recomputed (the cost estimate depends on the machine), only checked to be
        # the one this command asks for.
        with open(path) as f:
            record = json.load(f)
        recorded_design = design_from_record(record["design"])
        if "power" in record:
            if config.pilot is None or os.path.abspath(config.pilot) != os.path.abspath(
                    record["power"]["pilot"]):
                raise ValueError(f"{out} took its design from the pilot "
                                 f"{record['power']['pilot']}: resume it with --pilot "
                                 f"{record['power']['pilot']}")
            design = recorded_design
        else:
            if config.pilot is not None:
                raise ValueError(f"{out} holds a study designed without a pilot; use "
                                 "another --out")
            design = resolve_design(config)
        ident = identity(config, design)
        recorded = dict(record["headroom"])
        differ = sorted(k for k in ident if recorded.get(k) != ident[k])
        if recorded_design != design:
            differ.append("design (decisions, K sets, runs, replicates, common random "
                          "numbers)")
        if differ:
            raise ValueError(f"{out} holds another headroom study (differs in: "
                             f"{', '.join(differ)}); use another --out")
        return design, record
    power = None
    if config.pilot is not None:
        design, power = design_from_pilot(config, config.pilot)
    else:
        design = resolve_design(config)
    ident = identity(config, design)
    os.makedirs(out, exist_ok=True)
    record = {"headroom": ident, "design": dataclasses.asdict(design),
              "preset": config.preset, "created": utc_now(), "git_commit": git_commit(),
              "code_fingerprint": fingerprint.code_fingerprint(),
              "analysis": ANALYSIS_PLAN}
    if power is not None:
        record["power"] = power
    checkpoint.atomic_write_text(path, json.dumps(record, indent=2))
    return design, record


def _saved(out: str, readonly: bool = False) -> dict:
    """The study's checkpoint in ``out`` as ``{"scores", "features", "seconds"}`` (each
    keyed by decision; empty before the first batch). ``readonly``: a fallback to the
    previous generation changes nothing on disk (`checkpoint.load`)."""
    from experiments.study import checkpoint

    path = os.path.join(out, CKPT)
    if checkpoint.exists(path):
        saved = checkpoint.load(path, readonly=readonly)
        return {"scores": dict(saved["scores"]), "features": dict(saved["features"]),
                "seconds": dict(saved.get("seconds", {}))}
    return {"scores": {}, "features": {}, "seconds": {}}


def forks_done(scores: dict, decision: int) -> int:
    """Forks of ``decision`` with a score in a checkpoint's ``scores`` (pending ones are
    NaN; a decision not begun has none)."""
    import numpy as np

    return int(np.sum(np.isfinite(np.asarray(scores.get(str(decision), []), np.float64))))


def pending(design: Design, saved: dict, batch_size: int) -> str | None:
    """The next batch to compute (``"decision 5 batch 3/16"``), or None when done."""
    for j, decision in enumerate(design.decisions):
        done = forks_done(saved["scores"], decision)
        if done < design.lanes(j):
            total = design.lanes(j) // batch_size
            return f"decision {decision} batch {done // batch_size + 1}/{total}"
    return None


def status(out: str) -> str:
    """How far the study in ``out`` is (read-only)."""
    path = os.path.join(out, "config.json")
    if not os.path.exists(path):
        return f"{out}: no headroom study here"
    with open(path) as f:
        record = json.load(f)
    design = design_from_record(record["design"])
    saved = _saved(out, readonly=True)
    lines = [f"{out}: {record['headroom']['env']} {record['headroom']['split']}, schedule "
             f"{design.schedule}, {design.runs} runs x {design.replicates} replicates"
             f"{' (common random numbers)' if design.common_random_numbers else ''}, "
             f"commit {record.get('git_commit')}"]
    for j, decision in enumerate(design.decisions):
        done = forks_done(saved["scores"], decision)
        lines.append(f"  decision {decision}: K {list(design.rollout_lengths[j])}, "
                     f"{done}/{design.lanes(j)} forks")
    return "\n".join(lines)


def fork_key(decision_key, run, k_index, replicate, common_random_numbers: bool):
    """One fork's continuation key: its run and replicate folded into its decision's key,
    and, without common random numbers, its K's index as well (so every K of a replicate
    shares a key only with them)."""
    import jax

    key = jax.random.fold_in(jax.random.fold_in(decision_key, run), replicate)
    return key if common_random_numbers else jax.random.fold_in(key, 1 + k_index)


def branch_score(process, state, rollout_length, later_rollout_lengths, key):
    """One branch's final score: ``state`` forked with one half of ``key``, one phase at
    ``rollout_length``, then ``later_rollout_lengths``, its final evaluation keyed by the
    other half (any process with `rlmeta.forking`'s interface: a Dyna run, the testbed)."""
    import jax
    import jax.numpy as jnp

    from rlmeta import forking

    state_key, eval_key = jax.random.split(key)
    tail = jnp.concatenate([rollout_length[None], later_rollout_lengths])
    return forking.continue_run(process, forking.fork(state, state_key), tail, eval_key)[3]


def compute(config: HeadroomConfig, design: Design, out: str, record: dict) -> None:
    """Every missing batch of forks, decision by decision, checkpointed after each."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from tqdm import tqdm

    from experiments.study import checkpoint
    from experiments.study.records import dataclass_fields
    from experiments.study.resume import check_code, note_machine
    from rlmeta import forking
    from rlmeta.dyna import make_dyna
    from rlmeta.meta import error_features, features
    from rlmeta.parallel import batch_mesh, shard_runs, to_host

    saved = _saved(out)
    todo = pending(design, saved, config.batch_size)
    if todo is None:
        return
    changed = check_code(config, out, record, todo)
    changed = note_machine(record, todo) or changed
    if changed:
        checkpoint.atomic_write_text(os.path.join(out, "config.json"),
                                     json.dumps(record, indent=2))
    env, params = study_env(config)
    dyna = make_dyna(env, config.dyna)
    ks = jnp.asarray(design.schedule_rollout_lengths, jnp.int32)
    cap = config.dyna.max_rollout_length
    limit = int(params.max_steps_in_episode)
    root = jax.random.PRNGKey(config.seed)
    branch_root = jax.random.fold_in(root, _BRANCH_SALT)
    base_batch = math.gcd(design.runs, config.batch_size)
    base_mesh, lane_mesh = batch_mesh(base_batch), batch_mesh(config.batch_size)
    run_keys = jax.vmap(lambda i: jax.random.fold_in(root, i))(jnp.arange(design.runs))

    def meta_states(stats, decision):
        k_before = jnp.where(decision > 1, ks[max(decision - 2, 0)], 0)
        paper = features(stats, k_before, config.dyna.total_steps, limit, cap)
        return {"paper": paper,
                "model_error": jnp.concatenate([paper, error_features(stats, k_before)])}

    total = sum(design.lanes(j) for j in range(len(design.decisions)))
    done = sum(forks_done(saved["scores"], dec) for dec in design.decisions)
    base = None  # host copy of the N base states at the previous decision
    previous = None
    with tqdm(total=total, initial=done, desc="headroom", unit="fork",
              disable=not config.progress, dynamic_ncols=True) as bar:
        for j, decision in enumerate(design.decisions):
            lanes = design.lanes(j)
            flat = np.asarray(saved["scores"].get(str(decision), np.full(lanes, np.nan)),
                              np.float64).copy()
            later_left = any(forks_done(saved["scores"], dec) < design.lanes(i)
                             for i, dec in enumerate(design.decisions) if i >= j)
            if not later_left:
                continue
            # The base runs at this decision: from the start (the first decision), else
            # advanced from the previous decision's states (the same programs on resume).
            if base is None:
                to_decision = jax.jit(shard_runs(
                    lambda key: forking.run_to_decision(dyna, key, params, ks[:decision - 1]),
                    (0,), base_mesh))
            else:
                gap = ks[previous - 1:decision - 1]
                to_decision = jax.jit(shard_runs(lambda s: forking.advance(dyna, s, gap),
                                                 (0,), base_mesh))
            pieces, stats = [], []
            for start in range(0, design.runs, base_batch):
                if base is None:
                    state, phase_stats = to_decision(run_keys[start:start + base_batch])
                else:
                    state, phase_stats = to_decision(
                        jax.tree.map(lambda x: x[start:start + base_batch], base))
                last = jax.tree.map(lambda x: x[:, -1], phase_stats)
                pieces.append(to_host(state))
                stats.append(to_host(last))
            base = jax.tree.map(lambda *xs: np.concatenate(xs), *pieces)
            previous = decision
            base_stats = jax.tree.map(lambda *xs: np.concatenate(xs), *stats)
            if str(decision) not in saved["features"]:
                feats = to_host(jax.vmap(lambda s: meta_states(s, decision))(base_stats))
                saved["features"][str(decision)] = {
                    **{name: np.asarray(x) for name, x in feats.items()},
                    **{f"base.{k}": v for k, v in dataclass_fields(base_stats).items()}}
            if np.all(np.isfinite(flat)):
                continue
            kset = jnp.asarray(design.rollout_lengths[j], jnp.int32)
            rest = ks[decision:]  # the schedule's K after this decision

            def branch(state, k, key):
                return branch_score(dyna, state, k, rest, key)

            run_branches = jax.jit(shard_runs(branch, (0, 0, 0), lane_mesh))
            per_k = design.runs * design.replicates
            lane = np.arange(lanes)
            k_index, run_index = lane // per_k, (lane % per_k) // design.replicates
            replicate = lane % design.replicates
            decision_key = jax.random.fold_in(branch_root, decision)

            def lane_key(i, k, r):
                return fork_key(decision_key, i, k, r, design.common_random_numbers)

            keys = jax.vmap(lane_key)(jnp.asarray(run_index), jnp.asarray(k_index),
                                      jnp.asarray(replicate))
            # CPU seconds (all threads; a pause with SIGSTOP does not count) and forks of
            # the batches timed, not a process's first batch of a decision (it compiles):
            # the cost estimate of a design from this pilot.
            seconds = float(saved["seconds"].get(str(decision), 0.0))
            timed = int(saved["seconds"].get(f"{decision}.forks", 0))
            first = True
            for b0 in range(0, lanes, config.batch_size):
                sl = slice(b0, b0 + config.batch_size)
                if np.all(np.isfinite(flat[sl])):
                    continue
                t0, cpu0 = time.time(), time.process_time()
                states = jax.tree.map(lambda x: x[run_index[sl]], base)
                score = np.asarray(to_host(run_branches(states, kset[k_index[sl]],
                                                        keys[sl])), np.float64)
                if not np.all(np.isfinite(score)):
                    from experiments.study.records import DivergedError

                    raise DivergedError(f"decision {decision} batch "
                                        f"{b0 // config.batch_size + 1}: a non-finite score")
                flat[sl] = score
                elapsed = time.time() - t0
                if not first:
                    seconds += time.process_time() - cpu0
                    timed += config.batch_size
                first = False
                saved["scores"][str(decision)] = flat
                saved["seconds"][str(decision)] = seconds
                saved["seconds"][f"{decision}.forks"] = timed
                checkpoint.save(os.path.join(out, CKPT), saved)
                bar.update(config.batch_size)
                ksl = sorted(set(int(design.rollout_lengths[j][i]) for i in k_index[sl]))
                bar.write(f"decision {decision} batch {b0 // config.batch_size + 1}/"
                          f"{lanes // config.batch_size}: K={','.join(map(str, ksl))} mean "
                          f"score {score.mean():.1f}, {elapsed:.0f}s")
                sys.stdout.flush()
