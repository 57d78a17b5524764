"""calibrate-emulator and ground-gains under hostile input: malformed mappings, unusable gains,
repeated or foreign manifest rows, gains that do not vary, and outputs that must stay whole."""

import csv
import json

import numpy as np
import pytest
from test_calibration import _write_trial, make_set

from hasta_ctrl.atomic import LEDGER
from hasta_ctrl.cli import main
from identification.calibration import GroundMapping, fit_line, run_calibration
from identification.oscillation import simulate_release


def _err_line(capsys):
    captured = capsys.readouterr()
    assert captured.err.count("\n") == 1, captured.err
    assert "Traceback" not in captured.err
    return captured.err


@pytest.fixture(scope="module")
def mapping_dict():
    x = np.array([1500.0, 2750.0, 4000.0, 1500.0, 4000.0])
    k = fit_line(x, 1.2 * x + 600 + np.array([1, -1, 0.5, -0.5, 0.2]), "K_p")
    xd = np.array([8.0, 20.0, 56.0, 32.0, 44.0])
    d = fit_line(xd, 1.25 * xd + 5 + np.array([0.1, -0.1, 0.05, 0, -0.02]), "K_d")
    return GroundMapping(k_g=k, d_g=d).to_dict()


def _mapping_file(tmp_path, d=None, raw=None):
    p = tmp_path / "mapping.json"
    p.write_bytes(raw if raw is not None else json.dumps(d).encode())
    return p


def _gains(path, k_g="4400", d_g="35"):
    return main(["ground-gains", "--mapping", str(path), "--k-g", k_g, "--d-g", d_g])


# ----------------------------------------------------------------------- malformed mapping.json
def _edit(d, key, field, value):
    d = json.loads(json.dumps(d))
    d[key][field] = value
    return d


@pytest.mark.parametrize(
    "change, text",
    [
        (("k_g", "x_range", [1]), "k_g: x_range must be a list of two numbers"),
        (("k_g", "x_range", 5), "k_g: x_range must be a list of two numbers"),
        (("d_g", "slope_ci95", [1, 2, 3]), "d_g: slope_ci95 must be a list of two numbers"),
        (("k_g", "slope", True), "k_g: slope must be a number, got True"),
        (("k_g", "slope", "1.2"), "k_g: slope must be a number"),
        (("k_g", "cov", [[1, 2]]), "k_g: cov must be a 2 x 2 list"),
        (("k_g", "n", -3), "k_g: n must be a non-negative integer"),
        (("k_g", "slope", int("1" * 401)), "k_g: slope is too large"),
    ],
)
def test_malformed_mapping_entries_are_one_line_naming_the_file(
    mapping_dict, change, text, tmp_path, capsys
):
    path = _mapping_file(tmp_path, _edit(mapping_dict, *change))
    with pytest.raises(ValueError) as err:
        GroundMapping.load(path)
    assert str(path) in str(err.value) and text in str(err.value)
    assert _gains(path) == 2
    assert f"mapping {path} {text}" in _err_line(capsys)


@pytest.mark.parametrize(
    "raw, text",
    [
        (b"[" * 100_000 + b"]" * 100_000, "not a mapping (JSON nested too deeply)"),
        (bytes(range(256)), "not UTF-8 text (byte 0x80 at offset 128)"),
        (b'{"k_g": ' + b"1" * 5000 + b"}", "not valid JSON"),
        (b"[1, 2]", "not a JSON object"),
        (b'{"k_g": [], "d_g": {}}', "k_g: expected an object"),
    ],
)
def test_unreadable_mapping_files_are_one_line_naming_the_file(raw, text, tmp_path, capsys):
    path = _mapping_file(tmp_path, raw=raw)
    assert _gains(path) == 2
    err = _err_line(capsys)
    assert f"mapping {path}" in err and text in err


def test_mapping_that_is_a_folder(tmp_path, capsys):
    assert _gains(tmp_path) == 2
    assert f"mapping {tmp_path}: cannot read" in _err_line(capsys)


