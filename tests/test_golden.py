"""Golden run: a small fixed-seed Dyna-DQN batch must keep producing the recorded numbers
(and, from the same batch, different seeds give different runs, and the batch sharded
over several devices gives the same runs).

Guards optimisations: a change to the inner loop that is meant to be a pure
speed-up must leave these results unchanged. Tolerance: integer statistics exactly,
floats to a relative 1e-5 (documented in docs/protocol.md), since a re-ordered float
reduction in a changed kernel may move the last bits without changing the algorithm, and
so may another kind of CPU: XLA:CPU compiles for the host's instruction set (vector
width, FMA), so the file's bits are its recording machine's (``_machine``; absent in a
file recorded before machines were) and other CPUs match them to that tolerance only.
The signed errors (model minus real return or length) are differences of two sums and
are compared at their operands' scale (`DIFFERENCE_OPERANDS`), not their own.
A change that alters results on purpose regenerates the file, and says so in its commit:

    PYTHONPATH=. python tests/test_golden.py      # rewrites tests/data/golden_run.json
"""

from __future__ import annotations

import json
import os
import sys

import jax
import jax.numpy as jnp
import chex
import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
from helpers import FULL_OPTIMIZATION, tiny_config  # noqa: E402

from experiments.study import fingerprint  # noqa: E402
from rlmeta.dyna import make_dyna  # noqa: E402
from rlmeta.envs import make  # noqa: E402
from rlmeta.parallel import batch_mesh, shard_runs  # noqa: E402

GOLDEN = os.path.join(os.path.dirname(__file__), "data", "golden_run.json")
# MountainCar paper-train, 3 phases of 200 steps, 3 seeds; decisions K = 0, 4, 16 (the
# plannings after phases 1, 2 and 3; the last one precedes the final evaluation).
SEEDS = (0, 1, 2)
ROLLOUT_LENGTHS = (0, 4, 16)
RTOL, ATOL = 1e-5, 1e-6
# Signed difference field -> the field on the scale of its operands. E.g. return_error
# 1.14 = predicted -197.86 minus real -199.0: cancellation leaves one float32 ulp of the
# operands (1.5e-5 at 199) as a relative 1.3e-5 of the result, as an AVX2 machine gave
# against the file's recording machine. So they are compared to RTOL of
# |real| + |error| (a bound on the operands' magnitude), not of the error itself.
DIFFERENCE_OPERANDS = {"return_error": "mean_return", "length_error": "mean_length"}


def _checksums(tree) -> list[float]:
    """(sum, sum of squares) over every leaf, per run: sensitive to any changed value."""
    leaves = [x.reshape(x.shape[0], -1).astype(jnp.float64 if jax.config.x64_enabled
                                               else jnp.float32)
              for x in jax.tree.leaves(tree)]
    flat = jnp.concatenate(leaves, axis=1)
    return np.stack([flat.sum(1), (flat ** 2).sum(1)], axis=1).tolist()


def golden_batch(mesh=None):
    """Run the golden batch: ``(final states, PhaseStats [3, phases], PlanStats [3,
    phases], scores)``, on one device, or split over ``mesh`` (`rlmeta.parallel.shard_runs`)."""
    env, params = make("mountaincar", "paper-train")
    dyna = make_dyna(env, tiny_config())
    keys = jnp.stack([jax.random.PRNGKey(s) for s in SEEDS])
    # At the studies' optimisation level: the recorded numbers are theirs (the test
    # session compiles unoptimised otherwise, whose float rounding differs).
    run = jax.jit(shard_runs(dyna.run, (0, None, None), mesh), compiler_options=FULL_OPTIMIZATION)
    return run(keys, params, jnp.asarray(ROLLOUT_LENGTHS, jnp.int32))


def golden_record(state, stats, plans, score) -> dict:
    """Every recorded number of a golden batch (JSON-ready); ``_machine`` (not compared)
    is `experiments.study.fingerprint.machine`, the CPU that computed them."""
    record = {f: np.asarray(getattr(stats, f)).tolist() for f in stats.__dataclass_fields__}
    record.update({"plan." + f: np.asarray(getattr(plans, f)).tolist()
                   for f in plans.__dataclass_fields__})
    record["score"] = np.asarray(score).tolist()
    record["q_params"] = _checksums(state.agent.params)
    record["model_params"] = _checksums(state.model)
    record["real_buffer"] = _checksums(state.real)
    record["_machine"] = fingerprint.machine()
    return record


