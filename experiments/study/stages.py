"""The study's stages: `train`, `evaluate`, `report` (driven by `experiments.run`).

Seeds: meta-training batch j uses run keys ``split(fold_in(PRNGKey(seed), j), B)``;
evaluation batch j uses ``split(fold_in(PRNGKey(seed + EVAL_SEED_OFFSET), j), b)`` for
*every* approach, so all approaches are scored on the same inner seeds (common random
numbers) and no evaluation seed was seen in training.

Several processes (docs/scaling.md): every process runs these same functions on the same
inputs; results are gathered to every process (`to_host`), and only process 0 writes
checkpoints and prints progress. ``--out`` must be on a filesystem all hosts share, so
that every process resumes from the same checkpoint.
"""

from __future__ import annotations

import json
import os
import sys
import time

import jax
import numpy as np
from flax import serialization
from tqdm import tqdm

from experiments.study import checkpoint
from experiments.study.checkpoint import CheckpointError
from experiments.study.records import (append_batch, check_finite, dataclass_fields,
                                       randomised_params)
from rlmeta import schedules
from rlmeta.dyna import make_dyna
from rlmeta.meta import make_meta_trainer, make_population, member, population_keys
from rlmeta.parallel import batch_mesh, is_main_process, shard_runs, to_host

EVAL_SEED_OFFSET = 1_000_003
# Domain-randomised meta-training (meta.domain_randomisation): batch j's env params are
# `rlmeta.envs.randomise(env, paper-train params, fold_in(PRNGKey(seed +
# RANDOMISATION_SEED_OFFSET), j), B)`, a stream apart from the run keys.
RANDOMISATION_SEED_OFFSET = 7_000_003
TRAIN_CKPT = os.path.join("train", "checkpoint.msgpack")
EVAL_CKPT = os.path.join("evaluate", "checkpoint.msgpack")


# (env, dyna config, meta config, episode limit, batch size) -> (env, dyna, trainer, mesh,
# jitted play). Training and evaluation in one process (the default --stage all) then
# trace and compile the metareasoner's `play` once: the env object is the same for both
# splits (only the params, an argument, differ), so the two programs are one.
_BUILT: dict = {}


def _setup(config, split, batch_size):
    """``(env, params, dyna, trainer, mesh, play)`` of ``split``; ``play`` is the jitted
    `trainer.play`, shared by every call with the same static setup."""
    from experiments.study.config import study_env

    env, params = study_env(config, split)
    key = (id(env), config.dyna, config.meta, int(params.max_steps_in_episode), batch_size)
    if key not in _BUILT or _BUILT[key][0] is not env:
        dyna = make_dyna(env, config.dyna)
        mesh = batch_mesh(batch_size)
        trainer = make_meta_trainer(dyna, config.meta, params.max_steps_in_episode, mesh)
        _BUILT[key] = (env, dyna, trainer, mesh, jax.jit(trainer.play))
    _, dyna, trainer, mesh, play = _BUILT[key]
    return env, params, dyna, trainer, mesh, play


# (trainer, per-run params, members in parallel or 0 for one metareasoner) -> the jitted
# play of meta-training, where it is not `_setup`'s: compiled once per process.
_TRAINING_PLAY: dict = {}


def _training_play(config, trainer, play):
    """The jitted play of meta-training: ``play`` (`_setup`'s), or with per-run env params
    (domain randomisation) or a population, its own, built once per trainer."""
    randomised, population = config.meta.domain_randomisation, config.meta.population > 1
    if not (randomised or population):
        return play
    key = (id(trainer), randomised, config.meta.members_in_parallel if population else 0)
    if key not in _TRAINING_PLAY or _TRAINING_PLAY[key][0] is not trainer:
        players = make_population(trainer, config.meta.members_in_parallel) \
            if population else trainer
        _TRAINING_PLAY[key] = (trainer, jax.jit(
            players.play_per_run_params if randomised else players.play))
    return _TRAINING_PLAY[key][1]


def _save(path, tree):
    if is_main_process():
        checkpoint.save(path, tree)


def _write(bar, line):
    if is_main_process():
        bar.write(line)
        sys.stdout.flush()  # a log file sees each batch line as it is written


def member_seeds(config) -> list[int]:
    """The seeds of the study's metareasoners: ``[seed]``, or with ``meta.population`` S
    the S seeds ``seed .. seed + S - 1`` (member s is the metareasoner of seed + s)."""
    return [config.seed + s for s in range(config.meta.population)]


def member_name(seed: int) -> str:
    """A population member's name in the training records: ``seed-<seed>``."""
    return f"seed-{seed}"


def member_records(seed: int, population: int, records: dict) -> dict:
    """``{seed: records}`` of each metareasoner of a study with master ``seed`` and
    ``meta.population`` (a lone one's training records are flat, a population's keyed by
    `member_name`)."""
    if population == 1:
        return {seed: records}
    return {seed + s: dict(records[member_name(seed + s)]) for s in range(population)}


