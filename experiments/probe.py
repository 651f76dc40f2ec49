"""Where does META lose? Score studies' greedy metareasoners beside random meta-actions and
the schedules, on any env params, with seeds no study uses. The probe's
computation (its rows, seeds, resume and report); `tools.meta_probe` is its CLI (`main`),
and `experiments.screen` builds on it.

    python -m tools.meta_probe runs/acrobot-paper-projection --env-preset paper-train
    python -m tools.meta_probe runs/acrobot-paper-projection --env-preset paper-test
    python -m tools.meta_probe runs/acrobot-paper-projection --env-params gravity=11.0
    python -m tools.meta_probe runs/acrobot-paper-projection --randomised  # validation envs

A probe directory (``--out``, default ``runs/probe-<env>-<env params>``) holds one set of
inner runs: ``--runs`` seeds (``split(fold_in(PRNGKey(seed), j), batch-size)`` for batch
j, the same for every row: paired), one env (a preset of the studies' env, with
``--env-params`` overrides, or with ``--randomised`` run i's own params drawn from the
env's domain-randomisation distribution, `rlmeta.envs.randomisation`, with
``--params-seed``), and one inner config (the studies'). Its rows:

- ``META <name>``: each given study's metareasoner (its finished meta-training
  checkpoint), greedy (epsilon 0, not learning), starting at K = 0 as in a study's
  evaluation; a population study (``--meta.population``) gives one row per member,
  ``META <name>/seed-<s>``;
- with ``--ensemble NAME DIR ...``, ``META NAME``: every metareasoner of the DIRs acting
  as one, greedy on the mean of their Q-values (`rlmeta.meta.ensemble_state`);
- the baselines (``--baselines``, default all): ``RANDOM``, a uniformly random
  meta-policy (every decision UP, DOWN or NOOP with probability 1/3, from K = 0), and
  the schedules ``K=0``, ``K=16``, ``K=32``, ``DEC``, ``INC``, ``INC-DEC``. With
  ``--reuse-rows STUDY`` the schedules are that study's evaluation runs, taken rather than
  recomputed, where the probe scores exactly those runs (`reused_rows`).

Rows already in the directory are kept, so a later call with another study adds only its
META row (the baselines are computed once). Each row records the commit it was computed
at. Checkpointed after every batch (atomic); rerunning the same command resumes. Writes
``probe.md`` (scores, META minus every row paired over the seeds with 95% bootstrap
CIs, and every row's mean K per decision) and ``probe.json``.

The default seed root (`PROBE_SEED`) is one no study, ablation or screen uses; the
screen's validation envs use their own `VALIDATION_PARAMS_SEED` and `VALIDATION_SEED`.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np

from experiments.study import checkpoint

# Seed roots no study uses (studies: 0 and 0 + 1_000_003; ablation: 2_000_029).
PROBE_SEED = 3_000_017
# The metareasoner screen's validation envs (runs/screen-<env>/): run seeds and the
# params draw, both unused elsewhere.
VALIDATION_SEED = 4_000_037
VALIDATION_PARAMS_SEED = 5_000_011
SCHEDULES = ("K=0", "K=16", "K=32", "DEC", "INC", "INC-DEC")
RANDOM = "RANDOM"
CKPT = "checkpoint.msgpack"
TRAIN_CKPT = os.path.join("train", "checkpoint.msgpack")


def config_from_record(cls, record: dict):
    """Rebuild the frozen config dataclass ``cls`` from its JSON record (``asdict``):
    nested configs recursively, lists as tuples; a field the record lacks keeps its
    default (a field added after the record was written). ValueError for a recorded
    field ``cls`` does not have."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(record) - set(fields))
    if unknown:
        raise ValueError(f"{cls.__name__} has no field(s) {', '.join(unknown)}")
    values = {}
    for name, value in record.items():
        default = fields[name].default
        if dataclasses.is_dataclass(default) and isinstance(value, dict):
            value = config_from_record(type(default), value)
        elif isinstance(value, list):
            value = tuple(value)
        values[name] = value
    return cls(**values)


