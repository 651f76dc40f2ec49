"""experiments.study.records: a batch's per-run records and the finiteness check."""

import jax
import numpy as np
import pytest
from flax import struct

from experiments.study import records
from rlmeta.envs import make
from rlmeta.envs.randomisation import randomise, ranges


def test_append_batch_concatenates_runs_and_refuses_other_keys():
    first = records.append_batch({}, {"score": [1.0, 2.0], "k": np.zeros((2, 3))})
    assert isinstance(first["score"], np.ndarray)
    both = records.append_batch(first, {"score": np.array([3.0]), "k": np.ones((1, 3))})
    np.testing.assert_array_equal(both["score"], [1.0, 2.0, 3.0])
    assert both["k"].shape == (3, 3) and both["k"][2].tolist() == [1.0, 1.0, 1.0]
    with pytest.raises(ValueError, match="keys"):
        records.append_batch(both, {"score": np.array([4.0])})


def test_dataclass_fields_prefixes_every_field():
    @struct.dataclass
    class Stats:
        loss: jax.Array
        finite: jax.Array

    out = records.dataclass_fields(Stats(np.zeros((2, 4)), np.ones((2, 4), bool)), "plan.")
    assert sorted(out) == ["plan.finite", "plan.loss"]
    assert out["plan.loss"].shape == (2, 4)


@pytest.mark.parametrize("env_name", ["acrobot", "mountaincar"])
def test_randomised_params_reads_each_randomised_field_within_its_range(env_name):
    _, params = make(env_name, "paper-train")
    batch = randomise(env_name, params, jax.random.PRNGKey(3), 5)
    out = records.randomised_params(env_name, params, batch)
    assert sorted(out) == sorted(f"env_params.{n}" for n in ranges(env_name, params))
    for name, (low, high) in ranges(env_name, params).items():
        values = out[f"env_params.{name}"]
        assert values.shape == (5,) and np.all((values >= low) & (values < high))
        assert len(np.unique(values)) == 5  # drawn per run


def test_check_finite_names_the_first_bad_run_and_phase():
    ok = {"stats.finite": np.ones((3, 4), bool), "score": np.zeros(3)}
    records.check_finite(ok, "x")
    bad = dict(ok, **{"stats.finite": np.ones((3, 4), bool)})
    bad["stats.finite"][2, 0] = False
    with pytest.raises(records.DivergedError, match="x: run 2 diverged in phase 1"):
        records.check_finite(bad, "x")
    with pytest.raises(records.DivergedError, match="run 1 has a non-finite final score"):
        records.check_finite(dict(ok, score=np.array([0.0, np.nan, 0.0])), "x")