def fresh_meta(config, trainer):
    """The study's untrained metareasoner(s): `MetaTrainer.init` of ``PRNGKey(seed)``, or a
    population's members stacked (`rlmeta.meta.population_keys`)."""
    if config.meta.population == 1:
        return trainer.init(jax.random.PRNGKey(config.seed))
    return make_population(trainer).init(population_keys(config.seed, config.meta.population))


def load_train(config, out, trainer):
    """``(meta_state, next_batch, records)`` from the training checkpoint (or fresh); a
    population's meta state has a leading member axis."""
    meta = fresh_meta(config, trainer)
    path = os.path.join(out, TRAIN_CKPT)
    if not checkpoint.exists(path):
        return meta, 0, {}
    # Only process 0 sets a damaged checkpoint aside (the others read the previous one).
    saved = checkpoint.load(path, readonly=not is_main_process())
    try:
        meta = serialization.from_state_dict(meta, saved["meta"])
        return meta, int(saved["next_batch"]), dict(saved["records"])
    except (KeyError, ValueError, TypeError) as e:
        raise CheckpointError(f"{path} does not match this study ({e})") from None


def train(config, out):
    """Meta-train for ``config.meta_episodes`` on the train env (paper-train for our envs),
    checkpointing every batch; with ``meta.population`` S, S metareasoners as one
    program (`rlmeta.meta.make_population`), member s with every stream of seed + s:
    its run keys, its metareasoner's init key, its randomised env params."""
    _, params, _, trainer, _, play = _setup(config, "train", config.meta.batch_size)
    play = _training_play(config, trainer, play)
    randomised = config.meta.domain_randomisation
    seeds = member_seeds(config)
    population = config.meta.population > 1
    if randomised:
        from rlmeta.envs import randomise
    b = config.meta.batch_size
    num_batches = config.meta_episodes // b
    meta, start, records = load_train(config, out, trainer)
    if start >= num_batches:
        return
    roots = [jax.random.PRNGKey(s) for s in seeds]
    params_roots = [jax.random.PRNGKey(s + RANDOMISATION_SEED_OFFSET) for s in seeds]
    stack = (lambda trees: jax.tree.map(lambda *x: np.stack(x), *trees)) if population \
        else (lambda trees: trees[0])
    unstack = (lambda tree: [member(tree, i) for i in range(len(seeds))]) if population \
        else (lambda tree: [tree])
    # The learn flag is traced: the frozen evaluation of META reuses this compilation.
    with tqdm(total=config.meta_episodes, initial=start * b, desc="meta-train", unit="ep",
              disable=not (config.progress and is_main_process()), dynamic_ncols=True) as bar:
        for j in range(start, num_batches):
            keys = stack([jax.random.split(jax.random.fold_in(root, j), b) for root in roots])
            # Every member has played as many meta-episodes: one epsilon for all.
            epsilon = float(config.meta.epsilon(int(np.ravel(meta.episodes)[0])))
            t0 = time.time()
            member_params = ([randomise(config.env, params, jax.random.fold_in(root, j), b)
                              for root in params_roots] if randomised else [params])
            run_params = stack(member_params) if randomised else params
            meta, episodes = to_host(play(meta, keys, run_params, epsilon, True))
            for i, (seed, played) in enumerate(zip(seeds, unstack(episodes))):
                new = {"score": played.score, "rollout_lengths": played.rollout_lengths,
                       "actions": played.actions, "rewards": played.rewards,
                       "epsilon": np.full((b,), epsilon, np.float32),
                       **dataclass_fields(played.stats),
                       **dataclass_fields(played.plans, "plan."),
                       **(randomised_params(config.env, params, member_params[i])
                          if randomised else {})}
                where = f"meta-training batch {j + 1}" + (
                    f", member {member_name(seed)}" if population else "")
                check_finite(new, where)
                if population:
                    records[member_name(seed)] = append_batch(
                        dict(records.get(member_name(seed), {})), new)
                else:
                    records = append_batch(records, new)
            _save(os.path.join(out, TRAIN_CKPT),
                  {"meta": meta, "next_batch": j + 1, "records": records})
            bar.update(b)
            members_text = (" (members " + ", ".join(
                f"{np.mean(p.score):.1f}" for p in unstack(episodes)) + ")"
                if population else "")
            _write(bar, f"meta-batch {j + 1}/{num_batches}: "
                        f"score {np.mean(episodes.score):.1f}{members_text}, "
                        f"mean K {np.mean(episodes.rollout_lengths):.1f}, epsilon {epsilon:.2f}, "
                        f"{time.time() - t0:.0f}s")


