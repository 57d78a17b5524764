"""Generate the SYNTHETIC ground-emulator calibration set in this folder (deterministic).

    python data/emulator/generate.py            # rewrites trials/, manifest.csv, truth.json

3 weights x 5 K_p x 5 K_d x 3 repeats = 225 Tracker exports of a weight released on the plate,
simulated with the paper's model (m_w r'' = -k_g (r - r0) - d_g r' - m_w g) from a true linear
map of the gains plus a small per-trial scatter. See README.md for every choice.
"""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pandas as pd

from identification.oscillation import G, simulate_release
from identification.tracker import write_tracker

SEED = 20250301
RATE_HZ = 240.0
WEIGHTS_KG = (1.5, 2.5, 4.0)
K_P = (1500.0, 2125.0, 2750.0, 3375.0, 4000.0)
K_D = (8.0, 20.0, 32.0, 44.0, 56.0)
REPEATS = 3
TRUE_K = {"vs": "K_p", "slope": 1.2, "intercept": 600.0}  # k_g 2400 ... 5400 N/m
TRUE_D = {"vs": "K_d", "slope": 1.25, "intercept": 5.0}  # d_g 15 ... 75 N s/m
SCATTER_K = 0.004  # relative per-trial scatter of the true k_g about the map (1 sigma)
SCATTER_D = 0.01  # ... and of d_g
NOISE_M = 3.0e-4  # marker noise, 1 sigma [m]
DROP_RATE = 0.02  # fraction of frames without a mark (some in bursts of 2-4)
TREMOR_M = 1.5e-4  # hand tremor during the hold [m]

# (layout, delimiter, decimal, number_format, minus, bom, newline, two_tracks)
FORMATS = (
    ("new", "\t", ".", "full", "-", False, "\n", False),
    ("old", ",", ".", "full", "-", False, "\n", False),
    ("table", "\t", ".", "full", "-", False, "\n", False),
    ("new", ";", ",", "full", "-", False, "\r\n", False),
    ("old", ";", ",", "full", "\u2212", False, "\n", False),
    ("new", "\t", ".", "formatted", "-", False, "\n", False),
    ("new", "\t", ".", "full", "-", True, "\r\n", True),
    ("names-only", ",", ".", "full", "-", False, "\n", False),
    ("table", "\t", ",", "formatted", "-", False, "\n", False),
)

# two deliberate defects, as happen in real sessions (README.md)
LOST_TRACK = "m2.5_Kp2750_Kd32_r2.txt"  # marker lost 30 ms after the release
WRONG_WEIGHT = "m4.0_Kp3375_Kd44_r3.txt"  # manifest says 2.5 kg, the weight was 4.0 kg


def _frame(t, y, x, two_tracks: bool, rng) -> pd.DataFrame:
    if two_tracks:
        # a fixed reference marker on the rail is the first track; the weight is the second
        rail_x = x + 0.05 + rng.normal(0, NOISE_M, t.size)
        rail_y = 0.02 + rng.normal(0, NOISE_M, t.size)
        cols = [("rail", "x"), ("rail", "y"), ("weight", "x"), ("weight", "y")]
        data = np.column_stack([rail_x, rail_y, x, y])
    else:
        cols = [("mass A", "x"), ("mass A", "y")]
        data = np.column_stack([x, y])
    index = pd.Index(t, name="t")
    columns = pd.MultiIndex.from_tuples(cols, names=["track", "variable"])
    return pd.DataFrame(data, index=index, columns=columns)


