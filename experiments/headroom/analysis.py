"""The headroom study's estimators (numpy): what forks of real runs say about any
controller of K at one decision.

The data of one decision is ``scores [N, K, R]``: N base runs (the schedule's own run up
to the decision), each forked into every K of the study's set for that one phase, R
continuation replicates each (the rest of the run under the schedule, then the final
evaluation); ``own`` is the index of the schedule's own K. With common random numbers
replicate r of every K of a run shares its continuation key; without, every branch has
its own. Every estimator below is valid under both designs: noise is always measured
from replicates paired by index (``d_ikr = Y_ikr - Y_i,own,r``), which under independent
keys is an arbitrary but valid pairing.

Each answer has a 95% CI from a bootstrap over runs (a run keeps its replicates, so the
replicates are the error term within it), percentile intervals, `BOOTSTRAP` resamples
from a fixed seed (the same numbers on every call):

- a. `mean_effects`: each K's mean effect against the schedule's own K, paired;
- b. `state_share`: the share of the final score's variance that the run's state at the
  decision fixes, the intraclass correlation of the replicates of one run (one-way
  random effects per K, the variance components pooled over K);
- c. `heterogeneity`: the SD across runs of each K's per-run effect beyond continuation
  noise, pooled over K, and the runs x K interaction's F test against the within-run
  K x replicate residual (the error term under either design);
- d. `oracle_gain`: the one-step gain of a controller that sees the run's whole state,
  cross-fitted: each run's K chosen on one half of its replicates and scored on the
  other, both ways. A lower bound on the oracle's gain (the choice on R/2 replicates is
  noisy; the bound tightens as R grows); without the cross-fitting (the in-sample
  maximum) it is biased up, since noise alone makes some K look best;
- e. `feature_gain`: a ridge regression of each K's per-run effect on the meta-state,
  fitted on the other runs (leave one run out), picks the held-out run's K, scored on
  all of its replicates; with no features it is the best constant deviation chosen on
  the other runs.

`power` turns a pilot's noise into the design's sizes (`choose_design`).
"""

from __future__ import annotations

import math

import numpy as np

BOOTSTRAP = 2000
BOOTSTRAP_SEED = 0
RIDGE = 1.0  # penalty on standardised features (the intercept is not penalised)


def _check(scores, own):
    scores = np.asarray(scores, np.float64)
    if scores.ndim != 3:
        raise ValueError(f"scores must be [runs, K, replicates], got shape {scores.shape}")
    n, k, r = scores.shape
    if n < 2 or k < 2 or r < 2:
        raise ValueError(f"need >= 2 runs, K and replicates, got {scores.shape}")
    if not 0 <= own < k:
        raise ValueError(f"own K index {own} outside [0, {k})")
    if not np.all(np.isfinite(scores)):
        raise ValueError("scores must be finite")
    return scores


def _resamples(n: int) -> np.ndarray:
    """``[BOOTSTRAP, n]`` run indices (fixed seed: every call draws the same)."""
    return np.random.default_rng(BOOTSTRAP_SEED).integers(0, n, size=(BOOTSTRAP, n))


def _interval(values) -> list[float]:
    lo, hi = np.percentile(np.asarray(values, np.float64), [2.5, 97.5], axis=0)
    return [float(lo), float(hi)]


def _mean_ci(per_run) -> dict:
    """Mean, SE and bootstrap CI of a per-run quantity ``[N]``."""
    per_run = np.asarray(per_run, np.float64)
    means = per_run[_resamples(per_run.shape[0])].mean(axis=1)
    return {"mean": float(per_run.mean()),
            "se": float(per_run.std(ddof=1) / math.sqrt(per_run.shape[0])),
            "ci95": _interval(means)}


def per_run_effects(scores, own):
    """``(effects [N, K], noise variance [N, K])``: each run's mean effect of each K
    against its own K over the replicates, and that mean's noise variance, the paired
    replicate differences' variance over R (0 in the own column)."""
    scores = _check(scores, own)
    diff = scores - scores[:, own:own + 1, :]
    r = scores.shape[2]
    return diff.mean(axis=2), diff.var(axis=2, ddof=1) / r


