"""The continuous optimal leg against a dense scan of the simulation, its kinds, its API and
the command; the figures of the return-map tools are drawn from real results."""

import numpy as np
import pandas as pd
import pytest

from hasta_ctrl.cli import main
from hasta_ctrl.params import ParamBatch
from hasta_ctrl.sim.simulate import SimOptions, simulate
from hasta_ctrl.study.optimal_leg import HARDWARE_K_L, HARDWARE_RANGE, optimal_leg, optimal_leg_map

#: Ground profiles (k_g, d_g) at d_l = 35, E_in = 1.56 with each kind of optimum (found by scans):
#: interior, at the soft bound, at the edge of the hopping region (the apex falls, then rises
#: until the runs stop settling), and none (no stiffness of the range hops).
PROFILES = {"interior": (3000.0, 15.0), "bound": (2400.0, 15.0), "edge": (3600.0, 75.0),
            "none": (2400.0, 75.0)}  # fmt: skip


@pytest.fixture(scope="module")
def result():
    kg, dg = np.array(list(PROFILES.values())).T
    return optimal_leg_map(kg, dg, 35.0, 1.56)


@pytest.fixture(scope="module")
def scans():
    """The simulation's steady apex on 399 stiffnesses 5 N/m apart over the hardware range."""
    k = np.linspace(*HARDWARE_RANGE, 399)
    out = {}
    for name, (kg, dg) in PROFILES.items():
        r = simulate(ParamBatch.from_arrays(k_l=k, d_l=35.0, k_g=kg, d_g=dg, E_in=1.56),
                     SimOptions(toe_clearance=False))  # fmt: skip
        out[name] = np.where(r.status == "ok", r.apex_m, np.nan)
    return k, out


def test_the_optimum_beats_a_dense_scan_and_sits_at_its_maximum(result, scans):
    k, apex = scans
    step = k[1] - k[0]
    for i, name in enumerate(PROFILES):
        assert result.kind[i] == name
        a = apex[name]
        if name == "none":
            assert np.isnan(a).all() and np.isnan(result.k_l_star[i])
            continue
        j = int(np.nanargmax(a))
        # No scanned stiffness does better (the scan's apexes are means of ten within 1e-9 m).
        assert result.apex_star_m[i] >= a[j] - 1e-9
        assert abs(result.k_l_star[i] - k[j]) <= step
        if name == "interior":
            assert abs(result.slope_m_per_N_m[i]) < 1e-11  # A'(k_l*) = 0
            assert HARDWARE_RANGE[0] < result.k_l_star[i] < HARDWARE_RANGE[1]
        if name == "bound":
            assert result.k_l_star[i] == HARDWARE_RANGE[0] and result.slope_m_per_N_m[i] < 0
        if name == "edge":
            assert np.isnan(a[j + 1]) and result.slope_m_per_N_m[i] > 0


def test_gain_over_the_best_hardware_setting(result):
    for i, (name, (kg, dg)) in enumerate(PROFILES.items()):
        if name == "none":
            assert np.isnan(result.gain_m[i]) and np.isnan(result.best_setting_apex_m[i])
            continue
        batch = ParamBatch.from_arrays(k_l=HARDWARE_K_L, d_l=35.0, k_g=kg, d_g=dg, E_in=1.56)
        r = simulate(batch, SimOptions(toe_clearance=False))
        settings = np.where(r.status == "ok", r.apex_m, np.nan)
        best = np.nanmax(settings)
        assert abs(result.best_setting_apex_m[i] - best) < 1e-9
        assert result.best_setting_k_l[i] == HARDWARE_K_L[int(np.nanargmax(settings))]
        assert result.gain_m[i] >= -1e-12
    assert result.gain_m[0] > 1e-4  # the interior optimum gains 0.16 mm over 4279 N/m


def test_the_selector_api():
    k_star, apex_star = optimal_leg(3000.0, 15.0, 35.0, 1.56)
    assert isinstance(k_star, float) and isinstance(apex_star, float)
    res = optimal_leg_map(3000.0, 15.0, 35.0, 1.56)
    assert (k_star, apex_star) == (res.k_l_star[0], res.apex_star_m[0])
    ks, apexes = optimal_leg([3000.0, 2400.0], 15.0, 35.0, 1.56, k_l_range=(3351.0, 5341.0))
    assert ks.shape == apexes.shape == (2,) and ks[0] == k_star
    nan = optimal_leg(2400.0, 75.0, 35.0, 1.56)
    assert np.isnan(nan).all()
    with pytest.raises(ValueError, match="k_l_range must be"):
        optimal_leg(3000.0, 15.0, 35.0, 1.56, k_l_range=(5000.0, 4000.0))


def test_optimal_leg_command(tmp_path, capsys):
    out, figs = tmp_path / "opt.csv", tmp_path / "figs"
    assert main(["optimal-leg", "--k-g", "3000,3600", "--d-g", "15,30", "--E-in", "1.56",
                 "--out", str(out), "--figures", str(figs)]) == 0  # fmt: skip
    table = pd.read_csv(out)
    assert len(table) == 4 and set(table["kind"]) <= {"interior", "bound", "edge", "none"}
    text = capsys.readouterr().out
    assert "4 ground profiles" in text and "apex gained over the best hardware setting" in text
    png = figs / "optimal_leg_dl35_E1.56.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["optimal-leg", "--k-l-range", "5000"]) == 2
    assert "--k-l-range must be LOW:HIGH" in capsys.readouterr().err


def test_orbit_and_sensitivity_map_commands(tmp_path, capsys):
    assert main(["orbit", "--k-l", "4300", "--k-g", "4400", "--d-g", "35", "--E-in", "1.5"]) == 0
    text = capsys.readouterr().out
    assert "status ok (decided by fixed_point), orbit stable" in text
    assert "steady apex 11.6149" in text and "Floquet multipliers (stable): +0.443" in text
    table = tmp_path / "s.csv"
    assert main(["sweep", "--k-l", "3000,5000", "--d-l", "35", "--E-in", "1.56", "--k-g",
                 "2400:1000:5400", "--d-g", "15:30:75", "--method", "fixed-point",
                 "--sensitivities", "--out", str(table), "--no-progress"]) == 0  # fmt: skip
    figs = tmp_path / "f"
    assert main(["sensitivity-map", "--table", str(table), "--figures", str(figs)]) == 0
    assert {p.name for p in figs.iterdir()} == {
        ".hasta-outputs.json",  # the figures are published all or none (hasta_ctrl.atomic)
        "dominant_parameter_dl35.png",
        "apex_effects_5000_35_1.56.png",
    }
    plain = tmp_path / "plain.csv"
    assert main(["sweep", "--k-l", "3000", "--out", str(plain), "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["sensitivity-map", "--table", str(plain), "--figures", str(figs)]) == 2
    assert "no sensitivity columns" in capsys.readouterr().err