@dataclasses.dataclass(frozen=True)
class StudyMeta:
    """What the probe needs of one metareasoner: its study's env, inner and meta
    configs, and where it is (a study's, or one member of a study's population)."""

    name: str  # the row is "META <name>"
    directory: str
    env: str
    dyna: object  # DynaConfig
    meta: object  # MetaConfig (of one metareasoner: population 1)
    meta_episodes: int
    git_commit: str | None
    seed: int = 0  # its meta-training seed
    population: int = 1  # the study's population size S
    member: int | None = None  # its index in the population (None: a lone one)


def read_studies(directory: str) -> list[StudyMeta]:
    """The metareasoners of the study in ``directory`` (its config.json): one, named
    after the directory, or a population's S members, ``<directory name>/seed-<s>``.
    ValueError (one line) if it is not a study of ours with a meta-training checkpoint."""
    from experiments.study.stages import member_name
    from rlmeta.dyna import DynaConfig
    from rlmeta.meta import MetaConfig

    path = os.path.join(directory, "config.json")
    try:
        with open(path) as f:
            record = json.load(f)
        study = record["study"]
    except (OSError, ValueError, KeyError) as e:
        raise ValueError(f"{directory}: no study's config.json ({e})") from None
    if not os.path.exists(os.path.join(directory, TRAIN_CKPT)):
        raise ValueError(f"{directory}: no meta-training checkpoint ({TRAIN_CKPT})")
    meta = config_from_record(MetaConfig, study["meta"])
    name = os.path.basename(os.path.normpath(directory))
    common = dict(directory=directory, env=study["env"],
                  dyna=config_from_record(DynaConfig, study["dyna"]),
                  meta=dataclasses.replace(meta, population=1, members_in_parallel=1),
                  meta_episodes=int(study["meta_episodes"]),
                  git_commit=record.get("git_commit"), population=meta.population)
    seed = int(study.get("seed", 0))
    if meta.population == 1:
        return [StudyMeta(name=name, seed=seed, **common)]
    return [StudyMeta(name=f"{name}/{member_name(seed + s)}", seed=seed + s, member=s,
                      **common) for s in range(meta.population)]


def load_meta(study: StudyMeta, trainer):
    """The metareasoner's trained `MetaState` (read-only: nothing in the study changes);
    a population member's, sliced from the population's. ValueError if its
    meta-training is not finished."""
    import jax
    from flax import serialization

    from rlmeta.meta import make_population, member, population_keys

    saved = checkpoint.load(os.path.join(study.directory, TRAIN_CKPT), readonly=True)
    done = int(saved["next_batch"]) * study.meta.batch_size
    if done < study.meta_episodes:
        raise ValueError(f"{study.directory}: meta-training is not finished "
                         f"({done} of {study.meta_episodes} meta-episodes)")
    if study.member is None:
        template = trainer.init(jax.random.PRNGKey(0))
        return serialization.from_state_dict(template, saved["meta"])
    template = make_population(trainer).init(population_keys(0, study.population))
    return member(serialization.from_state_dict(template, saved["meta"]), study.member)


@dataclasses.dataclass(frozen=True)
class Ensemble:
    """A row that is several metareasoners acting as one: greedy on the mean of their
    Q-values (`rlmeta.meta.ensemble_state`)."""

    name: str  # the row is "META <name>"
    members: tuple  # StudyMeta of each member


def read_ensemble(spec: list[str]) -> Ensemble:
    """``--ensemble NAME DIR [DIR ...]``: every metareasoner of the DIRs (a population's
    members each). ValueError unless they share one meta config and meta-training."""
    if len(spec) < 2:
        raise ValueError("--ensemble takes a name, then at least one study directory")
    members = tuple(m for directory in spec[1:] for m in read_studies(directory))
    first = members[0]
    for m in members[1:]:
        if (m.meta, m.meta_episodes) != (first.meta, first.meta_episodes):
            raise ValueError(f"--ensemble: {m.directory} has another meta config or "
                             f"meta-training length than {first.directory}")
    names = [m.name for m in members]
    if len(set(names)) != len(names):
        raise ValueError(f"--ensemble: two members share a name: {names}")
    return Ensemble(name=spec[0], members=members)


