"""Identification from synthetic trials: noise-free recovery, manifests, priors, the CLI."""

import json

import numpy as np
import pytest

from hasta_ctrl.cli import main
from hasta_ctrl.params import HopParams
from identification.calibration import GroundMapping, LinearMap
from identification.identify import (
    IdentificationError,
    IdentifyOptions,
    TrialSpec,
    identify,
    prior_from_mapping,
    read_manifest,
)
from identification.segment import TrialError, segment, trial_from_frame
from identification.synthetic import synthetic_trial, write_synthetic

P1 = {"k_l": 4279.0, "d_l": 30.0, "k_g": 4420.0, "d_g": 35.2, "E_in": 1.5}
P2 = {"k_l": 4279.0, "d_l": 30.0, "k_g": 3410.8, "d_g": 53.3, "E_in": 1.5}


def _trial(params=P1, *, n_hops=4, noise=0.0, seed=1, **kw):
    kw.setdefault("jitter_s", 0.0 if noise == 0 else 2e-5)
    return synthetic_trial(
        HopParams.from_values(**params), n_hops=n_hops, noise_m=noise, seed=seed, **kw
    )


def _rel(a, b):
    return abs(a / b - 1)


# ----------------------------------------------------------------------------- recovery
def test_noise_free_trial_recovers_the_parameters_from_a_poor_start():
    tr = _trial(drop_rate=0.03)
    res = identify(
        [TrialSpec(tr.frame, P1["k_l"], P1["E_in"])],
        IdentifyOptions(guess={"d_l": 15.0, "k_g": 2700.0, "d_g": 52.0}),
    )
    for name in ("d_l", "k_g", "d_g"):
        assert _rel(res.estimate(name).value, P1[name]) < 1e-4, name
    trial = res.trials[0]
    for key in ("body", "toe", "ground"):
        assert abs(trial.offsets[key] - tr.truth["offsets_m"][key]) < 1e-7
    true_sw = np.array([s["t_s"] for s in tr.truth["switches"]])
    found = np.array([s["t_s"] for s in trial.switches])
    assert found.shape == true_sw.shape
    assert np.abs(found - true_sw).max() < 1e-6


def test_noise_free_robot_guards_with_E_in_and_time_offsets():
    tr = _trial(robot_guards=True, seed=4)
    res = identify(
        [TrialSpec(tr.frame, P1["k_l"], 1.02 * P1["E_in"])],  # E_in known only to 2 %
        IdentifyOptions(robot_guards=True, fit_E_in=True, time_offsets=True),
    )
    assert res.model == "paper-robot-guards"
    for name in ("d_l", "k_g", "d_g"):
        assert _rel(res.estimate(name).value, P1[name]) < 1e-4, name
    assert _rel(res.trials[0].E_in, P1["E_in"]) < 1e-4
    assert max(abs(v) for v in res.trials[0].time_offsets.values()) < 1e-7
    lo = [s for s in res.trials[0].switches if s["kind"] == "liftoff"]
    td = [s for s in res.trials[0].switches if s["kind"] == "touchdown"]
    gaps = [b["t_s"] - a["t_s"] for a in td for b in lo if 0 < b["t_s"] - a["t_s"] < 0.2]
    assert gaps and np.allclose(gaps, 0.150, atol=1e-9)


def test_noisy_trial_interval_covers_and_profile_brackets_it():
    tr = _trial(n_hops=6, noise=0.35e-3, seed=11)
    res = identify([TrialSpec(tr.frame, P1["k_l"], P1["E_in"])], IdentifyOptions(profile=True))
    for name in ("d_l", "k_g", "d_g"):
        e = res.estimate(name)
        assert e.ci95[0] < e.value < e.ci95[1]
        assert _rel(e.value, P1[name]) < 0.03
        if name in ("d_l", "d_g"):
            lo, hi = e.profile_ci95
            assert lo < e.value < hi
            # nearly linear here: the profile interval is close to the Gauss-Newton one
            assert abs((hi - lo) / (e.ci95[1] - e.ci95[0]) - 1) < 0.25
    noise = res.trials[0].sigma
    assert all(2.5e-4 < v < 4.5e-4 for v in noise.values())
    assert 0.8 < res.solver["s2"] < 1.2


def test_manifest_shares_ground_and_leg(tmp_path):
    a = _trial(P1, seed=2)
    b = _trial(P2, seed=3)
    c = _trial(P2, seed=5)
    rows = ["file,k_l,E_in,ground"]
    for name, tr, p, g in (
        ("a.txt", a, P1, "hard"),
        ("b.txt", b, P2, "soft"),
        ("c.txt", c, P2, "soft"),
    ):
        write_synthetic(tr, tmp_path / name, number_format="repr")
        rows.append(f"{name},{p['k_l']},{p['E_in']},{g}")
    (tmp_path / "manifest.csv").write_text("\n".join(rows) + "\n")
    specs = read_manifest(tmp_path / "manifest.csv")
    res = identify(specs, IdentifyOptions())
    doc = res.to_json()
    assert doc["kind"] == "manifest"
    assert set(doc["d_l"]) == {"k_l=4279"}
    assert set(doc["k_g"]) == {"hard", "soft"}
    assert _rel(doc["d_l"]["k_l=4279"]["value"], 30.0) < 1e-4
    assert _rel(doc["k_g"]["hard"]["value"], P1["k_g"]) < 1e-4
    assert _rel(doc["d_g"]["soft"]["value"], P2["d_g"]) < 1e-4
    assert len(doc["trials"]) == 3


