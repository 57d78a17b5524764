"""The experiments section of ``hasta reproduce`` (hasta_ctrl.study.experiments)."""

import struct

import numpy as np
import pandas as pd
import pytest

from hasta_ctrl.sim.simulate import SimOptions, simulate
from hasta_ctrl.study import experiments as E
from hasta_ctrl.study.sweep import best_leg_table, grid_batch

LEGS = (3351.0, 4279.0, 5341.0)
KG = (2401.7, 3410.8, 4420.0)
DG = (17.1, 35.2, 53.3, 71.4)


def _table(apex, status=None):
    """A sweep table of the hardware grid with given apexes [m] (dict (k_l, k_g, d_g) -> m;
    the rest 0) and statuses (default ok)."""
    rows = []
    for k in LEGS:
        for kg in KG:
            for dg in DG:
                st = (status or {}).get((k, kg, dg), "ok")
                a = apex.get((k, kg, dg), 0.0) if st == "ok" else np.nan
                rows.append(dict(k_l=k, d_l=35.0, E_in=0.97, k_g=kg, d_g=dg, apex_m=a, status=st))
    frame = pd.DataFrame(rows)
    return frame, best_leg_table(frame)


def _verdicts(apex, status=None):
    frame, best = _table(apex, status)
    return {s.key: s.verdict for s in E.judge(frame, best)}


def test_rules_on_constructed_tables():
    # all equal: every leg tied everywhere
    v = _verdicts({})
    assert v["E1"] == "does not hold" and v["E2"] == "holds"
    assert v["E3"] == v["E4"] == v["E5"] == "holds"  # ties count as "best or tied"
    assert v["A1"] == v["A2"] == "tie"
    # the paper's picture: the stiff leg fails on the soft, damped corner; clear winners
    apex = {}
    for kg in KG:
        for dg in DG:
            hard = kg > 3410.8 and dg < 44.25
            apex[(5341.0, kg, dg)] = 0.010 if hard else 0.002
            apex[(3351.0, kg, dg)] = 0.004 if not hard else 0.001
            apex[(4279.0, kg, dg)] = 0.003
    apex[(3351.0, 2401.7, 35.2)] = 0.0  # the anomaly: the soft leg loses there
    apex[(4279.0, 3410.8, 71.4)] = 0.0  # and the medium leg there
    v = _verdicts(apex, {(5341.0, 2401.7, 71.4): "no_liftoff"})
    assert v == {
        "E1": "holds",
        "E2": "holds",
        "E3": "holds",
        "E4": "holds",
        "E5": "does not hold",
        "A1": "predicted",
        "A2": "predicted",
    }
    # the expected legs winning clearly: the anomalies are not predicted
    apex[(3351.0, 2401.7, 35.2)] = 0.009
    apex[(4279.0, 3410.8, 71.4)] = 0.009
    v = _verdicts(apex, {(3351.0, 4420.0, 17.1): "no_liftoff"})
    assert v["A1"] == v["A2"] == "not predicted"
    assert v["E2"] == "does not hold"


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("exp")
    return out, E.run_experiments(out)


def _png(path):
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def test_run_writes_tables_figures_and_judges_every_setting(report):
    out, rep = report
    folder = out / "experiments"
    assert {p.name for p in folder.iterdir()} == {
        "runs.csv",
        "best_leg.csv",
        "fig4_robot_physics.png",
        "sensitivity.png",
    }
    runs = pd.read_csv(folder / "runs.csv")
    n_settings = len(E.SENSITIVITY_D_L) * len(E.SENSITIVITY_M_P) + 1
    assert len(runs) == 36 * n_settings == len(rep.frame)
    assert rep.settings[0] == "robot, d_l 35, m_p 0 kg" and rep.settings[-1].startswith("paper")
    assert [s.key for s in rep.statements] == ["E1", "E2", "E3", "E4", "E5", "A1", "A2"]
    for key, row in rep.sensitivity.items():
        assert set(row) == set(rep.settings), key
    w, h = _png(folder / "fig4_robot_physics.png")
    assert w >= 1000 and h >= 450
    assert _png(folder / "sensitivity.png")[0] >= 1000


def test_the_main_setting_is_the_robot_physics_as_simulate_gives_it(report):
    _, rep = report
    main = rep.frame[rep.frame["setting"] == rep.settings[0]].reset_index(drop=True)
    alone = simulate(grid_batch(E.experiment_grid()), SimOptions(physics="robot"))
    np.testing.assert_array_equal(main["status"], alone.status)
    np.testing.assert_array_equal(main["apex_m"], alone.apex_m)  # batched with others: same
    paper = rep.frame[rep.frame["physics"] == "paper"]
    # the observation: the paper physics predicts no lift-off for every leg on 6 grounds
    b = rep.best[rep.best["setting"] == rep.settings[-1]]
    assert int((b["n_ok"] == 0).sum()) == 6
    assert (paper["status"] != "ok").sum() > 12


def test_markdown_section(report):
    out, rep = report
    text = "\n".join(E.markdown_section(rep, out))
    assert "## The hardware experiments, predicted with the robot physics" in text
    for s in rep.statements:
        assert f"| {s.key} | {s.text} | **{s.verdict}** |" in text
    assert "Sensitivity to the parameters the paper does not give" in text
    assert "experiments/fig4_robot_physics.png" in text
    assert "could not run" in "\n".join(E.markdown_section(None, out, "boom"))