def probe_identity(args, env_name: str, dyna) -> dict:
    """The fields that define a probe directory's runs (JSON-ready)."""
    return json.loads(json.dumps({
        "env": env_name, "env_preset": args.env_preset, "env_params": list(args.env_params),
        "randomised": args.randomised,
        "params_seed": args.params_seed if args.randomised else None,
        "seed": args.seed, "runs": args.runs, "batch_size": args.batch_size,
        "dyna": dataclasses.asdict(dyna)}))


def default_out(args, env_name: str) -> str:
    """``runs/probe-<env>-<preset>[-<overrides>][-randomised]``."""
    parts = [env_name.replace(":", "-"), args.env_preset, *args.env_params]
    if args.randomised:
        parts.append("randomised")
    return os.path.join("runs", "probe-" + "-".join(p.replace("=", "") for p in parts))


def baselines(args) -> list[str]:
    """The probe's baseline rows, in report order (``--baselines``; default RANDOM and
    every schedule)."""
    return [r for r in [RANDOM, *SCHEDULES] if r in args.baselines]


def compute(args, studies: list[StudyMeta], out: str, ensemble: Ensemble | None = None,
            reuse: str | None = None) -> dict:
    """Compute every missing row's batches, checkpointing after each; the results.
    ``ensemble``: one more META row; ``reuse``: a study whose evaluation supplies the
    schedule rows instead (`reused_rows`)."""
    import jax
    from tqdm import tqdm

    from experiments.study.records import (append_batch, check_finite, dataclass_fields,
                                           randomised_params)
    from rlmeta import schedules
    from rlmeta.dyna import make_dyna
    from rlmeta.envs import make, override, randomise
    from rlmeta.meta import ensemble_state, make_meta_trainer
    from rlmeta.parallel import batch_mesh, shard_runs, to_host

    first = studies[0]
    env, params = make(first.env, args.env_preset)
    params = override(params, list(args.env_params))
    limit = params.max_steps_in_episode
    dyna = make_dyna(env, first.dyna)
    mesh = batch_mesh(args.batch_size)
    axis = 0 if args.randomised else None
    b, num_batches = args.batch_size, args.runs // args.batch_size
    path = os.path.join(out, CKPT)
    results = dict(checkpoint.load(path)["results"]) if os.path.exists(path) else {}
    metas = {f"META {s.name}": s for s in studies}
    if ensemble is not None:
        metas[f"META {ensemble.name}"] = ensemble
    rows = [*metas, *baselines(args)]
    if reuse is not None:
        for row, records in reused_rows(args, first, reuse).items():
            if row in rows and len(np.asarray(dict(results.get(row, {})).get(
                    "score", []))) < args.runs:
                results[row] = records
                checkpoint.save(path, {"results": results})
                _note_row(out, row, None, reused_from=reuse)
    root = jax.random.PRNGKey(args.seed)

    def batch_params(j):
        if not args.randomised:
            return params
        key = jax.random.fold_in(jax.random.PRNGKey(args.params_seed), j)
        return randomise(first.env, params, key, b)

    built = {}  # (MetaConfig, ensemble) -> (trainer, jitted play): one compile each

    def players(config, as_ensemble=False):
        if (config, as_ensemble) not in built:
            trainer = make_meta_trainer(dyna, config, limit, mesh, ensemble=as_ensemble)
            built[config, as_ensemble] = (trainer, jax.jit(
                trainer.play_per_run_params if args.randomised else trainer.play))
        return built[config, as_ensemble]

    run_schedule = None
    done = sum(len(np.asarray(dict(results.get(r, {})).get("score", []))) for r in rows)
    with tqdm(total=len(rows) * args.runs, initial=done, desc="probe", unit="run",
              disable=not args.progress, dynamic_ncols=True) as bar:
        for row in rows:
            records = dict(results.get(row, {}))
            start = len(np.asarray(records["score"])) // b if records else 0
            if start >= num_batches:
                continue
            study = metas.get(row)
            if isinstance(study, Ensemble):
                trainer, play = players(study.members[0].meta, as_ensemble=True)
                lone = players(study.members[0].meta)[0]
                meta = ensemble_state([load_meta(m, lone) for m in study.members])
                epsilon = 0.0
            elif study is not None or row == RANDOM:
                # RANDOM plays with the first study's trainer: with epsilon 1 and no
                # learning its actions are uniform draws from the metareasoner's key,
                # whatever the network or its features (exploring starts only train).
                trainer, play = players(study.meta if study else first.meta)
                meta = (load_meta(study, trainer) if study
                        else trainer.init(jax.random.PRNGKey(args.seed)))
                epsilon = 0.0 if study else 1.0  # greedy, or uniformly random
            else:
                if run_schedule is None:
                    run_schedule = jax.jit(shard_runs(dyna.run, (0, axis, None), mesh))
                ks = schedules.rollout_lengths(row, first.dyna.num_phases,
                                               first.dyna.max_rollout_length)
            for j in range(start, num_batches):
                t0 = time.time()
                keys = jax.random.split(jax.random.fold_in(root, j), b)
                if study is not None or row == RANDOM:
                    episodes = to_host(play(meta, keys, batch_params(j), epsilon, False)[1])
                    stats, plans, score = episodes.stats, episodes.plans, episodes.score
                else:
                    stats, plans, score = to_host(run_schedule(keys, batch_params(j), ks)[1:])
                new = {"score": score, "rollout_lengths": plans.rollout_length,
                       **dataclass_fields(stats), **dataclass_fields(plans, "plan."),
                       **(randomised_params(first.env, params, batch_params(j))
                          if args.randomised else {})}
                check_finite(new, f"{row} batch {j + 1}")
                records = append_batch(records, new)
                results[row] = records
                checkpoint.save(path, {"results": results})
                _note_row(out, row, study)
                bar.update(b)
                bar.write(f"{row} batch {j + 1}/{num_batches}: mean score "
                          f"{np.mean(score):.1f}, {time.time() - t0:.0f}s")
                sys.stdout.flush()
    return results