def mean_effects(scores, own) -> list[dict]:
    """a. Per K: the mean over runs of the per-run effect (paired), SE and CI."""
    effects, _ = per_run_effects(scores, own)
    return [_mean_ci(effects[:, j]) for j in range(effects.shape[1])]


def _variance_components(scores):
    """Pooled over K: (between-run variance, within-run variance) of one-way random
    effects per K (ANOVA estimators; the between part may come out negative)."""
    r = scores.shape[2]
    within = scores.var(axis=2, ddof=1).mean(axis=0)  # [K] MSW
    between = (scores.mean(axis=2).var(axis=0, ddof=1) * r - within) / r  # [K]
    return float(between.mean()), float(within.mean())


def state_share(scores) -> dict:
    """b. The intraclass correlation: between-run variance over total, the variance
    components pooled over K; its CI from the bootstrap over runs."""
    scores = np.asarray(scores, np.float64)

    def icc(s):
        b, w = _variance_components(s)
        return b / (b + w) if b + w > 0 else 0.0

    boot = [icc(scores[idx]) for idx in _resamples(scores.shape[0])]
    between, within = _variance_components(scores)
    return {"icc": float(icc(scores)), "ci95": _interval(boot),
            "between_sd": math.sqrt(max(between, 0.0)), "within_sd": math.sqrt(within)}


def _interaction(scores):
    """(interaction MS, residual MS, df1, df2) of runs x K, the residual the within-run
    K x replicate interaction (the error term with or without common random numbers)."""
    n, k, r = scores.shape
    cell = scores.mean(axis=2)  # [N, K]
    run = cell.mean(axis=1, keepdims=True)
    col = cell.mean(axis=0, keepdims=True)
    grand = cell.mean()
    ms_int = r * np.sum((cell - run - col + grand) ** 2) / ((n - 1) * (k - 1))
    block = scores.mean(axis=1, keepdims=True)  # [N, 1, R]: replicate r of run i
    resid = scores - cell[:, :, None] - block + run[:, :, None]
    ms_err = np.sum(resid ** 2) / (n * (k - 1) * (r - 1))
    return float(ms_int), float(ms_err), (n - 1) * (k - 1), n * (k - 1) * (r - 1)


def _heterogeneity_variance(scores, own):
    """Per K (own's is 0): variance over runs of the per-run effect minus its mean
    noise variance; pooled: their mean over the other K."""
    effects, noise = per_run_effects(scores, own)
    tau2 = effects.var(axis=0, ddof=1) - noise.mean(axis=0)
    tau2[own] = 0.0
    others = [j for j in range(scores.shape[1]) if j != own]
    return tau2, float(tau2[others].mean())


def heterogeneity(scores, own) -> dict:
    """c. The SD across runs of the per-run effect beyond continuation noise, per K and
    pooled over K (its CI from the bootstrap of the variance, then the square root of
    its clipped ends), and the runs x K interaction's F test."""
    from scipy import stats

    scores = _check(scores, own)
    tau2, pooled = _heterogeneity_variance(scores, own)
    boot = np.array([_heterogeneity_variance(scores[idx], own)[1]
                     for idx in _resamples(scores.shape[0])])
    lo, hi = _interval(boot)
    ms_int, ms_err, df1, df2 = _interaction(scores)
    f = ms_int / ms_err if ms_err > 0 else float("inf")
    r = scores.shape[2]
    return {"sd": math.sqrt(max(pooled, 0.0)), "variance": pooled,
            "ci95": [math.sqrt(max(lo, 0.0)), math.sqrt(max(hi, 0.0))],
            "per_k_sd": [math.sqrt(max(t, 0.0)) for t in tau2],
            "interaction_sd": math.sqrt(max((ms_int - ms_err) / r, 0.0)),
            "f": float(f), "df": [df1, df2], "p": float(stats.f.sf(f, df1, df2))}


