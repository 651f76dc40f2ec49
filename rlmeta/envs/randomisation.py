"""Domain randomisation: the distribution of env params that each env declares.

A domain-randomised meta-training (`rlmeta.meta.MetaConfig.domain_randomisation`) gives
every meta-episode's inner run its own env params, drawn from its env's distribution
around the training sim (``paper-train``), so that the metareasoner sees many instances
of the task instead of one. The validation envs of the metareasoner screen are draws
from the same distribution with a seed no study uses.

Each distribution multiplies some params fields of the base params by a factor drawn
``U[low, high)`` per field and per run (`RELATIVE_RANGES`), and sets some to an absolute
range (`ABSOLUTE_RANGES`). The ranges, and why (docs/protocol.md, "Domain randomisation",
written before any run used them):

- **Acrobot**: gravity, both link lengths, both link masses and the links' moment of
  inertia each x U[0.75, 1.25). A +-25% uncertainty on each physical constant is what a
  practitioner would allow between a simulator and a lab system whose lengths and masses
  are measured but whose effective values (inertia, gravity as felt through friction and
  mounting) are not; it is a round figure, symmetric about the simulator, not fitted to
  any test env. The paper's test perturbations (+-20%, gravity +22%) fall inside it, as
  a real system should fall inside a practitioner's uncertainty. The centres of mass stay
  at 0.5 (as in the paper's test env).
- **MountainCar**: gravity and the engine's force each x U[0.75, 1.25) (the same +-25%),
  and the goal's position on the right hill U[0.45, 0.55) (+-0.05 about 0.5: where the
  task says the flag is, known to a few percent of the track). The goal stays on the
  right hill: which hill holds the goal is the task's definition, not a physical
  uncertainty, so the paper's left-hill test goal lies outside the distribution on
  purpose (nothing here is tuned to ``paper-test``).
"""

from __future__ import annotations

from typing import Any

import jax

from rlmeta.envs.perturb import perturb

# field -> (low, high) factor on the base params' value.
RELATIVE_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "acrobot": {name: (0.75, 1.25) for name in (
        "gravity", "link_length_1", "link_length_2", "link_mass_1", "link_mass_2",
        "link_moi")},
    "mountaincar": {"gravity": (0.75, 1.25), "force": (0.75, 1.25)},
}
# field -> (low, high) absolute values.
ABSOLUTE_RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "acrobot": {},
    "mountaincar": {"goal_position": (0.45, 0.55)},
}


def has_distribution(name: str) -> bool:
    """Whether env ``name`` declares a domain-randomisation distribution."""
    return name in RELATIVE_RANGES


def ranges(name: str, params: Any) -> dict[str, tuple[float, float]]:
    """``{field: (low, high)}``: the absolute range of every randomised field of env
    ``name`` about ``params`` (its base params, e.g. ``paper-train``).

    Raises:
      ValueError: for an env that declares no distribution (a gymnax env).
    """
    if not has_distribution(name):
        raise ValueError(f"env {name!r} declares no domain-randomisation distribution "
                         f"(envs that do: {', '.join(sorted(RELATIVE_RANGES))})")
    out = {}
    for field, (low, high) in RELATIVE_RANGES[name].items():
        value = float(getattr(params, field))
        out[field] = (low * value, high * value)
    out.update(ABSOLUTE_RANGES[name])
    return out


def randomise(name: str, params: Any, key: jax.Array, batch_size: int) -> Any:
    """``batch_size`` env params of env ``name`` drawn from its distribution about
    ``params`` (leading axis ``batch_size`` on every leaf, ready for ``jax.vmap``); each
    field draws with its own sub-key of ``key`` (`rlmeta.envs.perturb`).

    Example::

        env, params = rlmeta.envs.make("acrobot", "paper-train")
        batch = randomise("acrobot", params, jax.random.PRNGKey(0), 10)  # gravity [10], ...
    """
    return perturb(params, batch_size, key, **ranges(name, params))