def reused_rows(args, probe_study: StudyMeta, directory: str) -> dict:
    """``{schedule: records}`` of the finished schedule rows of the study in
    ``directory``, which are this probe's rows run for run: the probe scores on that
    study's test env (its env, ``paper-test`` preset and test params) with its
    evaluation seeds (``--seed`` = its seed + `EVAL_SEED_OFFSET`, ``--batch-size`` its
    eval batch size, ``--runs`` its eval runs) and its inner config, so the same
    programs on the same keys would compute the same runs
    (tests/test_cli.py::test_meta_probe_reproduces_the_study_and_resumes). ValueError
    naming what differs otherwise."""
    from experiments.study.stages import EVAL_CKPT, EVAL_SEED_OFFSET
    from rlmeta.dyna import DynaConfig
    from rlmeta.envs import study_presets

    try:
        with open(os.path.join(directory, "config.json")) as f:
            study = json.load(f)["study"]
    except (OSError, ValueError, KeyError) as e:
        raise ValueError(f"--reuse-rows: {directory}: no study's config.json ({e})") from None
    wanted = {"env": (study["env"], probe_study.env),
              "env preset": (study_presets(study["env"])[1], args.env_preset),
              "env params": (list(study.get("test_env_params", [])), list(args.env_params)),
              "randomised": (False, args.randomised),
              "seed": (int(study["seed"]) + EVAL_SEED_OFFSET, args.seed),
              "batch size": (int(study["eval_batch_size"]), args.batch_size),
              "runs": (int(study["eval_runs"]), args.runs),
              "inner config": (config_from_record(DynaConfig, study["dyna"]),
                               probe_study.dyna)}
    differ = [name for name, (theirs, ours) in wanted.items() if theirs != ours]
    if differ:
        raise ValueError(f"--reuse-rows: {directory} scored other runs than this probe "
                         f"(differs in: {', '.join(differ)})")
    results = dict(checkpoint.load(os.path.join(directory, EVAL_CKPT), readonly=True)
                   ["results"])
    return {row: dict(results[row]) for row in SCHEDULES if row in results
            and len(np.asarray(dict(results[row])["score"])) == args.runs}


