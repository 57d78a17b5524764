import math

import numpy as np
import pytest

from hasta_ctrl.params import (
    RUN_FIELDS,
    GroundParams,
    HopParams,
    LegParams,
    ParamBatch,
    ParameterError,
    RobotParams,
    table1,
)


def test_defaults_are_table_one():
    hp = HopParams()
    assert (hp.robot.l, hp.robot.m_b, hp.robot.m_t) == (0.0975, 2.5, 0.3)
    assert table1()["simulation"]["grid"]["k_l"] == [3000.0, 4000.0, 5000.0]
    assert hp.precompression_m == pytest.approx(math.sqrt(2 * hp.E_in / hp.leg.k_l))


def test_frozen():
    with pytest.raises(AttributeError):
        HopParams().E_in = 2.0


@pytest.mark.parametrize(
    "factory, match",
    [
        (lambda: RobotParams(m_b=0.0), r"RobotParams\.m_b must be positive, got 0\.0"),
        (lambda: RobotParams(m_t=-1), r"RobotParams\.m_t must be positive, got -1"),
        (lambda: LegParams(k_l=0), r"LegParams\.k_l must be positive"),
        (lambda: LegParams(d_l=-0.5), r"LegParams\.d_l must be non-negative, got -0\.5"),
        (lambda: GroundParams(k_g=float("nan")), r"GroundParams\.k_g must be finite, got nan"),
        (lambda: GroundParams(d_g=float("inf")), r"GroundParams\.d_g must be finite, got inf"),
        (lambda: GroundParams(d_g="35"), r"GroundParams\.d_g must be a number, got '35'"),
        (lambda: HopParams(E_in=0.0), r"HopParams\.E_in must be positive, got 0\.0"),
        (lambda: HopParams(E_in=-1.0), r"HopParams\.E_in must be positive"),
        (lambda: HopParams(h0=0.0), r"HopParams\.h0 must be positive"),
        (
            lambda: HopParams(leg=LegParams(k_l=100.0), E_in=1.0),
            r"pre-compression p = sqrt\(2 E_in / k_l\) = 0\.141421 m must be smaller than the "
            r"leg rest length l = 0\.0975 m",
        ),
        (lambda: HopParams.from_values(k_x=1.0), r"unknown parameter\(s\) k_x"),
        (lambda: HopParams(leg=3.0), r"HopParams\.leg must be a LegParams"),
    ],
)
def test_validation_messages(factory, match):
    with pytest.raises(ParameterError, match=match):
        factory()


def test_parameter_error_is_value_error():
    assert issubclass(ParameterError, ValueError)


def test_from_values_round_trip():
    hp = HopParams.from_values(k_l=3000, d_g=50, h0=0.02)
    assert hp.leg.k_l == 3000.0 and hp.ground.d_g == 50.0 and hp.h0 == 0.02
    assert HopParams.from_values(**hp.flat()) == hp


def test_batch_validation_names_run_and_value():
    with pytest.raises(ParameterError, match=r"k_g must be positive, got -1\.0 \(run 2\)"):
        ParamBatch.from_arrays(k_g=[4000, 4400, -1.0])
    with pytest.raises(ParameterError, match=r"d_l must be finite, got nan \(run 1\)"):
        ParamBatch.from_arrays(d_l=[30, np.nan])
    with pytest.raises(ParameterError, match=r"pre-compression .* run 1\)"):
        ParamBatch.from_arrays(k_l=[4000, 150.0], E_in=1.0)
    with pytest.raises(ParameterError, match=r"different lengths"):
        ParamBatch.from_arrays(k_l=[1, 2, 3], k_g=[1, 2])
    with pytest.raises(ParameterError, match=r"unknown parameter\(s\) kl"):
        ParamBatch.from_arrays(kl=[1.0])
    with pytest.raises(ParameterError, match=r"E_in must be numeric"):
        ParamBatch.from_arrays(E_in=["a"])


def test_batch_matches_objects():
    runs = [HopParams.from_values(k_l=k, k_g=g) for k in (3000, 5000) for g in (2400, 5400)]
    batch = ParamBatch.from_params(runs)
    assert len(batch) == 4
    assert [batch.run(i) for i in range(4)] == runs
    np.testing.assert_array_equal(batch["k_l"], [3000, 3000, 5000, 5000])


def test_a_batch_from_parameter_sets_is_the_batch_from_their_values():
    """``from_params`` takes the values of valid HopParams as they are (not checked again):
    the same arrays, bit for bit, as ``from_arrays`` builds from those values."""
    sets = [
        HopParams.from_values(k_l=4279.0 + 0.1 * i, d_l=35, E_in=0.97 - 1e-3 * i, k_g=4420 + i)
        for i in range(4)
    ]
    for chosen in (sets, sets[:1], sets[0]):
        runs = chosen if isinstance(chosen, list) else [chosen]
        got = ParamBatch.from_params(chosen)
        want = ParamBatch.from_arrays(**{k: [p.flat()[k] for p in runs] for k in RUN_FIELDS})
        assert set(got.values) == set(want.values) == set(RUN_FIELDS)
        for k in RUN_FIELDS:
            a, b = got[k], want[k]
            assert a.dtype == b.dtype == np.float64 and a.shape == b.shape == (len(runs),)
            assert a.tobytes() == b.tobytes() and a.flags.writeable
    assert len(ParamBatch.from_params([])) == 0
    with pytest.raises(ParameterError, match="run 1: expected HopParams"):
        ParamBatch.from_params([sets[0], {"k_l": 1.0}])
