"""Benchmark: the 225-trial synthetic emulator calibration (no figures), target <= 5 s.

    python benchmarks/calibration.py

Prints the recovered vs true maps; the last lines are ``calibration_seconds: X`` and the
relative slope errors.
"""

from __future__ import annotations

import time
from pathlib import Path

from identification.calibration import compare_to_truth, run_calibration

HERE = Path(__file__).resolve().parent.parent / "data" / "emulator"


def main() -> None:
    start = time.perf_counter()
    result = run_calibration(HERE / "manifest.csv", progress=False)
    seconds = time.perf_counter() - start
    print(result.summary())
    cmp = compare_to_truth(result, HERE / "truth.json")
    for q in ("k_g", "d_g"):
        c = cmp[q]
        print(f"{q} vs {c['vs']}: slope {c['slope']:.5g} (true {c['true_slope']:.5g}), "
              f"intercept {c['intercept']:.5g} (true {c['true_intercept']:.5g}); "
              f"median per-trial |error| {c['median_rel_error_full']:.3%} on {c['n_full']} "
              f"full-precision trials ({c['median_rel_error_all']:.3%} on all {c['n_all']})")
    print(f"calibration_seconds: {seconds:.3f}")
    print(f"k_g_slope_rel_error: {cmp['k_g']['slope_rel_error']:+.4%}")
    print(f"d_g_slope_rel_error: {cmp['d_g']['slope_rel_error']:+.4%}")


if __name__ == "__main__":
    main()