def _record_path(out: str) -> str:
    return os.path.join(out, "config.json")


def _note_row(out: str, row: str, study, reused_from: str | None = None) -> None:
    """Record in config.json the commit a row was computed at, and a META's study (its
    population member, an ensemble's members) or the study a row was reused from."""
    from experiments.study.resume import git_commit, utc_now

    with open(_record_path(out)) as f:
        record = json.load(f)
    rows = record.setdefault("rows", {})
    if row in rows:
        return
    rows[row] = {"git_commit": git_commit(), "started": utc_now()}
    if reused_from is not None:
        rows[row]["reused_from"] = reused_from
    if isinstance(study, Ensemble):
        rows[row]["ensemble"] = [_describe(m) for m in study.members]
    elif study is not None:
        rows[row].update(_describe(study))
    checkpoint.atomic_write_text(_record_path(out), json.dumps(record, indent=2))


def _describe(study: StudyMeta) -> dict:
    """What config.json records of a META row's metareasoner."""
    described = dict(study=study.directory, study_git_commit=study.git_commit,
                     meta_episodes=study.meta_episodes, meta=dataclasses.asdict(study.meta))
    if study.member is not None:
        described.update(seed=study.seed, population=study.population, member=study.member)
    return described


def prepare(args, studies: list[StudyMeta], out: str,
            ensemble: Ensemble | None = None) -> None:
    """Check the studies (and an ensemble's members) agree and ``out`` holds this probe
    (or nothing); record it."""
    from experiments.study.output import check_output_path
    from experiments.study.resume import git_commit, utc_now

    first = studies[0]
    for s in [*studies[1:], *(ensemble.members if ensemble else ())]:
        if s.env != first.env or s.dyna != first.dyna:
            raise ValueError(f"{s.directory} has another env or inner config than "
                             f"{first.directory}: one probe holds one set of inner runs")
    names = [s.name for s in studies] + ([ensemble.name] if ensemble else [])
    if len(set(names)) != len(names):
        raise ValueError(f"two rows share a name (a study's directory or the ensemble's): "
                         f"{names}")
    check_output_path(out)
    identity = probe_identity(args, first.env, first.dyna)
    path = _record_path(out)
    if os.path.exists(path):
        with open(path) as f:
            recorded = json.load(f)["probe"]
        if recorded != identity:
            diff = sorted(k for k in identity if recorded.get(k) != identity[k])
            raise ValueError(f"{out} holds another probe (differs in: {', '.join(diff)}); "
                             "use another --out")
        return
    record = {"probe": identity, "created": utc_now(), "git_commit": git_commit()}
    checkpoint.atomic_write_text(path, json.dumps(record, indent=2))


def load_report(out: str) -> tuple[dict, dict] | None:
    """``({row: scores [runs]}, probe identity)`` from ``out``'s ``probe.json`` (the rows
    finished when `report` last wrote it); None without one."""
    path = os.path.join(out, "probe.json")
    if not os.path.exists(path):
        return None
    with open(path) as f:
        reported = json.load(f)
    return ({r: np.asarray(s, np.float64) for r, s in reported["scores"].items()},
            reported["probe"])