def generate(folder: Path) -> dict:
    rng = np.random.default_rng(SEED)
    trials_dir = folder / "trials"
    if trials_dir.exists():
        shutil.rmtree(trials_dir)
    trials_dir.mkdir(parents=True)
    manifest, truth_trials = [], []
    i = 0
    for m_w in WEIGHTS_KG:
        for K_p in K_P:
            for K_d in K_D:
                for rep in range(1, REPEATS + 1):
                    name = f"m{m_w:.1f}_Kp{K_p:.0f}_Kd{K_d:.0f}_r{rep}.txt"
                    k_g = (TRUE_K["slope"] * K_p + TRUE_K["intercept"]) * (
                        1 + SCATTER_K * rng.standard_normal()
                    )
                    d_g = (TRUE_D["slope"] * K_d + TRUE_D["intercept"]) * (
                        1 + SCATTER_D * rng.standard_normal()
                    )
                    depth = rng.uniform(0.015, 0.025)
                    beta = d_g / (2 * m_w)
                    t_free = math.log(depth / NOISE_M) / beta + rng.uniform(0.3, 0.6)
                    y_unloaded = rng.uniform(0.08, 0.6)
                    t, y, t_rel = simulate_release(
                        k_g,
                        d_g,
                        m_w,
                        depth=depth,
                        rate=RATE_HZ,
                        t_rest=rng.uniform(0.3, 0.6),
                        t_push=rng.uniform(0.15, 0.3),
                        t_hold=rng.uniform(0.3, 0.6),
                        t_free=t_free,
                        noise=NOISE_M,
                        drop_rate=DROP_RATE,
                        tremor=TREMOR_M,
                        y_unloaded=y_unloaded,
                        rng=rng,
                    )
                    t = t + rng.integers(0, 200) / RATE_HZ  # clip start frame
                    t_rel = t_rel + (t[0] - 0.0)
                    x = rng.uniform(-0.2, 0.2) + rng.normal(0, NOISE_M, t.size)
                    x[np.isnan(y)] = np.nan
                    if name == LOST_TRACK:
                        keep = t <= t_rel + 0.03
                        t, y, x = t[keep], y[keep], x[keep]
                    fmt = FORMATS[i % len(FORMATS)]
                    layout, delim, dec, number_format, minus, bom, nl, two = fmt
                    frame = _frame(t, y, x, two, rng)
                    write_tracker(
                        trials_dir / name,
                        frame,
                        layout=layout,
                        delimiter=delim,
                        decimal=dec,
                        number_format=number_format,
                        minus=minus,
                        bom=bom,
                        newline=nl,
                    )
                    m_manifest = 2.5 if name == WRONG_WEIGHT else m_w
                    manifest.append(
                        {
                            "file": f"trials/{name}",
                            "m_w": m_manifest,
                            "K_p": K_p,
                            "K_d": K_d,
                            "repeat": rep,
                            "track": "weight" if two else "",
                            "column": "y",
                            "format": number_format,
                        }
                    )
                    truth_trials.append(
                        {
                            "file": f"trials/{name}",
                            "m_w": m_w,
                            "K_p": K_p,
                            "K_d": K_d,
                            "repeat": rep,
                            "k_g": k_g,
                            "d_g": d_g,
                            "zeta": d_g / (2 * math.sqrt(k_g * m_w)),
                            "format": number_format,
                            "layout": layout,
                            "delimiter": delim,
                            "decimal": dec,
                            "t_release": t_rel,
                            "depth_m": depth,
                            "y_unloaded_m": y_unloaded,
                            "static_sag_m": G * m_w / k_g,
                            "defect": (
                                "tracking lost 30 ms after the release"
                                if name == LOST_TRACK
                                else "manifest m_w 2.5 kg, true 4.0 kg"
                                if name == WRONG_WEIGHT
                                else None
                            ),
                        }
                    )
                    i += 1
    with open(folder / "manifest.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=list(manifest[0]))
        w.writeheader()
        w.writerows(manifest)
    truth = {
        "synthetic": True,
        "generator": "data/emulator/generate.py",
        "seed": SEED,
        "rate_hz": RATE_HZ,
        "noise_m": NOISE_M,
        "drop_rate": DROP_RATE,
        "tremor_m": TREMOR_M,
        "scatter": {"k_g": SCATTER_K, "d_g": SCATTER_D},
        "g": G,
        "k_g": TRUE_K,
        "d_g": TRUE_D,
        "units": {"k_g": "N/m", "d_g": "N s/m", "m_w": "kg", "track": "m"},
        "trials": truth_trials,
    }
    (folder / "truth.json").write_text(json.dumps(truth, indent=1) + "\n", encoding="utf-8")
    return truth


if __name__ == "__main__":
    here = Path(__file__).resolve().parent
    result = generate(here)
    size = sum(p.stat().st_size for p in (here / "trials").iterdir())
    print(f"wrote {len(result['trials'])} trials ({size / 1e6:.1f} MB) to {here / 'trials'}")