# --------------------------------------------------------------------------- unusable gains
def test_negative_gains_are_an_error_not_a_warning(mapping_dict, tmp_path, capsys):
    path = _mapping_file(tmp_path, mapping_dict)
    assert _gains(path, "10", "1") == 2
    captured = capsys.readouterr()
    assert captured.out == ""  # no gain printed at all
    assert captured.err.count("\n") == 1
    assert "K_p = -" in captured.err and "cannot use a negative gain" in captured.err
    with pytest.raises(ValueError, match="K_d = -.*negative gain"):
        GroundMapping.from_dict(mapping_dict).gains_for(4400, 1)


def test_a_slope_too_small_to_invert_is_an_error(mapping_dict, tmp_path, capsys):
    path = _mapping_file(tmp_path, _edit(mapping_dict, "k_g", "slope", 1e-320))
    assert _gains(path) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and "inf" not in captured.out
    assert "K_p for k_g = 4400 N/m is not finite" in captured.err
    assert "too small to invert" in captured.err


def test_usable_gains_outside_the_range_are_printed_with_a_warning(mapping_dict, tmp_path, capsys):
    path = _mapping_file(tmp_path, mapping_dict)
    assert _gains(path, "9000", "35") == 0
    captured = capsys.readouterr()
    assert captured.out.startswith("K_p = ") and "outside the calibrated range" in captured.err


# --------------------------------------------------------------------------------- manifests
def _append_row(manifest, **row):
    with open(manifest, newline="") as fh:
        reader = csv.DictReader(fh)
        fields, rows = reader.fieldnames, list(reader)
    with open(manifest, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields)
        writer.writeheader()
        writer.writerows([*rows, row])


def _small_set(folder, K_p_values, K_d_values, m_w=2.0):
    """One trial per (K_p, K_d) pair, noise free."""
    (folder / "trials").mkdir(parents=True, exist_ok=True)
    lines = ["file,m_w,K_p,K_d,repeat"]
    for i, (K_p, K_d) in enumerate(zip(K_p_values, K_d_values, strict=True)):
        t, y, _ = simulate_release(1.2 * K_p + 600, 1.25 * K_d + 5, m_w, y_unloaded=0.3)
        _write_trial(folder / f"trials/s{i}.txt", t, y)
        lines.append(f"trials/s{i}.txt,{m_w},{K_p},{K_d},1")
    manifest = folder / "manifest.csv"
    manifest.write_text("\n".join(lines) + "\n")
    return manifest


@pytest.mark.parametrize(
    "K_p, K_d, text",
    [
        ([1500] * 4, [8, 20, 32, 44], "all trials have the same K_p = 1500"),
        ([1500, 2125, 2750, 3375], [20] * 4, "all trials have the same K_d = 20"),
    ],
)
def test_gains_that_do_not_vary_are_named_not_a_singular_matrix(K_p, K_d, text, tmp_path, capsys):
    manifest = _small_set(tmp_path, K_p, K_d)
    out = tmp_path / "cal"
    assert main(["calibrate-emulator", str(manifest), "--out", str(out), "--no-progress"]) == 2
    err = _err_line(capsys)
    assert text in err and "Singular" not in err
    assert not out.exists()


def test_gains_that_vary_together_leave_coupling_untestable_not_a_crash(tmp_path):
    manifest = _small_set(tmp_path, [1500, 2125, 2750, 3375, 4000], [8, 20, 32, 44, 56])
    res = run_calibration(manifest, progress=False)
    for c in res.mapping.coupling.values():
        assert c["coefficient"] is None and "vary together" in c["note"]