# ----------------------------------------------------------------------------- priors
def _mapping(k_shift=0.0):
    """A calibration map with k_g = 1.2 K_p + 600 (+ shift) and d_g = 1.25 K_d + 5."""

    def lin(vs, slope, icpt):
        return LinearMap(
            vs=vs,
            slope=slope,
            intercept=icpt,
            slope_ci95=(slope - 0.01, slope + 0.01),
            intercept_ci95=(icpt - 20, icpt + 20),
            r2=0.99,
            n=75,
            cov=((1e-5, -1e-2), (-1e-2, 25.0)),
            between_trial_sd=0.004 * icpt,
        )

    return GroundMapping(k_g=lin("K_p", 1.2, 600.0 + k_shift), d_g=lin("K_d", 1.25, 5.0))


def test_prior_from_mapping_adds_line_and_scatter():
    pr = prior_from_mapping(_mapping(), 3183.33, 24.16)
    assert pr["k_g"][0] == pytest.approx(1.2 * 3183.33 + 600)
    line_var = 1e-5 * 3183.33**2 - 2e-2 * 3183.33 + 25.0
    assert pr["k_g"][1] == pytest.approx(np.sqrt(line_var + (0.004 * 600) ** 2))


def test_prior_is_combined_and_disagreement_flagged():
    tr = _trial(n_hops=5, noise=0.35e-3, seed=7)
    K_p, K_d = (P1["k_g"] - 600) / 1.2, (P1["d_g"] - 5) / 1.25
    spec = TrialSpec(tr.frame, P1["k_l"], P1["E_in"], K_p=K_p, K_d=K_d)
    good = identify([spec], mapping=_mapping())
    assert good.priors and all(a["agree"] for a in good.agreement.values())
    assert good.to_json()["estimate"] == "combined"
    assert good.estimate("k_g").se < good.video_only[1].se  # the prior adds information
    bad = identify([spec], mapping=_mapping(k_shift=400.0))  # the rail friction story
    assert not bad.agreement["k_g"]["agree"]
    assert bad.agreement["d_g"]["agree"]
    assert "DISAGREE" in bad.summary()


# ----------------------------------------------------------------------------- bad input
def test_segmentation_errors():
    tr = _trial(n_hops=2, seed=3)
    with pytest.raises(TrialError, match="fewer than 3 hops"):
        segment(trial_from_frame(tr.frame), l=0.0975)
    frame = _trial().frame.copy()
    frame[("ground", "y")] = frame[("leg", "y")].to_numpy() - 0.02  # plate glued to the toe
    with pytest.raises(TrialError, match="no flight found"):
        segment(trial_from_frame(frame), l=0.0975)
    frame = _trial().frame.copy()
    frame[("leg", "y")] = frame[("body", "y")].to_numpy()  # the body tracked as the toe
    with pytest.raises(TrialError, match="no contact found"):
        segment(trial_from_frame(frame), l=0.0975)
    with pytest.raises(TrialError, match="no track 'foot' for the toe marker"):
        trial_from_frame(_trial().frame, {"toe": "foot"})


def test_a_start_far_off_is_an_error_not_an_answer():
    tr = _trial()  # k_g = 4420, searched within [225, 2700] from this start
    with pytest.raises(IdentificationError, match="bound of its search range|did not converge"):
        identify(
            [TrialSpec(tr.frame, P1["k_l"], P1["E_in"])], IdentifyOptions(guess={"k_g": 900.0})
        )


# ----------------------------------------------------------------------------- CLI
@pytest.fixture(scope="module")
def trial_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("hop")
    tr = _trial(n_hops=4, noise=0.35e-3, seed=21)
    write_synthetic(tr, d / "trial.txt")
    return d / "trial.txt"


def test_cli_writes_the_three_files(trial_file, tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["identify", str(trial_file), "--k-l", "4279", "--E-in", "1.5", "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "d_l" in text and "wrote" in text
    doc = json.loads((out / "identified.json").read_text())
    for name in ("d_l", "k_g", "d_g"):
        assert set(doc[name]) >= {"value", "ci95"}
        lo, hi = doc[name]["ci95"]
        assert lo < doc[name]["value"] < hi
    assert doc["trials"][0]["rms_residual_m"]["toe"] < 1e-3
    assert (out / "fit.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    lines = (out / "residuals.csv").read_text().splitlines()
    assert lines[0] == "trial,frame,t_s,track,measured_m,fitted_m,residual_m,mode"
    assert len(lines) > 3 * 200


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--tracks", "toe=foot"], "no track 'foot'"),
        (["--k-l", "-3"], "--k-l: must be greater than 0, got '-3'"),
        (["--guess", "k_g=fast"], "--guess: expected NAME=NUMBER"),
        (["--prior", "nowhere.json", "--K-p", "1", "--K-d", "1"], "mapping not found"),
        (["--prior", "nowhere.json"], "--prior needs the trial's gains"),
    ],
)
def test_cli_bad_input_one_line_exit_2_nothing_written(
    trial_file, tmp_path, capsys, extra, message
):
    out = tmp_path / "out"
    args = ["identify", str(trial_file), "--out", str(out)]
    if "--k-l" not in extra:
        args += ["--k-l", "4279"]
    args += ["--E-in", "1.5", *extra]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
    assert not out.exists()


def test_cli_missing_file_and_missing_k_l(tmp_path, capsys):
    assert (
        main(
            [
                "identify",
                str(tmp_path / "none.txt"),
                "--k-l",
                "1",
                "--E-in",
                "1",
                "--out",
                str(tmp_path / "o"),
            ]
        )
        == 2
    )
    assert "no such trial or manifest" in capsys.readouterr().err
    (tmp_path / "t.txt").write_text("t\ty\n0\t1\n")
    assert main(["identify", str(tmp_path / "t.txt"), "--out", str(tmp_path / "o")]) == 2
    assert "needs --k-l and --E-in" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
