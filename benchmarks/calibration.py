"""Benchmark: the 225-trial synthetic emulator calibration (no figures), target <= 5 s.

    python benchmarks/calibration.py

Prints the recovered vs true maps; the last lines are ``calibration_seconds: X`` and the
relative slope errors.
"""

from __future__ import annotations

import time
from pathlib import Path

from identification.calibration import compare_to_truth, format_comparison, run_calibration

HERE = Path(__file__).resolve().parent.parent / "data" / "emulator"


def main() -> None:
    start = time.perf_counter()
    result = run_calibration(HERE / "manifest.csv", progress=False)
    seconds = time.perf_counter() - start
    print(result.summary())
    cmp = compare_to_truth(result, HERE / "truth.json")
    print(format_comparison(cmp))
    print(f"calibration_seconds: {seconds:.3f}")
    print(f"k_g_slope_rel_error: {cmp['k_g']['slope_rel_error']:+.4%}")
    print(f"d_g_slope_rel_error: {cmp['d_g']['slope_rel_error']:+.4%}")


if __name__ == "__main__":
    main()