def _heuristic_runner(dyna, mesh):
    return jax.jit(shard_runs(dyna.run, (0, None, None), mesh))


def evaluate(config, out):
    """Score every approach with ``eval_runs`` inner runs on the test env (paper-test for
    our envs)."""
    _, params, dyna, trainer, mesh, play = _setup(config, "test", config.eval_batch_size)
    path = os.path.join(out, EVAL_CKPT)
    done = (dict(checkpoint.load(path, readonly=not is_main_process())["results"])
            if checkpoint.exists(path) else {})
    b = config.eval_batch_size
    num_batches = config.eval_runs // b
    total = len(config.approaches) * config.eval_runs
    finished = sum(len(np.asarray(done[a]["score"])) for a in done if a in config.approaches)
    root = jax.random.PRNGKey(config.seed + EVAL_SEED_OFFSET)
    run_heuristic = frozen = None
    with tqdm(total=total, initial=finished, desc="evaluate", unit="run",
              disable=not (config.progress and is_main_process()), dynamic_ncols=True) as bar:
        for approach in config.approaches:
            records = dict(done.get(approach, {}))
            start = len(np.asarray(records["score"])) // b if records else 0
            for j in range(start, num_batches):
                keys = jax.random.split(jax.random.fold_in(root, j), b)
                if approach == "META":
                    if frozen is None:
                        meta, next_batch, _ = load_train(config, out, trainer)
                        if next_batch * config.meta.batch_size < config.meta_episodes:
                            raise CheckpointError(
                                "the metareasoner is not trained yet: run --stage train first")
                        frozen = meta
                    episodes = to_host(play(frozen, keys, params, 0.0, False)[1])
                    new = {"score": episodes.score, "rollout_lengths": episodes.rollout_lengths,
                           **dataclass_fields(episodes.stats),
                           **dataclass_fields(episodes.plans, "plan.")}
                else:
                    run_heuristic = run_heuristic or _heuristic_runner(dyna, mesh)
                    ks = schedules.rollout_lengths(approach, config.dyna.num_phases,
                                                   config.dyna.max_rollout_length)
                    stats, plans, score = to_host(run_heuristic(keys, params, ks)[1:])
                    # The K each run used (the planning's record, after the cap).
                    new = {"score": score, "rollout_lengths": plans.rollout_length,
                           **dataclass_fields(stats), **dataclass_fields(plans, "plan.")}
                check_finite(new, f"{approach} evaluation batch {j + 1}")
                records = append_batch(records, new)
                done[approach] = records
                _save(path, {"results": done})
                bar.update(b)
                _write(bar, f"{approach} batch {j + 1}/{num_batches}: "
                            f"mean score {np.mean(np.asarray(new['score'])):.1f}")


def report(config, out):
    """Write the results table, CSV/JSON and figures from the checkpoints."""
    from experiments.study import report as reporting

    eval_path = os.path.join(out, EVAL_CKPT)
    if not checkpoint.exists(eval_path):
        raise CheckpointError(f"no evaluation results in {out}: run --stage evaluate first")
    # A fallback to a previous checkpoint (a batch short) is not reported from: the
    # report would overwrite the full one.
    fell_back = []
    results = dict(checkpoint.load(eval_path, warn=fell_back.append)["results"])
    train_records = _train_records(out, warn=fell_back.append)
    if config.compare_to:  # another study's directory: read only
        other_path = os.path.join(config.compare_to, EVAL_CKPT)
        other = dict(checkpoint.load(other_path, readonly=True,
                                     warn=fell_back.append)["results"])
        other_records = _train_records(config.compare_to, readonly=True,
                                       warn=fell_back.append)
    if fell_back:
        raise CheckpointError(f"{fell_back[0]}; the report needs the batch it lost: rerun "
                              "the study's command (it redoes that batch) first")
    reporting.write_all(config, out, results, train_records)
    if config.compare_to:
        paired = evaluation_seeds_match(_load_record(config.compare_to).get("study", {}),
                                        _load_record(out).get("study", {}))
        rows = reporting.comparison(other, results, config.approaches, paired)
        text = reporting.comparison_markdown(rows, config.compare_to, out)
        # How META got there: its K schedules and the meta-training of each study.
        schedules = {"before": reporting.schedule(other), "after": reporting.schedule(results)}
        blocks = {side: reporting.meta_training_blocks(records) if records else None
                  for side, records in (("before", other_records), ("after", train_records))}
        against = reporting.meta_against_before(other, results) if paired else {}
        for part in (reporting.meta_against_before_markdown(against, config.compare_to, out),
                     reporting.schedule_comparison_markdown(schedules["before"],
                                                            schedules["after"]),
                     reporting.meta_training_comparison_markdown(blocks["before"],
                                                                 blocks["after"])):
            if part:
                text += "\n" + part
        checkpoint.atomic_write_text(os.path.join(out, "comparison.md"), text)
        checkpoint.atomic_write_text(os.path.join(out, "comparison.json"), json.dumps(
            {"before": config.compare_to, "after": out, "approaches": rows,
             "meta_against_before": against, "meta_schedule": schedules,
             "meta_training_blocks": blocks}, indent=2))
        print(text, end="")


