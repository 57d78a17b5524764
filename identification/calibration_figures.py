"""PNG figures of a calibration run: each trial's data with its fit, and the two gain maps.

Trials are drawn 15 to a page (5 rows x 3 columns) in the order (m_w, K_p, K_d, repeat), so a
full 3 x 5 x 5 x 3 grid gives one page per weight and K_p (``trials_01.png`` ...). The maps go
to ``mapping.png``: each map's data (by weight; outliers as crosses), the fitted line and its
95 % confidence band. Panels sit at fixed positions (no layout engine at save time);
:func:`figure_jobs` lists the files as independent jobs for :mod:`hasta_ctrl.figure_pool`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_all", "plot_trials", "plot_trial_page", "plot_mapping", "figure_jobs"]

PANELS = (5, 3)


def plot_all(result, out_dir) -> list[Path]:
    """Write every figure of ``result`` into ``out_dir``; returns the paths."""
    return [*plot_trials(result, out_dir), plot_mapping(result, out_dir)]


def figure_jobs(result, out_dir, *, pages: bool = True) -> list:
    """The figures of ``result`` as jobs of stage ``"calibration figures"``: ``mapping.png``
    and, with ``pages``, one job per page of trials."""
    from hasta_ctrl.figure_pool import FigureJob

    out = Path(out_dir)
    jobs = [FigureJob("calibration figures", "mapping", plot_mapping, (result,), out)]
    if pages:
        jobs += [
            FigureJob("calibration figures", f"trials_{n:02d}", plot_trial_page, (result, n), out)
            for n in range(1, n_pages(result) + 1)
        ]
    return jobs


def n_pages(result) -> int:
    """How many pages of trials :func:`plot_trials` draws."""
    per = PANELS[0] * PANELS[1]
    return -(-len(result.fits) // per)


def _figure(figsize, dpi):
    """A figure on an explicit Agg canvas (no pyplot; the caller's backend is left alone)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def _order(result):
    f = result.fits
    return sorted(
        range(len(f)),
        key=lambda i: (
            float(f["m_w"].iat[i]),
            float(f["K_p"].iat[i]),
            float(f["K_d"].iat[i]),
            str(f["repeat"].iat[i]),
            str(f["file"].iat[i]),
        ),
    )


def plot_trials(result, out_dir) -> list[Path]:
    """Pages of small panels: data (dots), the fitted window's model (line), t in s, y in mm."""
    return [plot_trial_page(result, n, out_dir) for n in range(1, n_pages(result) + 1)]


#: Page geometry [in]: figure size, margins (left, right, bottom, top) and gaps (w, h).
_PAGE = {"size": (11.0, 12.0), "margins": (0.6, 0.15, 0.5, 0.7), "gaps": (0.5, 0.5)}


def plot_trial_page(result, page: int, out_dir) -> Path:
    """Page ``page`` (from 1) of :func:`plot_trials`: ``trials_{page:02d}.png``."""
    out_dir = Path(out_dir)
    order = _order(result)
    per = PANELS[0] * PANELS[1]
    start = (page - 1) * per
    idx = order[start : start + per]
    if not idx:
        raise ValueError(f"page {page}: there are only {n_pages(result)} pages of trials")
    (w, h), (ml, mr, mb, mt), (gw, gh) = _PAGE["size"], _PAGE["margins"], _PAGE["gaps"]
    pw = (w - ml - mr - (PANELS[1] - 1) * gw) / PANELS[1]
    ph = (h - mb - mt - (PANELS[0] - 1) * gh) / PANELS[0]
    fig = _figure((w, h), 90)
    axes = fig.subplots(
        *PANELS,
        squeeze=False,
        gridspec_kw={
            "left": ml / w,
            "right": 1 - mr / w,
            "bottom": mb / h,
            "top": 1 - mt / h,
            "wspace": gw / pw,
            "hspace": gh / ph,
        },
    )
    for ax in axes.flat[len(idx) :]:
        ax.set_visible(False)
    for ax, i in zip(axes.flat, idx, strict=False):
        rec = result.trials[i]
        row = result.fits.iloc[i]
        title = f"m_w {row['m_w']:g} kg, K_p {row['K_p']:g}, K_d {row['K_d']:g}, #{row['repeat']}"
        ax.set_title(title, fontsize=7, y=1.0)  # y: no automatic placement (slow)
        ax.tick_params(labelsize=6)
        if rec.fit is None:
            ax.text(
                0.5,
                0.5,
                f"{row['status']}:\n{_wrap(row['reason'])}",
                fontsize=6,
                ha="center",
                va="center",
                transform=ax.transAxes,
                color="firebrick",
            )
            ax.set_xticks([])
            ax.set_yticks([])
            continue
        fit = rec.fit
        ok = np.isfinite(rec.y)
        t, y = rec.t[ok], rec.y[ok]
        lo, hi = fit.t_start - 0.15, fit.t_end + 0.1
        sel = (t >= lo) & (t <= hi)
        ax.plot(t[sel], (y[sel] - fit.offset) * 1e3, ".", ms=1.5, color="0.45")
        tt = np.linspace(fit.t_start, fit.t_end, 400)
        color = "tab:blue" if row["status"] == "ok" else "tab:orange"
        ax.plot(tt, (fit.predict(tt) - fit.offset) * 1e3, "-", lw=0.9, color=color)
        ax.axvline(fit.t_release, color="0.7", lw=0.6, ls=":")
        ax.text(
            0.98,
            0.04,
            f"k_g {fit.k_g:.0f} N/m\nd_g {fit.d_g:.1f} N s/m\nR² {fit.r2:.3f}",
            fontsize=6,
            ha="right",
            va="bottom",
            transform=ax.transAxes,
        )
    for ax in axes[-1]:
        ax.set_xlabel("t [s]", fontsize=7)
    for ax in axes[:, 0]:
        ax.set_ylabel("y - offset [mm]", fontsize=7)
    fig.suptitle(
        f"{result.manifest.name}: trials {start + 1}-{start + len(idx)} "
        "(dots: marker; line: fit; dotted: release)",
        fontsize=9,
        y=1 - 0.25 / h,
    )
    path = out_dir / f"trials_{page:02d}.png"
    fig.savefig(path, dpi=90, pil_kwargs={"compress_level": 1})
    return path


def _wrap(text: str, width: int = 38) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(str(text), width)[:5])


