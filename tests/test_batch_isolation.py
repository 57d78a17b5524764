"""One bad run never sinks a batch: extreme parameters get their own status and reason, and the
other runs' results are bit-identical to running them alone."""

import os
from contextlib import contextmanager

import numpy as np
import pytest
from conftest import MODEL_MD_CASE
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hasta_ctrl.params import RUN_FIELDS, HopParams, ParamBatch, ParameterError
from hasta_ctrl.sim.reference import reference_run
from hasta_ctrl.sim.simulate import HOP_FIELDS, SimOptions, simulate

#: Few hops keep the property test quick; the isolation does not depend on the hop count.
FAST = SimOptions(max_hops=40)


def _same(a, b) -> None:
    """Bit-identical (NaN where NaN) results of one run in two batches."""
    ra, sa = a
    rb, sb = b
    assert ra.status[sa] == rb.status[sb]
    assert ra.reason[sa] == rb.reason[sb]
    for name in ("apex_m", "apex_std_m", "hops", "period"):
        np.testing.assert_array_equal(getattr(ra, name)[sa], getattr(rb, name)[sb], err_msg=name)
    cols = min(ra.hop["apex_m"].shape[1], rb.hop["apex_m"].shape[1])
    for name in HOP_FIELDS:
        np.testing.assert_array_equal(
            ra.hop[name][sa, :cols], rb.hop[name][sb, :cols], err_msg=name
        )


@pytest.mark.parametrize(
    "field, value, why",
    [
        ("k_l", 1e20, "flight leg oscillator"),
        ("k_g", 1e-14, "stance mode singular"),
        ("d_l", 1e16, "flight leg oscillator unstable"),
        ("m_b", 1e300, "stance mode"),
        ("l", 1e300, "lost precision"),
    ],
)
def test_extreme_run_is_numerical_and_the_others_complete(field, value, why):
    normal = HopParams.from_values(**MODEL_MD_CASE)
    values = {k: [v, v] for k, v in normal.flat().items()}
    values[field][1] = value
    r = simulate(ParamBatch.from_arrays(**values))
    assert r.status[1] == "numerical"
    assert why in r.reason[1]
    alone = simulate(normal)
    assert alone.status[0] == "ok" and alone.reason[0] == ""
    _same((r, 0), (alone, 0))
    frame = r.to_frame()
    assert frame["reason"][1] == r.reason[1] and frame["reason"][0] == ""


def test_toe_released_just_above_the_ground_touches_down_at_once():
    """h0 far below rounding of the other lengths: the release flight is an exact parabola, so
    touchdown comes at t = sqrt(2 h0 / g), and the run agrees with the reference."""
    for h0 in (1e-20, 1e-300):
        hp = HopParams.from_values(**{**MODEL_MD_CASE, "h0": h0})
        r = simulate(hp)
        assert r.hop["t_touchdown_s"][0, 0] == pytest.approx(np.sqrt(2 * h0 / 9.81), rel=1e-12)
        assert r.status[0] == reference_run(hp).status


def test_a_failed_flight_leaves_no_stance_record():
    """no_touchdown (here: released from 1e300 m, so the flight limit ends it): the hop that
    failed has no stance, lift-off or energy numbers."""
    r = simulate(HopParams.from_values(**{**MODEL_MD_CASE, "h0": 1e300}))
    assert r.status[0] == "no_touchdown"
    for name in ("t_touchdown_s", "t_liftoff_s", "stance_duration_s", "E_ground_damper_J"):
        assert np.isnan(r.hop[name][0, 0]), name


def _normal_run(draw) -> dict:
    return {
        "k_l": draw(st.floats(2500, 6000)),
        "d_l": draw(st.floats(5, 45)),
        "k_g": draw(st.floats(2000, 6000)),
        "d_g": draw(st.floats(5, 80)),
        "E_in": draw(st.floats(0.8, 2.2)),
        "h0": draw(st.floats(0.01, 0.1)),
    }


_EXTREME = st.sampled_from([1e-300, 1e-100, 1e-20, 1e-9, 1e9, 1e20, 1e100, 1e300])


@st.composite
def mixed_batches(draw):
    """A batch of normal runs with extreme runs (one field set to 1e-300 ... 1e300) between."""
    normal = [_normal_run(draw) for _ in range(draw(st.integers(1, 3)))]
    extreme = []
    for _ in range(draw(st.integers(1, 4))):
        run = _normal_run(draw)
        run[draw(st.sampled_from(RUN_FIELDS))] = draw(_EXTREME)
        try:  # only valid parameter sets (p < l, positive masses...) are simulated at all
            HopParams.from_values(**run)
        except ParameterError:
            continue
        extreme.append(run)
    runs = normal + extreme
    order = draw(st.permutations(range(len(runs))))
    return [runs[i] for i in order], [order.index(i) for i in range(len(normal))]


@contextmanager
def numpy_kernels():
    """The NumPy fallback instead of the compiled kernels, for the duration."""
    import hasta_ctrl.sim._compiled as compiled

    os.environ["HASTA_NUMPY_KERNELS"] = "1"
    compiled.kernels.cache_clear()
    try:
        assert compiled.kernels() is None
        yield
    finally:
        del os.environ["HASTA_NUMPY_KERNELS"]
        compiled.kernels.cache_clear()


@settings(
    max_examples=30, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)
@given(mixed_batches())
def test_normal_runs_are_bit_identical_to_running_them_alone(case):
    _check_isolation(case)


@settings(
    max_examples=10, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)
@given(mixed_batches())
def test_isolation_holds_with_the_numpy_kernels_too(case):
    with numpy_kernels():
        _check_isolation(case)


def _check_isolation(case):
    runs, normal_positions = case
    batch = ParamBatch.from_params([HopParams.from_values(**r) for r in runs])
    mixed = simulate(batch, FAST)
    known = {"ok", "no_liftoff", "no_touchdown", "not_converged", "numerical"}
    assert all(s in known or s.startswith("period_") for s in mixed.status)
    for pos in normal_positions:
        alone = simulate(HopParams.from_values(**runs[pos]), FAST)
        _same((mixed, pos), (alone, 0))
    for i in range(len(runs)):
        assert (mixed.reason[i] != "") == (mixed.status[i] == "numerical")


def test_sweep_command_keeps_the_good_runs(tmp_path, capsys):
    import pandas as pd

    from hasta_ctrl.cli import main

    out = tmp_path / "s.csv"
    grid = [
        "--k-l",
        "3000,4000,1e20",
        "--k-g",
        "4400",
        "--d-g",
        "35",
        "--d-l",
        "35",
        "--E-in",
        "1.5",
    ]
    args = ["sweep", *grid, "--out", str(out)]
    assert main(args + ["--no-progress"]) == 0
    table = pd.read_csv(out, keep_default_na=False)
    assert list(table["status"]) == ["ok", "ok", "numerical"]
    assert table["reason"][2].startswith("flight leg oscillator")
    assert "ok 2, numerical 1" in capsys.readouterr().out