@pytest.mark.parametrize(
    "spelling", ["trials/t03.txt", "trials/../trials/t03.txt", "./trials/t03.txt"]
)
def test_a_trial_listed_twice_is_refused_naming_both_rows(spelling, tmp_path, capsys):
    manifest, _ = make_set(tmp_path)
    _append_row(manifest, file=spelling, m_w=2.0, K_p=1500.0, K_d=40.0, repeat=9)
    out = tmp_path / "cal"
    assert main(["calibrate-emulator", str(manifest), "--out", str(out), "--no-progress"]) == 2
    err = _err_line(capsys)
    assert "rows 5 and 20 list the same trial" in err and "t03.txt" in err
    assert not out.exists()


def test_the_same_file_with_another_track_is_another_trial(tmp_path):
    manifest, _ = make_set(tmp_path)
    from identification.calibration import read_manifest

    text = manifest.read_text().splitlines()
    header = text[0] + ",track"
    rows = [r + ",mass A" for r in text[1:]] + [text[1] + ",other track"]
    manifest.write_text("\n".join([header, *rows]) + "\n")
    assert len(read_manifest(manifest)) == 19


def test_rows_outside_the_manifest_folder_are_warned_and_never_quoted(tmp_path, capsys):
    secret = tmp_path / "private.txt"
    secret.write_text("SECRET-TOKEN-4711 do not leak\nline two\n")
    folder = tmp_path / "cal-set"
    manifest, _ = make_set(folder)
    _append_row(manifest, file="../private.txt", m_w=2.0, K_p=2000, K_d=30, repeat=1)
    out = tmp_path / "out"
    assert main(["calibrate-emulator", str(manifest), "--out", str(out), "--no-progress"]) == 0
    captured = capsys.readouterr()
    warnings = [line for line in captured.err.splitlines() if "warning" in line]
    assert (
        len(warnings) == 1
        and "row 20: ../private.txt is outside the manifest's folder" in (warnings[0])
    )
    written = b"".join(p.read_bytes() for p in out.iterdir() if p.suffix in (".csv", ".json"))
    for text in (captured.out, captured.err, written.decode()):
        assert "SECRET" not in text and "leak" not in text
    fits = (out / "fits.csv").read_text()
    assert "details withheld: the file is outside the manifest's folder" in fits


# -------------------------------------------------------------------------------- outputs
def test_failed_run_leaves_no_created_parent_folders(tmp_path, capsys):
    t = np.arange(0, 1, 1 / 240)
    for i in range(4):
        _write_trial(tmp_path / f"flat{i}.txt", t, np.full(t.size, 0.2))
    manifest = tmp_path / "m.csv"
    manifest.write_text(
        "file,m_w,K_p,K_d,repeat\n" + "".join(f"flat{i}.txt,2,{1000 + i},10,1\n" for i in range(4))
    )
    before = sorted(p.name for p in tmp_path.iterdir())
    out = tmp_path / "new" / "deeper" / "cal"
    assert main(["calibrate-emulator", str(manifest), "--out", str(out), "--no-progress"]) == 2
    assert "only 0 usable trials" in _err_line(capsys)
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_rerun_keeps_the_users_own_pages_and_removes_only_its_own(tmp_path, capsys):
    manifest, _ = make_set(tmp_path)
    out = tmp_path / "cal"
    args = ["calibrate-emulator", str(manifest), "--out", str(out), "--no-progress"]
    assert main(args) == 0
    assert (out / "trials_02.png").is_file()
    (out / "trials_09.png").write_bytes(b"the user's own page")
    (out / "notes.md").write_text("mine")
    # rerun with the first 15 trials only: one page; trials_02.png was ours and goes
    lines = manifest.read_text().splitlines()
    manifest.write_text("\n".join(lines[:16]) + "\n")
    assert main(args) == 0
    names = {p.name for p in out.iterdir()}
    assert "trials_01.png" in names and "trials_02.png" not in names
    assert (out / "trials_09.png").read_bytes() == b"the user's own page"
    assert (out / "notes.md").read_text() == "mine"
    assert {n for n in names if n.startswith(".")} == {LEDGER}
    assert json.loads((out / "mapping.json").read_text())["k_g"]["n"] <= 15
