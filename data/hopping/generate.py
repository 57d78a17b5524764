"""Regenerate the synthetic example hopping trial in this folder (deterministic).

    python data/hopping/generate.py

Writes ``trial.txt`` (a Tracker 6.0.8+ export: tracks ``body``, ``leg``, ``ground``, columns
``t, x, y`` in metres, tab-delimited, empty cells for dropped marks) and ``truth.json`` (the
parameters, offsets, switch times and noise settings it was made with). The trial is simulated
by the project's exact simulator (``identification.synthetic.synthetic_trial``); see README.md.
"""

from __future__ import annotations

import json
from pathlib import Path

from hasta_ctrl.params import HopParams
from identification.synthetic import synthetic_trial, write_synthetic

HERE = Path(__file__).resolve().parent
#: The hardware's middle leg and a ground setting of the paper's experiments; d_l is what the
#: identification has to find (the paper could not measure it).
PARAMS = {"k_l": 4279.0, "d_l": 25.0, "k_g": 4420.0, "d_g": 35.2, "E_in": 0.97}
SEED = 20250307


def main() -> None:
    trial = synthetic_trial(
        HopParams.from_values(**PARAMS),
        n_hops=8,
        skip_hops=3,
        rate_hz=240.0,
        noise_m=0.35e-3,
        drop_rate=0.02,
        jitter_s=2e-5,
        seed=SEED,
    )
    write_synthetic(trial, HERE / "trial.txt", layout="new", number_format="full")
    truth = dict(trial.truth)
    truth["generator"] = "data/hopping/generate.py"
    (HERE / "truth.json").write_text(json.dumps(truth, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {HERE / 'trial.txt'} ({trial.frame.shape[0]} frames) and truth.json")


if __name__ == "__main__":
    main()