def report(out: str) -> str:
    """probe.md and probe.json from the checkpoint (every finished row); the markdown."""
    from experiments.study.report import mean_se, paired_difference

    with open(_record_path(out)) as f:
        record = json.load(f)
    probe = record["probe"]
    results = dict(checkpoint.load(os.path.join(out, CKPT))["results"])
    rows = [r for r in results
            if len(np.asarray(results[r]["score"])) == probe["runs"]]
    metas = [r for r in rows if r.startswith("META ")]
    order = metas + [r for r in [RANDOM, *SCHEDULES] if r in rows]
    scores = {r: np.asarray(results[r]["score"], np.float64) for r in order}
    env = (f"{probe['env']} {probe['env_preset']}"
           + (f" with {' '.join(probe['env_params'])}" if probe["env_params"] else "")
           + (f", each run's params drawn from the env's randomisation distribution "
              f"(params seed {probe['params_seed']})" if probe["randomised"] else ""))
    lines = [f"# Probe: {env}", "",
             f"n = {probe['runs']} inner runs per row, paired (seed root {probe['seed']}; "
             f"the same seeds, and env params, in every row). Score: the final greedy "
             f"evaluation; mean ± SE. META minus each row: paired mean ± SE "
             "[95% bootstrap CI]. Written by `python -m tools.meta_probe` "
             "(config.json records each row's commit).", ""]
    header = "| row | score |" + "".join(f" {m} minus row |" for m in metas)
    lines += [header, "|---|---|" + "---|" * len(metas)]
    table = {}
    for r in order:
        m, se = mean_se(scores[r])
        cells = []
        table[r] = {"mean": m, "se": se, "minus": {}}
        for meta in metas:
            if meta == r:
                cells.append(" |")
                continue
            d = paired_difference(scores[meta], scores[r])
            table[r]["minus"][meta] = d
            cells.append(f" {d['mean']:+.1f} ± {d['se']:.1f} "
                         f"[{d['ci95'][0]:+.1f}, {d['ci95'][1]:+.1f}] |")
        lines.append(f"| {r} | {m:.1f} ± {se:.1f} |" + "".join(cells))
    ks = {r: np.asarray(results[r]["rollout_lengths"], np.float64).mean(axis=0).tolist()
          for r in order}
    d = len(next(iter(ks.values()))) if ks else 0
    lines += ["", "Mean K per decision (K chosen at decision i, used for the planning "
              "after phase i):", "",
              "| row |" + "".join(f" {i + 1} |" for i in range(d)),
              "|---|" + "---|" * d]
    for r in order:
        lines.append(f"| {r} |" + "".join(f" {k:.1f} |" for k in ks[r]))
    populations = _populations(record.get("rows", {}), metas, scores)
    if populations:
        lines += ["", "Populations (each member a row above): the mean over members of "
                  "their mean scores, with a hierarchical bootstrap 95% CI (members, then "
                  "runs within each), and the SD of the members' means:", ""]
        lines += [f"- META {name}: {p['mean']:.1f} [{p['ci95'][0]:.1f}, "
                  f"{p['ci95'][1]:.1f}] over {p['members']} members; members' SD "
                  f"{p['members_sd']:.1f}" for name, p in populations.items()]
    text = "\n".join(lines) + "\n"
    checkpoint.atomic_write_text(os.path.join(out, "probe.md"), text)
    reported = {"probe": probe, "rows": table, "mean_rollout_length": ks,
                "scores": {r: scores[r].tolist() for r in order}}
    if populations:
        reported["populations"] = populations
    checkpoint.atomic_write_text(os.path.join(out, "probe.json"),
                                 json.dumps(reported, indent=2))
    return text


def _populations(noted: dict, metas: list[str], scores: dict) -> dict:
    """``{name: hierarchical_bootstrap + members_sd}`` of every population study whose
    members all have rows here (config.json's row notes name each member's study)."""
    from experiments.study.report import hierarchical_bootstrap

    groups: dict = {}
    for r in metas:
        info = noted.get(r, {})
        if "member" in info:
            groups.setdefault(info["study"], (info["population"], []))[1].append(r)
    out = {}
    for directory, (size, rows) in groups.items():
        if len(rows) == size:
            stacked = np.stack([scores[r] for r in rows])
            name = os.path.basename(os.path.normpath(directory))
            out[name] = {**hierarchical_bootstrap(stacked), "rows": rows,
                         "members_sd": float(stacked.mean(axis=1).std(ddof=1))}
    return out


