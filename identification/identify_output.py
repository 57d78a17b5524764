"""Files of an identification: ``identified.json``, ``fit.png`` and ``residuals.csv``.

:func:`write_outputs` renders everything in memory first and then writes each file atomically
(:func:`hasta_ctrl.atomic.atomic_path`), ``identified.json`` last, so a failed run leaves nothing
and a reader that sees ``identified.json`` sees the rest. For a manifest, ``fit.png`` shows the
first trial and ``fits/<k>_<name>.png`` every trial.

``fit.png``: for each track (body, toe, plate; Tracker's frame, mm) the marked samples (dots)
and the fitted model (line), stance shaded; below, the residuals of all three tracks (mm).
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
from pathlib import Path

import numpy as np

from identification.segment import TRACK_KEYS

__all__ = ["write_outputs", "fit_figure", "OUTPUT_FILES"]

OUTPUT_FILES = ("identified.json", "fit.png", "residuals.csv")
_COLORS = {"body": "tab:blue", "toe": "tab:orange", "ground": "tab:green"}
_NAMES = {"body": "body marker", "toe": "toe marker", "ground": "plate marker"}


def fit_figure(trial, *, title: str | None = None) -> bytes:
    """The fit of one :class:`~identification.identify.TrialResult` as PNG bytes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(
        4, 1, figsize=(12, 9), sharex=True, gridspec_kw={"height_ratios": [1, 1, 1, 0.8]}
    )
    t = trial.t
    stance = []
    for ph in trial.phases:
        if ph["mode"] == "stance":
            stance.append((ph["t_start_s"], ph["t_end_s"]))
    for ax in axes:
        for a, b in stance:
            ax.axvspan(a, b, color="0.88", lw=0, zorder=0)
    for ax, key in zip(axes[:3], TRACK_KEYS, strict=True):
        m, f = trial.measured[key], trial.fitted[key]
        ok = np.isfinite(m)
        ax.plot(t[ok], 1e3 * m[ok], ".", ms=2.5, color=_COLORS[key], label="measured")
        ax.plot(t, 1e3 * f, "-", lw=0.9, color="k", label="fitted")
        ax.set_ylabel(f"{_NAMES[key]} y [mm]")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8, ncol=2)
    for key in TRACK_KEYS:
        m, f = trial.measured[key], trial.fitted[key]
        ok = np.isfinite(m)
        rms = 1e3 * trial.rms[key]
        axes[3].plot(
            t[ok],
            1e3 * (m[ok] - f[ok]),
            ".",
            ms=2,
            color=_COLORS[key],
            label=f"{key} (RMS {rms:.3f} mm)",
        )
    axes[3].axhline(0.0, color="k", lw=0.6)
    axes[3].set_ylabel("residual [mm]")
    axes[3].set_xlabel("t [s] (the file's clock); stance shaded")
    axes[3].legend(loc="upper right", fontsize=8, ncol=3)
    axes[3].grid(alpha=0.3)
    axes[0].set_title(title or trial.name, fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def _clean(o):
    """NaN and infinities as null (strict JSON)."""
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [_clean(v) for v in o]
    if isinstance(o, float | np.floating) and not math.isfinite(float(o)):
        return None
    return o


def _residual_csv(result) -> str:
    buf = io.StringIO()
    cols = ["trial", "frame", "t_s", "track", "measured_m", "fitted_m", "residual_m", "mode"]
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for row in result.residual_rows():
        row = dict(row)
        for k in ("t_s", "measured_m", "fitted_m", "residual_m"):
            row[k] = f"{row[k]:.10g}"
        w.writerow(row)
    return buf.getvalue()


def write_outputs(result, out_dir, *, figures: bool = True) -> list[Path]:
    """Write ``identified.json``, ``residuals.csv`` and (``figures``) ``fit.png`` into
    ``out_dir`` (created if needed); returns the paths written."""
    from hasta_ctrl.atomic import atomic_path

    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out} exists and is not a directory")
    files: dict[str, bytes] = {}
    files["residuals.csv"] = _residual_csv(result).encode("utf-8")
    if figures:
        files["fit.png"] = fit_figure(result.trials[0])
        if len(result.trials) > 1:
            for k, tr in enumerate(result.trials, start=1):
                stem = re.sub(r"[^A-Za-z0-9._-]+", "_", Path(tr.name).stem)[:60]
                files[f"fits/{k:02d}_{stem}.png"] = fit_figure(tr, title=f"{k}: {tr.name}")
    doc = _clean(result.to_json())
    files["identified.json"] = (
        json.dumps(doc, indent=2, allow_nan=False, default=_json_default) + "\n"
    ).encode("utf-8")
    try:
        out.mkdir(parents=True, exist_ok=True)
        if any("/" in name for name in files):
            (out / "fits").mkdir(exist_ok=True)
    except OSError as exc:
        raise OSError(f"cannot write to --out {out}: {exc.strerror or exc}") from None
    written = []
    order = sorted(files, key=lambda n: n == "identified.json")  # the JSON last
    for name in order:
        path = out / name
        try:
            with atomic_path(path) as tmp:
                tmp.write_bytes(files[name])
        except OSError as exc:
            raise OSError(f"cannot write {path}: {exc.strerror or exc}") from None
        written.append(path)
    return written
