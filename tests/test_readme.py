"""The README's library example (the ```python block under "## The library") runs.

The block is read from README.md when the test runs, so what is tested is what the README
shows now. It is executed as written except for the sizes, which `SMALL` shrinks by
explicit string replacements: each target must occur in the block exactly once, or the
test fails saying which one is gone (it cannot silently run some other code, or the paper
sizes). Then a few of the names the block defines are checked.
"""

from __future__ import annotations

import dataclasses
import os
import re

import jax
import numpy as np
import pytest

README = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                      "README.md")
SECTION = "## The library"

# The smoke preset's run sizes (experiments/study/presets.py, preset "smoke": 3 phases of
# 200 real steps, 4 final evaluation episodes, 2 model epochs), but no learning-curve
# evaluation episodes (the smoke preset has 2; 0 saves a fifth of the test's compile
# time), applied on top of the paper's config so the rest of it (the paper preset's
# model, K cap, network sizes) stays as the README has it.
TINY = ('total_steps=600, phase_steps=200, epsilon_decay_begin=200, epsilon_decay_steps=200, '
        'max_episodes_per_phase=8, curve_eval_episodes=0, final_eval_episodes=4, '
        'model=dataclasses.replace(DynaConfig.paper("acrobot").model, max_epochs=2)')
SEEDS = 2  # in place of the README's 64 env params and 64 seeds

# (what the README says, what the test runs instead, why)
SMALL = [
    ('rlmeta.envs.perturb(params, 64,', f'rlmeta.envs.perturb(params, {SEEDS},',
     "64 perturbed env params -> 2"),
    ('jax.random.split(jax.random.PRNGKey(0), 64)',
     f'jax.random.split(jax.random.PRNGKey(0), {SEEDS})', "64 seeds -> 2"),
    ('DynaConfig.paper("acrobot")', f'DynaConfig.paper("acrobot", {TINY})',
     "the paper's 120k-step run -> the smoke preset's 600 steps"),
]


def library_block(text: str) -> str:
    """The first ```python block between the "## The library" heading and the next
    level-2 heading of ``text``."""
    lines = text.splitlines()
    try:
        start = lines.index(SECTION)
    except ValueError:
        raise AssertionError(f"README.md has no {SECTION!r} heading any more") from None
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")),
               len(lines))
    section = "\n".join(lines[start + 1:end])
    match = re.search(r"^```python\n(.*?)^```$", section, re.S | re.M)
    assert match, f"README.md's {SECTION!r} section has no ```python block any more"
    return match.group(1)


def shrink(block: str) -> str:
    """``block`` with every `SMALL` replacement made (each target exactly once)."""
    for old, new, why in SMALL:
        count = block.count(old)
        assert count == 1, (
            f"README.md's library example has {count} occurrences of {old!r} (the test "
            f"replaces exactly one: {why}); update tests/test_readme.py's SMALL to the "
            "README's new code")
        block = block.replace(old, new)
    return block


def test_shrink_refuses_a_block_without_its_targets():
    block = library_block(open(README).read())
    changed = block.replace("PRNGKey(0), 64)", "PRNGKey(0), 128)")
    with pytest.raises(AssertionError, match=re.escape(
            "0 occurrences of 'jax.random.split(jax.random.PRNGKey(0), 64)'")):
        shrink(changed)


def test_readme_library_example_runs():
    code = shrink(library_block(open(README).read()))
    # `dataclasses` is only for TINY's model override; the block imports all it uses.
    namespace = {"__name__": "readme_library_example", "dataclasses": dataclasses}
    exec(compile(code, "README.md (library example)", "exec"), namespace)

    dyna, ks = namespace["dyna"], namespace["ks"]
    assert dyna.config.total_steps == 600 and dyna.config.num_phases == 3
    assert dyna.config.project_observations  # still the paper preset's model
    np.testing.assert_array_equal(ks, [0, 32, 0])  # INC-DEC over 3 decisions, cap 32

    # The batched run: one score and one row of statistics per phase for each seed.
    scores = namespace["scores"]
    assert scores.shape == (SEEDS,) and np.all(np.isfinite(scores))
    assert namespace["phase_stats"].step.shape == (SEEDS, dyna.config.num_phases)
    np.testing.assert_array_equal(namespace["phase_stats"].step[:, -1], [600] * SEEDS)
    assert bool(np.all(namespace["phase_stats"].finite))
    # Every seed planned with the schedule's K after each phase.
    np.testing.assert_array_equal(namespace["plan_stats"].rollout_length,
                                  np.broadcast_to(ks, (SEEDS, dyna.config.num_phases)))
    # Both seeds played their own (perturbed) env params.
    gravity = namespace["batch"].gravity
    assert gravity.shape == (SEEDS,) and np.all((9.8 <= gravity) & (gravity <= 12.0))

    # Algorithm 1 stepped by hand: one phase of P real steps, then one planning with K = 16.
    state = namespace["state"]
    assert int(state.phase) == 1 and int(state.step) == dyna.config.phase_steps
    assert int(namespace["stats"].step) == dyna.config.phase_steps
    assert int(namespace["plan"].rollout_length) == 16
    params = jax.tree_util.tree_leaves(state.agent.params)
    assert all(np.all(np.isfinite(leaf)) for leaf in params)