def _train_records(out: str, **load) -> dict | None:
    """The meta-training records in ``out``'s train checkpoint; None without one.
    ``load``: keyword arguments of `checkpoint.load` (``readonly``, ``warn``)."""
    path = os.path.join(out, TRAIN_CKPT)
    return dict(checkpoint.load(path, **load)["records"]) if checkpoint.exists(path) else None


def _load_record(out: str, required: bool = False) -> dict:
    """The study's ``config.json`` in ``out``: {} without one, unless ``required``."""
    path = os.path.join(out, "config.json")
    if not required and not os.path.exists(path):
        return {}
    with open(path) as f:
        return json.load(f)


def evaluation_seeds_match(before: dict, after: dict) -> bool:
    """Whether two studies' ``config.json["study"]`` records scored run i of every
    approach on the same env with the same seed: the same env, test env params, master
    seed and evaluation batch size (the evaluation keys are
    ``split(fold_in(PRNGKey(seed + EVAL_SEED_OFFSET), j), eval_batch_size)``, `evaluate`).
    A record without test env params predates the option: it had none."""
    before, after = ({"test_env_params": [], **r} for r in (before, after))
    fields = ("env", "test_env_params", "seed", "eval_batch_size")
    return all(k in before and k in after and before[k] == after[k] for k in fields)


def status(out: str, per: int = 100) -> str:
    """The progress of the study in ``out``, read from its config.json and checkpoints
    (read-only: safe while the study runs, since checkpoints are replaced atomically).

    Uses the study's recorded options (not the command's): meta-training batches done,
    mean meta-episode score and K per ``per`` meta-episodes, runs scored per approach with
    their mean ± SE, and whether the report is written. A bad latest checkpoint is read
    from its previous one, and a ``fallback:`` line says which fallback a resume would
    make (nothing is renamed here: `checkpoint.load` with ``readonly``).
    """
    from experiments.study.report import mean_se

    record = _load_record(out, required=True)
    study = record["study"]
    fallbacks = []  # checkpoints a resume would replace by their previous one
    lines = [f"{out}: {study['env']} study ({study['preset']} preset), started "
             f"{record.get('created', '?')} at commit {record.get('git_commit') or 'unknown'}"]
    if "META" in study["approaches"]:
        batch = study["meta"]["batch_size"]
        path = os.path.join(out, TRAIN_CKPT)
        saved = (checkpoint.load(path, readonly=True, warn=fallbacks.append)
                 if checkpoint.exists(path) else {"next_batch": 0})
        done = int(saved["next_batch"])
        lines.append(f"train: {done}/{study['meta_episodes'] // batch} meta-batches "
                     f"({done * batch} of {study['meta_episodes']} meta-episodes)")
        population = int(study["meta"].get("population", 1))
        if population > 1:
            lines[-1] += (f", a population of {population} (seeds {study['seed']}-"
                          f"{study['seed'] + population - 1})")
        if done:
            records = dict(saved["records"])
            members = ({"": records} if population == 1 else
                       {f"member {member_name(seed)}: ": own for seed, own in
                        member_records(study["seed"], population, records).items()})
            for name, own in members.items():
                score = np.asarray(own["score"], np.float64)
                k = np.asarray(own["rollout_lengths"], np.float64).mean(axis=-1)
                starts = range(0, len(score), per)
                last = len(score) - starts[-1]
                tail = f" (the last over {last})" if last < per else ""
                lines.append(f"  {name}mean score per {per} meta-episodes{tail}: "
                             + ", ".join(f"{score[i:i + per].mean():.1f}" for i in starts))
                lines.append(f"  {name}mean K per {per} meta-episodes{tail}: "
                             + ", ".join(f"{k[i:i + per].mean():.1f}" for i in starts))
    path = os.path.join(out, EVAL_CKPT)
    results = (dict(checkpoint.load(path, readonly=True, warn=fallbacks.append)["results"])
               if checkpoint.exists(path) else {})
    for approach in study["approaches"]:
        score = np.asarray(dict(results.get(approach, {})).get("score", []), np.float64)
        line = f"evaluate {approach}: {len(score)}/{study['eval_runs']} runs"
        if len(score):
            line += " (mean {:.1f} ± {:.1f})".format(*mean_se(score))
        lines.append(line)
    written = os.path.exists(os.path.join(out, "results.md"))
    lines.append("report: " + ("results.md written" if written else "not written yet"))
    lines += [f"fallback: {line}" for line in fallbacks]
    return "\n".join(lines)
