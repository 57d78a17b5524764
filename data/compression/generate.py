"""Generate the SYNTHETIC leg-compression table in this folder (deterministic).

    python data/compression/generate.py          # rewrites table.csv

Five leg settings x 25 motor angles of p = f_p(theta_m, k_l) from the spool model of
firmware_bridge.spool (growing spool radius, tendon/frame compliance in series with the leg),
plus 0.05 mm of measurement noise. See README.md.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from firmware_bridge.spool import SpoolModel

SEED = 20250611
K_L = (3351.0, 3800.0, 4279.0, 4800.0, 5341.0)  # N/m: the paper's three settings and two between
THETA_REV = np.round(np.linspace(0.04, 1.0, 25), 6)  # motor output angle, rev (taut at 0)
NOISE_M = 5.0e-5  # 1 sigma measurement noise of p [m]
SPOOL = SpoolModel()  # r0 = 7.5 mm, +0.5 mm per turn, k_t = 60 kN/m


def main() -> Path:
    rng = np.random.default_rng(SEED)
    out = Path(__file__).with_name("table.csv")
    rows = []
    for k_l in K_L:
        for theta in THETA_REV:
            p = SPOOL.compression_m(float(theta), k_l) + rng.normal(0.0, NOISE_M)
            rows.append((f"{k_l:g}", f"{theta:.4f}", f"{p:.7f}"))
    with out.open("w", newline="") as fh:
        writer = csv.writer(fh, lineterminator="\n")
        writer.writerow(("k_l", "theta_m_rev", "p_m"))
        writer.writerows(rows)
    return out


if __name__ == "__main__":
    print(f"wrote {main()}")
