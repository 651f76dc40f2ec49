"""The model-fidelity ablation's design, fixed before any run: its cells (`cells`), the
baseline variant and the selection rule (`RULE`). Shared by the ablation's runs
(`experiments.ablation`) and its report (`experiments.ablation.report`)."""

from __future__ import annotations


# Known termination is an upper bound (a deviation from the paper), never a default.
NOT_CANDIDATES = ("known-termination",)
BASELINE = "as-is"

RULE = (
    "Selection rule (fixed before any run): for each variant other than known-termination, "
    "its criterion on an env is the paired mean over seeds of (K=16 - K=0) + (K=32 - K=0). "
    "Take the variant with the largest mean criterion over both envs, but only if it beats "
    "as-is on that criterion by more than 2 SE (paired over seeds) on at least one env; "
    "otherwise keep as-is. The result becomes the default of DynaConfig.paper."
)


def cells(config) -> list[tuple[str, str, int]]:
    """``(name, variant, K)`` of every cell of an `experiments.ablation.AblationConfig`, in
    run order: K = 0 once, then each variant's K > 0 cells."""
    out = [("K=0", BASELINE, 0)]
    for variant in config.variants:
        out += [(f"{variant} K={k}", variant, k) for k in config.rollout_lengths[1:]]
    return out