def plot_mapping(result, out_dir) -> Path:
    """``mapping.png``: k_g vs K_p and d_g vs K_d with the fitted lines and 95 % bands."""
    f = result.fits
    m = result.mapping
    w, h = 11.0, 4.6
    fig = _figure((w, h), 110)
    axes = fig.subplots(
        1, 2, gridspec_kw={"left": 0.75 / w, "right": 1 - 0.15 / w, "bottom": 0.55 / h,
                           "top": 1 - 0.35 / h, "wspace": 0.8 / 4.65},
    )  # fmt: skip
    weights = sorted({float(v) for v in f["m_w"]})
    markers = "os^Dv<>p"
    for ax, q, lm, unit in ((axes[0], "k_g", m.k_g, "N/m"), (axes[1], "d_g", m.d_g, "N s/m")):
        x_all = f[lm.vs].to_numpy(float)
        y_all = f[q].to_numpy(float)
        used = f[f"used_{q}"].to_numpy(bool)
        for j, w in enumerate(weights):
            s = used & (f["m_w"].to_numpy(float) == w)
            ax.plot(
                x_all[s],
                y_all[s],
                markers[j % len(markers)],
                ms=4,
                mfc="none",
                label=f"m_w = {w:g} kg",
            )
        out = ~used & np.isfinite(y_all)
        if out.any():
            ax.plot(
                x_all[out],
                y_all[out],
                "x",
                color="firebrick",
                ms=6,
                label=f"left out ({int(out.sum())})",
            )
        xs = np.linspace(*lm.x_range, 200)
        lo, hi = lm.band(xs)
        ax.fill_between(xs, lo, hi, color="tab:blue", alpha=0.25, label="95 % band of the line")
        ax.plot(
            xs,
            lm(xs),
            "-",
            color="tab:blue",
            label=f"{q} = {lm.slope:.4g} {lm.vs} + {lm.intercept:.4g}  (R² {lm.r2:.4f})",
        )
        ax.set_xlabel(f"{lm.vs} [{m.units.get(lm.vs, 'as programmed')}]")
        ax.set_ylabel(f"{q} [{unit}]")
        ax.set_title(
            f"{q} = f({lm.vs}): slope {lm.slope:.4g} "
            f"[{lm.slope_ci95[0]:.4g}, {lm.slope_ci95[1]:.4g}] (95 %)",
            fontsize=9,
            y=1.0,
        )
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper left")
    path = Path(out_dir) / "mapping.png"
    fig.savefig(path, dpi=110, pil_kwargs={"compress_level": 1})
    return path