def parse(argv):
    """argv -> argparse namespace (SystemExit 2 with one line on bad input)."""
    parser = argparse.ArgumentParser(
        prog="python -m tools.meta_probe", description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("studies", nargs="+", help="study directories (finished "
                        "meta-training) whose greedy META to score")
    parser.add_argument("--env-preset", default="paper-train",
                        help="the env preset to score on (default paper-train)")
    parser.add_argument("--env-params", nargs="*", default=[], metavar="NAME=VALUE",
                        help="overrides of the preset's params")
    parser.add_argument("--randomised", action="store_true",
                        help="each run draws its own params from the env's "
                        "randomisation distribution about the preset (validation envs)")
    parser.add_argument("--params-seed", type=int, default=VALIDATION_PARAMS_SEED,
                        help="seed root of the randomised params (batch j: "
                        "fold_in(PRNGKey(seed), j))")
    parser.add_argument("--seed", type=int, default=PROBE_SEED,
                        help=f"seed root of the runs (default {PROBE_SEED}, unused by "
                        "any study)")
    parser.add_argument("--runs", type=int, default=32, help="runs per row (paired)")
    parser.add_argument("--batch-size", type=int, default=32,
                        help="runs per vmapped batch (one checkpoint each)")
    parser.add_argument("--out", default=None, help="probe directory (default "
                        "runs/probe-<env>-<preset>...)")
    parser.add_argument("--ensemble", nargs="+", metavar="NAME_THEN_DIRS", default=None,
                        help="one more row, META NAME: every metareasoner of the given "
                        "study directories (a population's members each) acting greedily "
                        "on the mean of their Q-values; e.g. --ensemble pop runs/a runs/b")
    parser.add_argument("--baselines", nargs="*", choices=[RANDOM, *SCHEDULES],
                        default=[RANDOM, *SCHEDULES], metavar="ROW",
                        help="the baseline rows (default RANDOM and every schedule)")
    parser.add_argument("--reuse-rows", default=None, metavar="STUDY",
                        help="take the schedule rows from this study's evaluation instead "
                        "of computing them: the probe must score its runs (its test env, "
                        "--seed its seed + 1000003, its --batch-size and --runs)")
    parser.add_argument("--stage", choices=("all", "run", "report"), default="all")
    parser.add_argument("--no-progress", dest="progress", action="store_false")
    args = parser.parse_args(argv)
    for name in ("runs", "batch_size"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.runs % args.batch_size:
        parser.error(f"--runs ({args.runs}) must be a multiple of --batch-size "
                     f"({args.batch_size})")
    for name in ("seed", "params_seed"):
        if not 0 <= getattr(args, name) < 2**32:
            parser.error(f"--{name.replace('_', '-')} must be in [0, 2**32)")
    return args


def main(argv=None) -> int:
    """The CLI: check the studies and the probe directory, compute, report."""
    from experiments.study.cli import exit_status, run_stages
    from experiments.study.lock import StudyLock

    args = parse(sys.argv[1:] if argv is None else argv)
    try:
        studies = [m for d in args.studies for m in read_studies(d)]
        ensemble = read_ensemble(args.ensemble) if args.ensemble is not None else None
        from rlmeta.envs import make, override, randomisation

        _, params = make(studies[0].env, args.env_preset)
        override(params, list(args.env_params))
        if args.randomised and not randomisation.has_distribution(studies[0].env):
            raise ValueError(f"--randomised: {studies[0].env} declares no "
                             "randomisation distribution")
        out = args.out or default_out(args, studies[0].env)
        prepare(args, studies, out, ensemble)
        if args.reuse_rows:
            reused_rows(args, studies[0], args.reuse_rows)  # refused before any run
        lock = StudyLock(out).acquire()
    except (ValueError, OSError) as e:
        return exit_status(e, unwritable=2)

    def stages():
        if args.stage in ("all", "run"):
            compute(args, studies, out, ensemble, args.reuse_rows)
        if args.stage in ("all", "report"):
            print(report(out), end="")

    try:  # a ValueError now is a resumed probe that does not match: exit 3, as a checkpoint
        return run_stages(stages, bad_input=3)
    finally:
        lock.release()


if __name__ == "__main__":
    sys.exit(main())
