"""Calibration runs (identification.calibration) and the CLI commands around them."""

import csv
import json
import shutil

import numpy as np
import pandas as pd
import pytest

from hasta_ctrl.cli import main
from identification.calibration import (
    SCHEMA,
    GroundMapping,
    compare_to_truth,
    fit_line,
    load_mapping,
    read_manifest,
    run_calibration,
)
from identification.oscillation import simulate_release
from identification.tracker import write_tracker

SLOPE_K, ICPT_K, SLOPE_D, ICPT_D = 1.2, 600.0, 1.25, 5.0


def _write_trial(path, t, y, layout="new", **kw):
    cols = pd.MultiIndex.from_tuples(
        [("mass A", "x"), ("mass A", "y")], names=["track", "variable"]
    )
    frame = pd.DataFrame(
        np.column_stack([np.zeros_like(y), y]), index=pd.Index(t, name="t"), columns=cols
    )
    write_tracker(path, frame, layout=layout, **kw)


def make_set(folder, *, noise=0.0, couple=0.0, seed=0, extra=()):
    """A 2 x 3 x 3 grid of trials in ``folder``; returns the manifest path and the truth."""
    rng = np.random.default_rng(seed)
    (folder / "trials").mkdir(parents=True, exist_ok=True)
    rows, truth = [], []
    layouts = [("new", "\t", "."), ("old", ",", "."), ("table", ";", ",")]
    i = 0
    for m_w in (2.0, 3.0):
        for K_p in (1500.0, 2750.0, 4000.0):
            for K_d in (10.0, 30.0, 50.0):
                k_g = SLOPE_K * K_p + ICPT_K + couple * K_d
                d_g = SLOPE_D * K_d + ICPT_D
                t, y, _ = simulate_release(
                    k_g,
                    d_g,
                    m_w,
                    noise=noise,
                    y_unloaded=0.3,
                    drop_rate=0.02 if noise else 0.0,
                    rng=rng,
                )
                name = f"trials/t{i:02d}.txt"
                lay, delim, dec = layouts[i % 3]
                _write_trial(folder / name, t, y, layout=lay, delimiter=delim, decimal=dec)
                rows.append({"file": name, "m_w": m_w, "K_p": K_p, "K_d": K_d, "repeat": 1})
                truth.append({"file": name, "k_g": k_g, "d_g": d_g, "format": "full"})
                i += 1
    for row in extra:
        rows.append(row)
    manifest = folder / "manifest.csv"
    fields = sorted({k for r in rows for k in r}, key=lambda k: (k not in rows[0], k))
    with open(manifest, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
    tj = {
        "k_g": {"vs": "K_p", "slope": SLOPE_K, "intercept": ICPT_K},
        "d_g": {"vs": "K_d", "slope": SLOPE_D, "intercept": ICPT_D},
        "trials": truth,
    }
    (folder / "truth.json").write_text(json.dumps(tj))
    return manifest, tj


def test_noise_free_set_recovers_the_maps(tmp_path):
    manifest, _ = make_set(tmp_path)
    res = run_calibration(manifest, progress=False)
    m = res.mapping
    assert m.k_g.slope == pytest.approx(SLOPE_K, rel=1e-6)
    assert m.k_g.intercept == pytest.approx(ICPT_K, rel=1e-5)
    assert m.d_g.slope == pytest.approx(SLOPE_D, rel=1e-6)
    assert m.d_g.intercept == pytest.approx(ICPT_D, rel=1e-5)
    assert m.k_g.r2 == pytest.approx(1.0, abs=1e-9)
    assert (res.fits["status"] == "ok").all() and len(res.fits) == 18
    cmp = compare_to_truth(res, tmp_path / "truth.json")
    assert abs(cmp["k_g"]["slope_rel_error"]) < 1e-6
    assert cmp["d_g"]["median_rel_error_full"] < 1e-6
    assert cmp["k_g"]["n_full"] == 18


def test_noisy_set_intervals_and_no_coupling(tmp_path):
    manifest, _ = make_set(tmp_path, noise=3e-4, seed=4)
    res = run_calibration(manifest, progress=False)
    k = res.mapping.k_g
    assert k.slope_ci95[0] < k.slope < k.slope_ci95[1]
    assert k.slope == pytest.approx(SLOPE_K, rel=0.02)
    assert res.mapping.d_g.slope == pytest.approx(SLOPE_D, rel=0.03)
    assert 0.98 < k.r2 < 1.0
    assert res.mapping.coupling["k_g_vs_K_d"]["relevant"] is False


def test_cross_coupling_is_detected(tmp_path):
    manifest, _ = make_set(tmp_path, noise=3e-4, couple=15.0, seed=2)
    res = run_calibration(manifest, progress=False)
    c = res.mapping.coupling["k_g_vs_K_d"]
    assert c["significant"] and c["relevant"]
    assert c["ci95"][0] < 15.0 < c["ci95"][1]
    assert "significant and relevant" in res.summary()


def test_failed_and_outlier_trials_are_listed_not_dropped(tmp_path):
    (tmp_path / "trials").mkdir()
    t = np.arange(0, 2, 1 / 240)
    _write_trial(
        tmp_path / "trials/still.txt", t, 0.3 + np.random.default_rng(0).normal(0, 3e-4, t.size)
    )
    extra = [
        {"file": "trials/still.txt", "m_w": 2.0, "K_p": 2750, "K_d": 30, "repeat": 2},
        # a wrong weight in the manifest: k_g and d_g come out too low by 1/3 (the trial is a
        # copy of t04: one file listed twice is refused, see test_duplicate_manifest_rows...)
        {"file": "trials/t04b.txt", "m_w": 2.0 * 2 / 3, "K_p": 2750, "K_d": 30, "repeat": 2},
        # a track that is not in the file
        {
            "file": "trials/t05.txt",
            "m_w": 2.0,
            "K_p": 2750,
            "K_d": 50,
            "repeat": 2,
            "track": "weight",
        },
    ]
    manifest, _ = make_set(tmp_path, noise=2e-4, extra=extra)
    shutil.copyfile(tmp_path / "trials/t04.txt", tmp_path / "trials/t04b.txt")
    res = run_calibration(manifest, progress=False)
    f = res.fits
    assert len(f) == 21
    still = f[f["file"] == "trials/still.txt"].iloc[0]
    assert still["status"] == "failed" and "no oscillation" in still["reason"]
    lost = f[(f["file"] == "trials/t05.txt") & (f["repeat"] == 2)].iloc[0]
    assert lost["status"] == "failed" and "track 'weight' not found" in lost["reason"]
    wrong = f[(f["file"] == "trials/t04b.txt") & (f["repeat"] == 2)].iloc[0]
    assert wrong["status"] == "outlier" and "studentized residual" in wrong["reason"]
    assert not wrong["used_k_g"]
    assert res.mapping.k_g.n == 18
    assert res.mapping.k_g.slope == pytest.approx(SLOPE_K, rel=0.01)
    listed = {(e["file"], e["status"]) for e in res.mapping.excluded}
    assert ("trials/still.txt", "failed") in listed
    assert "failed: trials/still.txt" in res.summary()


def test_inverse_mapping_round_trip_and_json_schema(tmp_path):
    manifest, _ = make_set(tmp_path, noise=2e-4)
    res = run_calibration(manifest, tmp_path / "out", progress=False)
    d = json.loads((tmp_path / "out" / "mapping.json").read_text())
    assert d["schema"] == SCHEMA
    for q, vs in (("k_g", "K_p"), ("d_g", "K_d")):
        assert d[q]["vs"] == vs
        for key in ("slope", "intercept", "r2"):
            assert isinstance(d[q][key], float)
        assert len(d[q]["slope_ci95"]) == 2 and len(d[q]["intercept_ci95"]) == 2
    assert d["units"]["k_g"] == "N/m"
    assert len(d["data"]["K_p"]) == 18
    m = load_mapping(tmp_path / "out" / "mapping.json")
    assert m.k_g.slope == res.mapping.k_g.slope
    K_p, K_d = m.gains_for(4400.0, 35.0)
    assert m.ground_from_gains(K_p, K_d) == pytest.approx((4400.0, 35.0), rel=1e-12)
    assert m.k_g(K_p) == pytest.approx(4400.0)
    assert m.extrapolation(K_p, K_d) == []
    assert m.extrapolation(10 * K_p, K_d)[0].startswith("K_p")
    fits = pd.read_csv(tmp_path / "out" / "fits.csv")
    for col in ("file", "m_w", "K_p", "K_d", "repeat", "k_g", "d_g", "r2", "status"):
        assert col in fits.columns
    assert not list(tmp_path.glob(".out.tmp-*"))


def test_fit_line_against_numpy():
    rng = np.random.default_rng(1)
    x = np.linspace(0, 10, 30)
    y = 2 * x + 1 + rng.normal(0, 0.5, x.size)
    lm = fit_line(x, y, "x")
    slope, icpt = np.polyfit(x, y, 1)
    assert lm.slope == pytest.approx(slope) and lm.intercept == pytest.approx(icpt)
    assert lm.slope_ci95[0] < lm.slope < lm.slope_ci95[1]
    lo, hi = lm.band(x)
    assert np.all(lo < lm(x)) and np.all(lm(x) < hi)
    with pytest.raises(ValueError, match="same x"):
        fit_line(np.ones(5), y[:5], "x")


def test_mapping_load_errors(tmp_path):
    p = tmp_path / "m.json"
    p.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        GroundMapping.load(p)
    p.write_text(json.dumps({"k_g": {"vs": "K_p", "slope": 1.0}}))
    with pytest.raises(ValueError, match="missing key"):
        GroundMapping.load(p)


def _manifest(tmp_path, text, name="other.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_manifest_errors(tmp_path):
    (tmp_path / "a.txt").write_text("t\ty\n")
    with pytest.raises(ValueError, match=r"missing column\(s\) K_d"):
        read_manifest(_manifest(tmp_path, "file,m_w,K_p,repeat\na.txt,2,1000,1\n"))
    with pytest.raises(ValueError, match=r"row 2 \(a.txt\): K_p is missing"):
        read_manifest(_manifest(tmp_path, "file,m_w,K_p,K_d,repeat\na.txt,2,,10,1\n"))
    with pytest.raises(ValueError, match=r"K_d is not a finite number \('nan'\)"):
        read_manifest(_manifest(tmp_path, "file,m_w,K_p,K_d,repeat\na.txt,2,1,nan,1\n"))
    with pytest.raises(ValueError, match="m_w must be positive"):
        read_manifest(_manifest(tmp_path, "file,m_w,K_p,K_d,repeat\na.txt,0,1,1,1\n"))
    with pytest.raises(FileNotFoundError, match="trial file not found: b.txt"):
        read_manifest(_manifest(tmp_path, "file,m_w,K_p,K_d,repeat\nb.txt,2,1,1,1\n"))
    with pytest.raises(ValueError, match="no trials"):
        read_manifest(_manifest(tmp_path, "file,m_w,K_p,K_d,repeat\n"))


def test_cli_end_to_end(tmp_path, capsys):
    manifest, _ = make_set(tmp_path, noise=2e-4)
    out = tmp_path / "cal"
    assert main(["calibrate-emulator", str(manifest), "--out", str(out), "--no-progress"]) == 0
    names = {p.name for p in out.iterdir()}
    assert {"fits.csv", "mapping.json", "mapping.png", "trials_01.png", "trials_02.png"} <= names
    assert "k_g = " in capsys.readouterr().out
    assert (
        main(
            ["ground-gains", "--mapping", str(out / "mapping.json"), "--k-g", "4400", "--d-g", "35"]
        )
        == 0
    )
    lines = capsys.readouterr().out.splitlines()
    K_p = float(lines[0].split("=")[1])
    K_d = float(lines[1].split("=")[1])
    assert K_p == pytest.approx((4400 - ICPT_K) / SLOPE_K, rel=0.01)
    assert K_d == pytest.approx((35 - ICPT_D) / SLOPE_D, rel=0.03)


def test_cli_bad_input_returns_2_and_writes_nothing(tmp_path, capsys):
    manifest, _ = make_set(tmp_path)
    out = tmp_path / "cal"
    bad = _manifest(tmp_path, "file,m_w,K_p,K_d,repeat\ntrials/t00.txt,2,1000,nan,1\n")
    assert main(["calibrate-emulator", str(bad), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("hasta calibrate-emulator: error: manifest") and "K_d" in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()
    missing = _manifest(tmp_path, "file,m_w,K_p,K_d,repeat\nnope.txt,2,1000,10,1\n")
    assert main(["calibrate-emulator", str(missing), "--out", str(out), "--no-progress"]) == 2
    assert "not found: nope.txt" in capsys.readouterr().err
    assert not out.exists()
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert (
        main(["calibrate-emulator", str(manifest), "--out", str(blocker / "sub"), "--no-progress"])
        == 2
    )
    assert "cannot write to --out" in capsys.readouterr().err
    missing_mapping = str(tmp_path / "none.json")
    for k_g in ("4400", "nan"):
        args = ["ground-gains", "--mapping", missing_mapping, "--k-g", k_g, "--d-g", "35"]
        assert main(args) == 2
    assert "argument --k-g: must be a finite number, got 'nan'" in capsys.readouterr().err


def test_failed_run_keeps_previous_outputs(tmp_path):
    manifest, _ = make_set(tmp_path)
    out = tmp_path / "cal"
    assert (
        main(
            [
                "calibrate-emulator",
                str(manifest),
                "--out",
                str(out),
                "--no-progress",
                "--no-figures",
            ]
        )
        == 0
    )
    before = (out / "mapping.json").read_text()
    # every trial fails: the run must stop without touching the previous result
    t = np.arange(0, 1, 1 / 240)
    for i in range(4):
        _write_trial(tmp_path / f"flat{i}.txt", t, np.full(t.size, 0.2))
    bad = _manifest(
        tmp_path,
        "file,m_w,K_p,K_d,repeat\n" + "".join(f"flat{i}.txt,2,{1000 + i},10,1\n" for i in range(4)),
    )
    assert main(["calibrate-emulator", str(bad), "--out", str(out), "--no-progress"]) == 2
    assert (out / "mapping.json").read_text() == before
    assert not list(tmp_path.glob(".cal.tmp-*")) and not list(out.glob(".cal.tmp-*"))


def test_shipped_synthetic_set_meets_the_targets():
    from pathlib import Path

    from identification.calibration import format_comparison

    folder = Path(__file__).resolve().parent.parent / "data" / "emulator"
    res = run_calibration(folder / "manifest.csv", progress=False)
    assert len(res.fits) == 225
    cmp = compare_to_truth(res, folder / "truth.json")
    assert cmp["k_g"]["median_rel_error_full"] < 0.01
    assert cmp["d_g"]["median_rel_error_full"] < 0.03
    assert abs(cmp["k_g"]["slope_rel_error"]) < 0.01
    assert abs(cmp["d_g"]["slope_rel_error"]) < 0.01
    # the two deliberate defects are found and named
    f = res.fits.set_index("file")
    assert f.loc["trials/m2.5_Kp2750_Kd32_r2.txt", "status"] == "failed"
    assert "too few samples" in f.loc["trials/m2.5_Kp2750_Kd32_r2.txt", "reason"]
    assert f.loc["trials/m4.0_Kp3375_Kd44_r3.txt", "status"] == "outlier"
    assert "true 1.2" in format_comparison(cmp)


def test_weighted_map_discounts_poorly_determined_trials():
    """Trials with large fit errors (and a skew, as heavy damping gives) must not drag the map;
    the between-trial scatter tau is recovered and the intervals cover the truth."""
    rng = np.random.default_rng(3)
    x = np.repeat(np.linspace(1500, 4000, 5), 40)
    truth = 1.2 * x + 600
    tau = 0.004 * truth  # real scatter between trials
    se = np.where(rng.random(x.size) < 0.2, 0.03, 0.002) * truth  # 20 % poorly determined
    se = np.where(x == 1500, se * 1.5, se)
    y = (
        truth
        + rng.normal(0, tau)
        + rng.normal(0, se)
        + np.where(se > 0.01 * truth, 0.02, 0) * truth
    )
    ols = fit_line(x, y, "K_p")
    wls = fit_line(x, y, "K_p", se=se)
    assert wls.method == "random-effects WLS" and ols.method == "ols"
    assert abs(wls.slope - 1.2) < abs(ols.slope - 1.2)
    assert wls.intercept_ci95[0] < 600 < wls.intercept_ci95[1]
    assert wls.slope_ci95[0] < 1.2 < wls.slope_ci95[1]
    assert wls.between_trial_sd == pytest.approx(np.mean(tau), rel=0.35)
    with pytest.raises(ValueError, match="standard errors must be finite and positive"):
        fit_line(x, y, "K_p", se=np.zeros_like(se))