def tolerance(name: str, record: dict) -> np.ndarray:
    """The absolute tolerance for float field ``name`` of the expected ``record``: RTOL of
    its magnitude, plus its operand's for a signed difference (`DIFFERENCE_OPERANDS`)."""
    scale = np.abs(np.asarray(record[name], np.float64))
    if name in DIFFERENCE_OPERANDS:
        scale += np.abs(np.nan_to_num(np.asarray(record[DIFFERENCE_OPERANDS[name]], np.float64)))
    return ATOL + RTOL * scale


@pytest.fixture(scope="module")
def batch():
    return golden_batch()


def test_golden_run_unchanged(batch):
    with open(GOLDEN) as f:
        expected = json.load(f)
    got = golden_record(*batch)
    recorded_on = expected.pop("_machine", "a machine not recorded")
    machines = f"recorded on {recorded_on}, computed on {got.pop('_machine')}"
    assert set(got) == set(expected)
    for name, want in expected.items():
        want, have = np.asarray(want), np.asarray(got[name])
        if want.dtype.kind in "iub":
            np.testing.assert_array_equal(have, want, err_msg=f"{name} ({machines})")
        else:
            assert_close(have, want, tolerance(name, expected), f"{name} ({machines})")


def assert_close(have, want, atol, err_msg: str) -> None:
    """``|have - want| <= atol`` elementwise (``atol`` an array or scalar); NaN where
    ``want`` is NaN, nowhere else."""
    assert have.shape == want.shape, f"{err_msg}: shape {have.shape} != {want.shape}"
    np.testing.assert_array_equal(np.isnan(have), np.isnan(want), err_msg=err_msg)
    atol = np.broadcast_to(atol, want.shape)
    ok = np.isnan(want) | (np.abs(have - want) <= atol)
    assert ok.all(), (f"{err_msg}: at {np.argwhere(~ok).tolist()} got {have[~ok]}, "
                      f"expected {want[~ok]} within {atol[~ok]}")


def test_difference_fields_compared_at_operand_scale():
    """The signed errors get the tolerance of their operands' magnitude, the rest their
    own: a shift of one float32 ulp of 199 passes on return_error 1.14, not on a loss."""
    record = {"mean_return": [[-199.0]], "return_error": [[1.14]], "loss": [[1.14]]}
    ulp = float(np.spacing(np.float32(199.0)))
    want = np.asarray(record["return_error"])
    assert_close(want + ulp, want, tolerance("return_error", record), "return_error")
    with pytest.raises(AssertionError, match="loss"):
        assert_close(want + ulp, want, tolerance("loss", record), "loss")
    with pytest.raises(AssertionError, match="return_error"):  # a real change still fails
        assert_close(want + 0.01, want, tolerance("return_error", record), "return_error")
    assert tolerance("return_error", record)[0, 0] < 1e-5 * 201  # still 1e-5 relative


def test_different_seeds_are_different_runs(batch):
    """Unlike purejaxrl's DQN (which overwrites the seed), our seeds are independent:
    different networks, start states and models in one vmapped batch."""
    state, stats, _, _ = batch
    w = np.asarray(state.agent.params["params"]["Dense_0"]["kernel"])
    assert not np.allclose(w[0], w[1]) and not np.allclose(w[1], w[2])
    starts = np.asarray(state.real.data[:, 0, 0])  # first real observation of each run
    assert len(set(starts.tolist())) == 3
    losses = np.asarray(stats.model_validation_loss)
    assert len(set(losses[:, -1].tolist())) == 3


def test_sharded_batch_equals_single_device(batch):
    """The same batch split over 3 of the 4 CPU devices (tests/conftest.py), one run per
    device, equals the single-device batch: integer statistics exactly, floats
    to the tolerance of batched-kernel rounding."""
    mesh = batch_mesh(len(SEEDS))
    assert mesh.size == 3
    state_1, stats_1, plans_1, score_1 = batch
    state_3, stats_3, plans_3, score_3 = golden_batch(mesh)
    assert len(score_3.sharding.device_set) == 3
    # The golden file's tolerance: 1 run vs 3 runs per batched kernel round differently
    # (observed up to 1.7e-6 on parameters of size ~0.6 after this run).
    chex.assert_trees_all_close(state_3.agent.params, state_1.agent.params, atol=1e-5, rtol=1e-5)
    chex.assert_trees_all_close(state_3.model.params, state_1.model.params, atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(score_3, score_1, atol=1e-4)
    for field in ["num_episodes", "model_epochs", "real_updates", "step"]:
        np.testing.assert_array_equal(getattr(stats_3, field), getattr(stats_1, field))
    chex.assert_trees_all_equal(plans_3, plans_1)


if __name__ == "__main__":
    os.makedirs(os.path.dirname(GOLDEN), exist_ok=True)
    with open(GOLDEN, "w") as f:
        json.dump(golden_record(*golden_batch()), f, indent=1)
    print(f"wrote {GOLDEN}")