def oracle_per_run(scores, own, cross_fit: bool = True) -> np.ndarray:
    """``[N]`` each run's one-step gain when its K is chosen from its own replicates:
    cross-fitted (chosen on the first half, scored on the second, and the reverse,
    averaged), or in-sample (``cross_fit=False``: the largest of its mean effects,
    biased up)."""
    scores = _check(scores, own)
    r = scores.shape[2]
    if not cross_fit:
        return per_run_effects(scores, own)[0].max(axis=1)
    if r % 2:
        raise ValueError(f"the cross-fitted oracle needs an even number of replicates, got {r}")
    halves = (scores[:, :, : r // 2], scores[:, :, r // 2:])
    gains = []
    for pick, score in (halves, halves[::-1]):
        chosen = np.argmax(pick.mean(axis=2), axis=1)  # [N]
        effect = score.mean(axis=2) - score[:, own, :].mean(axis=1, keepdims=True)
        gains.append(effect[np.arange(scores.shape[0]), chosen])
    return 0.5 * (gains[0] + gains[1])


def oracle_gain(scores, own, cross_fit: bool = True) -> dict:
    """d. The oracle's one-step gain (`oracle_per_run`): mean, SE and CI over runs."""
    return _mean_ci(oracle_per_run(scores, own, cross_fit))


def _design_matrix(features, weights):
    """``[N, 1 + F']``: an intercept, then the features standardised with the runs'
    weighted mean and SD (a feature constant over the runs carries nothing and is
    dropped). Only features enter: no outcome leaks into the scaling."""
    w = weights / weights.sum()
    mean = w @ features
    sd = np.sqrt(w @ (features - mean) ** 2)
    keep = sd > 1e-9 * (1.0 + np.abs(mean))
    scaled = (features[:, keep] - mean[keep]) / sd[keep]
    return np.concatenate([np.ones((features.shape[0], 1)), scaled], axis=1)


def leave_one_out_predictions(effects, features, weights=None, ridge: float = RIDGE):
    """``[N, K]``: each run's predicted per-run effects from a ridge regression (each K's
    column on the standardised features, intercept unpenalised) fitted on every other
    run, weighted by ``weights`` (bootstrap multiplicities: all copies of a run are left
    out together). Closed form: with ``H = X (X'WX + P)^-1 X'``, the prediction without
    run i is ``y_i - (y_i - yhat_i) / (1 - w_i H_ii)`` (Sherman-Morrison)."""
    effects = np.asarray(effects, np.float64)
    n = effects.shape[0]
    weights = np.ones(n) if weights is None else np.asarray(weights, np.float64)
    x = _design_matrix(np.asarray(features, np.float64).reshape(n, -1), weights)
    penalty = ridge * np.eye(x.shape[1])
    penalty[0, 0] = 0.0
    inverse = np.linalg.inv(x.T @ (weights[:, None] * x) + penalty)
    fitted = x @ (inverse @ (x.T @ (weights[:, None] * effects)))
    leverage = np.einsum("nf,fg,ng->n", x, inverse, x) * weights
    return effects - (effects - fitted) / np.maximum(1.0 - leverage, 1e-12)[:, None]


def _feature_values(effects, features, own, weights=None, ridge: float = RIDGE):
    """(per-run effect of the K the held-out regression picks [N], the picks [N])."""
    predicted = leave_one_out_predictions(effects, features, weights, ridge)
    predicted[:, own] = 0.0  # own's effect is 0 by definition
    chosen = np.argmax(predicted, axis=1)
    return effects[np.arange(effects.shape[0]), chosen], chosen


def feature_choices(scores, own, features, ridge: float = RIDGE) -> np.ndarray:
    """``[N]`` the K index each run gets from a regression fitted on the other runs: the
    K whose predicted effect is largest (own's effect is 0 by definition)."""
    effects, _ = per_run_effects(scores, own)
    return _feature_values(effects, features, own, ridge=ridge)[1]


def feature_gain(scores, own, features, ridge: float = RIDGE) -> dict:
    """e. The feature controller's one-step gain (`feature_choices`, scored on each
    held-out run's replicates): mean, SE and CI, and how often each K was chosen. The
    bootstrap reruns the whole procedure in every resample (the regressions refitted,
    each run's copies left out together), so the CI carries the choices' dependence on
    the sample: every run's choice is driven by the same other runs."""
    scores = _check(scores, own)
    effects, _ = per_run_effects(scores, own)
    n = effects.shape[0]
    features = np.asarray(features, np.float64).reshape(n, -1)
    values, chosen = _feature_values(effects, features, own, ridge=ridge)
    boot = []
    for idx in _resamples(n):
        counts = np.bincount(idx, minlength=n).astype(np.float64)
        present = counts > 0
        v, _ = _feature_values(effects[present], features[present], own, counts[present],
                               ridge)
        boot.append(counts[present] @ v / n)
    return {"mean": float(values.mean()), "se": float(np.std(boot, ddof=1)),
            "ci95": _interval(boot),
            "chosen": np.bincount(chosen, minlength=effects.shape[1]).tolist()}


def analyse(scores, own, feature_sets: dict) -> dict:
    """Rows a-e of one decision. ``feature_sets``: ``{name: features [N, F]}`` (e.g. the
    paper's meta-state and the model-error one); a set of no features gives the best
    constant deviation."""
    scores = _check(scores, own)
    return {
        "mean_effects": mean_effects(scores, own),
        "state_share": state_share(scores),
        "heterogeneity": heterogeneity(scores, own),
        "oracle_gain": oracle_gain(scores, own),
        "oracle_gain_in_sample": oracle_gain(scores, own, cross_fit=False),
        "feature_gain": {name: feature_gain(scores, own, x)
                         for name, x in feature_sets.items()},
        "runs": scores.shape[0], "replicates": scores.shape[2],
    }


# ---- the power calculation ----------------------------------------------------------

Z_ALPHA = 1.959963984540054  # two-sided 5%
Z_POWER = 0.8416212335729143  # 80% power


def pilot_noise(scores, own) -> dict:
    """What a pilot says of the noise: the paired replicate-difference variance per K
    (the design's, common random numbers or not), what independent keys would give (the
    two cells' replicate variances added), and the heterogeneity variance per K."""
    scores = _check(scores, own)
    diff = scores - scores[:, own:own + 1, :]
    paired = diff.var(axis=2, ddof=1).mean(axis=0)  # [K]
    within = scores.var(axis=2, ddof=1).mean(axis=0)  # [K]
    independent = within + within[own]
    tau2, _ = _heterogeneity_variance(scores, own)
    others = [j for j in range(scores.shape[1]) if j != own]
    return {"paired_variance": paired[others].tolist(),
            "independent_variance": independent[others].tolist(),
            "heterogeneity_variance": [max(float(t), 0.0) for t in tau2[others]],
            "within_sd": float(np.sqrt(within.mean())),
            "residual_variance": _interaction(scores)[1]}


def required_runs(paired_variance: float, heterogeneity_variance: float, replicates: int,
                  effect: float, multiple: int = 1) -> int:
    """The fewest runs (a multiple of ``multiple``) whose paired mean effect has SE
    ``effect / (z_alpha + z_power)``: SE^2 = (heterogeneity + paired / R) / N."""
    se = effect / (Z_ALPHA + Z_POWER)
    n = (heterogeneity_variance + paired_variance / replicates) / se ** 2
    n = max(int(math.ceil(n - 1e-9)), 2)
    return int(math.ceil(n / multiple) * multiple)


def detectable_heterogeneity(residual_variance: float, runs: int, ks: int, replicates: int,
                             alpha: float = 0.05, power: float = 0.8) -> float:
    """The runs x K interaction SD that the F test detects with ``power``: under the
    alternative F is (1 + R s^2 / residual) times a central F, so s^2 = residual (F_crit
    / F_(1 - power) - 1) / R; the per-run effect of one K against another then has SD
    about sqrt(2) s."""
    from scipy import stats

    df1, df2 = (runs - 1) * (ks - 1), runs * (ks - 1) * (replicates - 1)
    ratio = stats.f.ppf(1 - alpha, df1, df2) / stats.f.ppf(1 - power, df1, df2)
    return math.sqrt(residual_variance * (ratio - 1.0) / replicates)
