"""PNG figures of the paper's Fig. 5 from the sweep and phase-portrait results.

* :func:`apex_maps`: per ``d_l``, the steady-state apex [mm] of every leg over the ground
  profiles ``(k_g, d_g)``, one row per ``E_in`` (heatmaps with one colour scale per row; failed
  runs hatched grey; a dot where the leg is the best or tied).
* :func:`best_leg_maps`: per ``d_l``, the best ``k_l`` per ground profile (ties within 1 mm split
  the cell), and the margin [mm] of the best leg over the runner-up.
* :func:`hopping_region_by_energy` / :func:`hopping_region_by_legs`: where the robot keeps
  hopping: the lowest ``E_in`` at which each leg hops, and how many legs hop at each ``E_in``.
* :func:`phase_portrait`: body and toe phase portraits of the six release heights, with the
  apex per hop.

:func:`figure_jobs` lists them as independent :class:`hasta_ctrl.figure_pool.FigureJob` s (one
per file) for drawing on every core; :func:`make_all` draws them one after the other.

Drawing is kept cheap: every panel is one image (a ``pcolormesh``; a tie splits its cell into
sub-columns of the same mesh), cell borders are one line collection, and the panels sit at fixed
positions (inches, :class:`_Layout`) so no layout engine measures text at save time.
matplotlib is imported inside the functions; figures are drawn on an explicit Agg canvas
(no pyplot, the caller's backend and rcParams are left alone).
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np

__all__ = [
    "apex_maps",
    "best_leg_maps",
    "hopping_region_by_energy",
    "hopping_region_by_legs",
    "phase_portrait",
    "figure_jobs",
    "remove_stale",
    "make_all",
    "LEG_COLOURS",
]

#: Colours of the legs, softest first (more legs cycle through the list).
LEG_COLOURS = ("#3a6fc4", "#2a9d55", "#d1452f", "#8e44ad", "#e69f00", "#555555")
_FAIL = "#c8c8c8"
_FONT = {
    "font.size": 11,
    "axes.titlesize": 11,
    "axes.labelsize": 11,
    "figure.titlesize": 13,
    "legend.fontsize": 10,
    "axes.titley": 1.0,  # fixed, not re-measured against the tick labels at every draw
}
_DPI = 110
#: PNG encoder options: fast zlib level (files about 10 % larger than the default level 6,
#: encoding several times faster).
PNG_OPTIONS = {"compress_level": 1}


def _mpl():
    """matplotlib (figures are drawn on an explicit Agg canvas; pyplot is never imported)."""
    import matplotlib

    return matplotlib


def _styled(func):
    """Run ``func`` with this module's font sizes (``_FONT``), restoring the caller's after."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with _mpl().rc_context(_FONT):
            return func(*args, **kwargs)

    return wrapper


class _Layout:
    """A grid of panels at fixed positions, all lengths in inches (no layout engine).

    ``top`` holds the figure title and the first row's panel titles, ``bottom`` the x tick
    labels, the x label and a legend; ``hgap`` the panel titles of the rows below; ``cbar``
    reserves a column right of the grid for colour bars (gap, width, room for their labels).
    """

    def __init__(
        self,
        nrows,
        ncols,
        *,
        panel=(3.1, 2.45),
        left=0.85,
        right=0.2,
        top=0.95,
        bottom=1.0,
        wgap=0.18,
        hgap=0.72,
        cbar=(0.15, 0.16, 1.05),
    ):
        self.nrows, self.ncols = nrows, ncols
        self.pw, self.ph = panel
        self.left, self.top, self.bottom = left, top, bottom
        self.wgap, self.hgap = wgap, hgap
        self.cbar = cbar
        self.grid_w = ncols * self.pw + (ncols - 1) * wgap
        self.grid_h = nrows * self.ph + (nrows - 1) * hgap
        self.W = left + self.grid_w + (sum(cbar) if cbar else 0.0) + right
        self.H = top + self.grid_h + bottom

    def figure(self, *, share=True):
        """A new Agg figure and its ``(nrows, ncols)`` axes (shared axes: outer tick labels)."""
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        fig = Figure(figsize=(self.W, self.H), dpi=_DPI)
        FigureCanvasAgg(fig)
        axes = fig.subplots(
            self.nrows,
            self.ncols,
            squeeze=False,
            sharex=share,
            sharey=share,
            gridspec_kw={
                "left": self.left / self.W,
                "right": (self.left + self.grid_w) / self.W,
                "bottom": self.bottom / self.H,
                "top": 1 - self.top / self.H,
                "wspace": self.wgap / self.pw,
                "hspace": self.hgap / self.ph,
            },
        )
        return fig, axes

    def cbar_axes(self, fig, row0, row1, shrink=1.0):
        """Colour-bar axes right of rows ``row0..row1`` (inclusive), ``shrink`` of their height."""
        gap, width, _ = self.cbar
        y_top = self.H - self.top - row0 * (self.ph + self.hgap)
        y_bot = self.H - self.top - (row1 + 1) * self.ph - row1 * self.hgap
        h = (y_top - y_bot) * shrink
        y = y_bot + (y_top - y_bot - h) / 2
        x = self.left + self.grid_w + gap
        return fig.add_axes((x / self.W, y / self.H, width / self.W, h / self.H))

    def title(self, fig, text):
        fig.suptitle(text, y=1 - 0.12 / self.H, va="top")

    def legend(self, fig, handles, ncol):
        fig.legend(
            handles=handles,
            loc="lower center",
            bbox_to_anchor=(0.5, 0.04 / self.H),
            ncol=ncol,
            frameon=False,
        )


def _edges(values) -> np.ndarray:
    v = np.asarray(values, float)
    if v.size == 1:
        return np.array([v[0] - 0.5, v[0] + 0.5])
    mid = (v[:-1] + v[1:]) / 2
    return np.concatenate([[v[0] - (mid[0] - v[0])], mid, [v[-1] + (v[-1] - mid[-1])]])


def _dense(df, keys, axes, value, fill=np.nan) -> np.ndarray:
    """``df[value]`` on the full grid ``axes`` (one sorted array per key): an array of shape
    ``[len(a) for a in axes]``; cells without a row hold ``fill``; a repeated key keeps its
    first row."""
    shape = tuple(len(a) for a in axes)
    out = np.full(shape, fill, dtype=float)
    idx = []
    for key, ax in zip(keys, axes, strict=True):
        col = df[key].to_numpy(float)
        i = np.searchsorted(ax, col)
        idx.append(np.clip(i, 0, len(ax) - 1))
    vals = np.asarray(df[value], dtype=float)
    flat = np.ravel_multi_index(tuple(idx), shape)[::-1]  # reversed: the first row wins
    out.reshape(-1)[flat] = vals[::-1]
    return out


def _background(ax, ke, de, label="failed (no steady hopping)"):
    """The hatched grey of 'no result' behind a panel's image; also fixes the panel limits."""
    from matplotlib.patches import Rectangle

    ax.add_patch(
        Rectangle(
            (ke[0], de[0]),
            ke[-1] - ke[0],
            de[-1] - de[0],
            facecolor=_FAIL,
            edgecolor="#8a8a8a",
            hatch="///",
            lw=0,
            zorder=0,
            label=label,
        )
    )
    ax.set_xlim(ke[0], ke[-1])
    ax.set_ylim(de[0], de[-1])


def _label_axes(ax, left=True, bottom=True):
    if bottom:
        ax.set_xlabel("ground stiffness $k_g$ [N/m]")
    if left:
        ax.set_ylabel("ground damping $d_g$ [N s/m]")


def _leg_colour(legs, k) -> str:
    """Softest blue, stiffest red, a middle leg green (more legs: further colours)."""
    legs = list(legs)
    i = legs.index(k)
    if len(legs) == 2 and i == 1:
        return LEG_COLOURS[2]
    return LEG_COLOURS[i % len(LEG_COLOURS)]


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=_DPI, pil_kwargs=PNG_OPTIONS)
    return path


def _axes_values(frame):
    return (
        np.sort(np.unique(frame["k_l"].to_numpy(float))),
        np.sort(np.unique(frame["d_l"].to_numpy(float))),
        np.sort(np.unique(frame["E_in"].to_numpy(float))),
        np.sort(np.unique(frame["k_g"].to_numpy(float))),
        np.sort(np.unique(frame["d_g"].to_numpy(float))),
    )


def _cubes(frame):
    """Axis values and the sweep as dense arrays indexed ``[k_l, d_l, E_in, d_g, k_g]``:
    apex [mm] (NaN unless ``ok``) and ``ok`` (1.0 ok, 0.0 failed, NaN no run)."""
    legs, dls, Es, kgs, dgs = ax = _axes_values(frame)
    keys = ("k_l", "d_l", "E_in", "d_g", "k_g")
    axes = (legs, dls, Es, dgs, kgs)
    ok = (frame["status"] == "ok").to_numpy()
    f = frame.assign(_ok=ok.astype(float), _apex=np.where(ok, 1e3 * frame["apex_m"], np.nan))
    return ax, _dense(f, keys, axes, "_apex"), _dense(f, keys, axes, "_ok")


def _tied_sets(best):
    """``tied_k_l`` of each best-leg row as a sorted list of floats (empty: every leg failed)."""
    return [sorted(float(x) for x in str(s).split(";") if x) for s in best["tied_k_l"]]


# ---------------------------------------------------------------------------------------------
@_styled
def apex_maps(frame, best, out_dir, d_ls=None) -> list[Path]:
    """One figure per ``d_l`` (all, or those in ``d_ls``): rows ``E_in``, columns ``k_l``;
    apex [mm] heatmaps."""
    _mpl()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    (legs, dls, Es, kgs, dgs), apex, okc = _cubes(frame)
    ke, de = _edges(kgs), _edges(dgs)
    bkeys, baxes = ("d_l", "E_in", "d_g", "k_g"), (dls, Es, dgs, kgs)
    tied = _tied_sets(best)
    won = [  # [leg][d_l, E_in, d_g, k_g]: the leg is the best or tied
        _dense(best.assign(_w=[float(k in t) for t in tied]), bkeys, baxes, "_w", fill=0.0) == 1
        for k in legs
    ]
    paths = []
    for d_l in dls if d_ls is None else d_ls:
        i_dl = int(np.searchsorted(dls, d_l))
        lay = _Layout(len(Es), len(legs))
        fig, axes = lay.figure()
        for i, E in enumerate(Es):
            row = apex[:, i_dl, i]
            vmin = float(np.nanmin(row)) if np.isfinite(row).any() else 0.0
            vmax = float(np.nanmax(row)) if np.isfinite(row).any() else 1.0
            mesh = None
            for j, k in enumerate(legs):
                ax = axes[i, j]
                _background(ax, ke, de)
                grid = apex[j, i_dl, i]
                mesh = ax.pcolormesh(
                    ke, de, np.ma.masked_invalid(grid), cmap="viridis", vmin=vmin, vmax=vmax
                )
                iy, ix = np.nonzero(won[j][i_dl, i])
                ax.plot(kgs[ix], dgs[iy], "o", ms=2.6, color="white", mec="black", mew=0.5)
                n_run = int(np.isfinite(okc[j, i_dl, i]).sum())
                n_fail = int((okc[j, i_dl, i] == 0).sum())
                ax.set_title(
                    f"$k_l$ = {k:g} N/m, $E_{{in}}$ = {E:g} J\n{n_fail} of {n_run} profiles failed"
                )
                _label_axes(ax, left=j == 0, bottom=i == len(Es) - 1)
            cb = fig.colorbar(mesh, cax=lay.cbar_axes(fig, i, i, shrink=0.9))
            cb.set_label(f"steady apex [mm]\n($E_{{in}}$ = {E:g} J)")
        handles = [
            Patch(facecolor=_FAIL, edgecolor="#8a8a8a", hatch="///", label="failed (no lift-off)"),
            Line2D(
                [], [], ls="", marker="o", ms=5, color="white", mec="black",
                label="this leg is best (or tied within 1 mm)",
            ),
        ]  # fmt: skip
        lay.legend(fig, handles, ncol=2)
        lay.title(
            fig,
            f"Steady-state apex height per leg over the ground profiles, leg damping "
            f"$d_l$ = {d_l:g} N s/m (colour scale shared within a row)",
        )
        paths.append(_save(fig, Path(out_dir) / f"apex_dl{d_l:g}.png"))
    return paths


def _split_cells(tied_grid, legs, ke):
    """The best-leg image: each cell split into equal sub-columns, one per tied leg (softest
    left). Returns the refined x edges and the leg index per sub-cell (-1: no leg hops)."""
    n_sub = math.lcm(*range(1, max(2, max((len(t) for t in tied_grid.flat), default=1)) + 1))
    ny, nx = tied_grid.shape
    idx = np.full((ny, nx * n_sub), -1, dtype=int)
    where = {float(k): n for n, k in enumerate(legs)}
    for (iy, ix), t in np.ndenumerate(tied_grid):
        for n, k in enumerate(t):
            a, b = ix * n_sub + n * n_sub // len(t), ix * n_sub + (n + 1) * n_sub // len(t)
            idx[iy, a:b] = where[k]
    frac = np.arange(n_sub) / n_sub
    xe = np.concatenate([(ke[:-1, None] + np.diff(ke)[:, None] * frac).ravel(), ke[-1:]])
    return xe, idx


def _cell_boxes(mask, ke, de):
    """Segments outlining every cell where ``mask`` (rows d_g, columns k_g) is True."""
    iy, ix = np.nonzero(mask)
    x0, x1, y0, y1 = ke[ix], ke[ix + 1], de[iy], de[iy + 1]
    corners = [(x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0)]
    segs = [np.stack([np.stack(corners[n], -1), np.stack(corners[n + 1], -1)], 1) for n in range(4)]
    return np.concatenate(segs) if len(ix) else np.empty((0, 2, 2))


@_styled
def best_leg_maps(frame, best, out_dir, d_ls=None) -> list[Path]:
    """One figure per ``d_l`` (all, or those in ``d_ls``): top row the best leg per profile (ties
    split the cell, all-fail hatched grey, a dot where only one leg hops), bottom row the margin
    over the runner-up (one colour scale for every ``d_l``)."""
    _mpl()
    from matplotlib.collections import LineCollection
    from matplotlib.colors import BoundaryNorm, ListedColormap
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    legs, dls, Es, kgs, dgs = _axes_values(frame)
    ke, de = _edges(kgs), _edges(dgs)
    margin_max = 1e3 * np.nanmax(best["margin_m"]) if best["margin_m"].notna().any() else 1.0
    bkeys, baxes = ("d_l", "E_in", "d_g", "k_g"), (dls, Es, dgs, kgs)
    margin = 1e3 * _dense(best, bkeys, baxes, "margin_m")
    n_ok = _dense(best, bkeys, baxes, "n_ok")  # NaN: no such profile
    best_k = _dense(best, bkeys, baxes, "best_k_l")
    tied = np.empty(margin.shape, dtype=object)  # sorted tied legs per cell; [] all fail
    tied.fill([])
    cells = [np.searchsorted(a, best[k].to_numpy(float)) for k, a in zip(bkeys, baxes, strict=True)]
    where = zip(*cells, strict=True)
    for ii, t in reversed(list(zip(where, _tied_sets(best), strict=True))):
        tied[ii] = t
    leg_cmap = ListedColormap([_leg_colour(legs, k) for k in legs])
    leg_norm = BoundaryNorm(np.arange(len(legs) + 1) - 0.5, len(legs))
    paths = []
    for d_l in dls if d_ls is None else d_ls:
        i_dl = int(np.searchsorted(dls, d_l))
        lay = _Layout(2, len(Es), panel=(3.7, 2.75), hgap=0.8, wgap=0.4)
        fig, axes = lay.figure()
        mesh = None
        for j, E in enumerate(Es):
            t_grid = tied[i_dl, j]
            ax = axes[0, j]
            _background(ax, ke, de)
            xe, idx = _split_cells(t_grid, legs, ke)
            ax.pcolormesh(xe, de, np.ma.masked_less(idx, 0), cmap=leg_cmap, norm=leg_norm)
            has = np.vectorize(len, otypes=[int])(t_grid) > 0
            ax.add_collection(
                LineCollection(_cell_boxes(has, ke, de), colors="white", linewidths=0.6)
            )
            iy, ix = np.nonzero(n_ok[i_dl, j] == 1)
            ax.plot(kgs[ix], dgs[iy], "o", ms=3, color="black", zorder=2)
            n_tie = int((np.vectorize(len, otypes=[int])(t_grid) > 1).sum())
            n_none = int((n_ok[i_dl, j] == 0).sum())
            ax.set_title(
                f"best leg, $E_{{in}}$ = {E:g} J\n{n_tie} ties, {n_none} profiles where all fail"
            )
            _label_axes(ax, left=j == 0, bottom=False)
            ax = axes[1, j]
            _background(ax, ke, de, label="fewer than two legs hop")
            mesh = ax.pcolormesh(
                ke,
                de,
                np.ma.masked_invalid(margin[i_dl, j]),
                cmap="magma_r",
                vmin=0,
                vmax=margin_max,
            )
            bk = best_k[i_dl, j]
            for k in legs:
                iy, ix = np.nonzero(bk == k)
                ax.plot(
                    kgs[ix], dgs[iy], "s", ms=2.2, color=_leg_colour(legs, k), mec="white", mew=0.3
                )
            ax.set_title(f"margin of the best leg over the runner-up,\n$E_{{in}}$ = {E:g} J")
            _label_axes(ax, left=j == 0, bottom=True)
        cb = fig.colorbar(mesh, cax=lay.cbar_axes(fig, 1, 1, shrink=0.9))
        cb.ax.axhline(1.0, color="black", lw=1.5)
        cb.set_label("margin [mm]\n(below the black line, 1 mm: a tie)")
        handles = [
            Patch(facecolor=_leg_colour(legs, k), label=f"$k_l$ = {k:g} N/m") for k in legs
        ] + [
            Patch(facecolor=_FAIL, edgecolor="#8a8a8a", hatch="///", label="all legs fail"),
            Line2D([], [], ls="", marker="o", ms=4, color="black", label="only one leg hops"),
        ]
        lay.legend(fig, handles, ncol=len(handles))
        lay.title(
            fig,
            f"Best leg stiffness per ground profile, $d_l$ = {d_l:g} N s/m "
            "(split cells: tie within 1 mm; small squares: best leg)",
        )
        paths.append(_save(fig, Path(out_dir) / f"best_leg_dl{d_l:g}.png"))
    return paths


@_styled
def hopping_region_by_energy(frame, out_dir) -> Path:
    """Rows ``d_l``, columns ``k_l``: the lowest ``E_in`` at which the leg keeps hopping."""
    mpl = _mpl()
    from matplotlib.colors import BoundaryNorm, ListedColormap

    (legs, dls, Es, kgs, dgs), _, okc = _cubes(frame)
    ke, de = _edges(kgs), _edges(dgs)
    cmap = ListedColormap(mpl.colormaps["YlGnBu_r"](np.linspace(0.1, 0.8, len(Es))))
    norm = BoundaryNorm(np.arange(len(Es) + 1) - 0.5, len(Es))
    lay = _Layout(len(dls), len(legs), bottom=0.75)
    fig, axes = lay.figure()
    mesh = None
    for i, d_l in enumerate(dls):
        for j, k in enumerate(legs):
            first = np.full((len(dgs), len(kgs)), np.nan)
            for n in reversed(range(len(Es))):
                first[okc[j, i, n] == 1] = n
            ax = axes[i, j]
            _background(ax, ke, de)
            mesh = ax.pcolormesh(ke, de, np.ma.masked_invalid(first), cmap=cmap, norm=norm)
            counts = [int((okc[j, i, n] == 1).sum()) for n in range(len(Es))]
            ax.set_title(
                f"$k_l$ = {k:g} N/m, $d_l$ = {d_l:g} N s/m\nhopping profiles: "
                + " / ".join(map(str, counts))
            )
            _label_axes(ax, left=j == 0, bottom=i == len(dls) - 1)
    cax = lay.cbar_axes(fig, 0, len(dls) - 1, shrink=0.6)
    cb = fig.colorbar(mesh, cax=cax, ticks=range(len(Es)))
    cb.ax.set_yticklabels([f"{E:g} J" for E in Es])
    cb.set_label(
        "lowest $E_{in}$ at which the leg keeps hopping\n(grey hatched: fails at every $E_{in}$)"
    )
    lay.title(
        fig,
        "Successful-hopping region vs input energy (titles: hopping profiles at $E_{in}$ = "
        + " / ".join(f"{E:g}" for E in Es)
        + " J)",
    )
    return _save(fig, Path(out_dir) / "hopping_region_by_energy.png")


def _cell_edges(mask, ke, de):
    """Segments of the borders between cells where ``mask`` (rows d_g, columns k_g) changes."""
    iy, ix = np.nonzero(mask[:, :-1] != mask[:, 1:])
    vert = np.stack([np.stack([ke[ix + 1], de[iy]], -1), np.stack([ke[ix + 1], de[iy + 1]], -1)], 1)
    iy, ix = np.nonzero(mask[:-1, :] != mask[1:, :])
    horiz = np.stack(
        [np.stack([ke[ix], de[iy + 1]], -1), np.stack([ke[ix + 1], de[iy + 1]], -1)], 1
    )
    return np.concatenate([vert, horiz])


@_styled
def hopping_region_by_legs(frame, out_dir) -> Path:
    """Rows ``d_l``, columns ``E_in``: how many legs keep hopping on each ground profile."""
    mpl = _mpl()
    from matplotlib.collections import LineCollection
    from matplotlib.colors import BoundaryNorm, ListedColormap
    from matplotlib.lines import Line2D

    (legs, dls, Es, kgs, dgs), _, okc = _cubes(frame)
    ke, de = _edges(kgs), _edges(dgs)
    n = len(legs)
    colours = [_FAIL] + list(mpl.colormaps["YlOrBr"](np.linspace(0.08, 0.45, n)))
    cmap = ListedColormap(colours)
    norm = BoundaryNorm(np.arange(n + 2) - 0.5, n + 1)
    lay = _Layout(len(dls), len(Es), hgap=0.5, top=0.85)
    fig, axes = lay.figure()
    mesh = None
    for i, d_l in enumerate(dls):
        for j, E in enumerate(Es):
            ok = okc[:, i, j] == 1  # [leg, d_g, k_g]
            grid = np.where(np.isfinite(okc[:, i, j]).any(axis=0), ok.sum(axis=0), np.nan)
            ax = axes[i, j]
            _background(ax, ke, de)
            mesh = ax.pcolormesh(ke, de, np.ma.masked_equal(grid, 0), cmap=cmap, norm=norm)
            for n_leg, k in enumerate(legs):  # each leg's region edge, along cell borders
                ax.add_collection(
                    LineCollection(
                        _cell_edges(ok[n_leg], ke, de),
                        colors=_leg_colour(legs, k),
                        linewidths=4.2 - 3.0 * n_leg / n,
                        capstyle="round",
                    )
                )
            ax.set_title(f"$E_{{in}}$ = {E:g} J, $d_l$ = {d_l:g} N s/m")
            _label_axes(ax, left=j == 0, bottom=i == len(dls) - 1)
    cax = lay.cbar_axes(fig, 0, len(dls) - 1, shrink=0.6)
    cb = fig.colorbar(mesh, cax=cax, ticks=range(n + 1))
    cb.set_label("number of legs that keep hopping\n(0: grey hatched)")
    handles = [
        Line2D(
            [],
            [],
            color=_leg_colour(legs, k),
            lw=2.5,
            label=f"edge of the $k_l$ = {k:g} N/m region",
        )
        for k in legs
    ]
    lay.legend(fig, handles, ncol=n)
    lay.title(fig, "Successful-hopping region: how many of the legs keep hopping")
    return _save(fig, Path(out_dir) / "hopping_region_legs.png")


@_styled
def phase_portrait(traj, steady, out_dir, *, hop_frame=None) -> Path:
    """Body and toe phase portraits of the release heights in ``steady`` (rows in ``traj``'s
    ``run`` order), the last sampled hop emphasised, and the apex per hop."""
    mpl = _mpl()

    l = float(steady["l"].iloc[0]) if "l" in steady else 0.0975
    heights = steady["h0"].to_numpy(float)
    cmap = mpl.colormaps["plasma"]
    colours = [cmap(x) for x in np.linspace(0.0, 0.85, len(heights))]
    lay = _Layout(
        1, 3, panel=(4.75, 4.1), left=0.8, wgap=0.85, top=0.75, bottom=0.65, right=0.15, cbar=None
    )
    fig, axes = lay.figure(share=False)
    axes = axes[0]
    last = int(traj["hop"].max()) if len(traj) else 0
    for run, (h, c) in enumerate(zip(heights, colours, strict=True)):
        t = traj[traj["run"] == run]
        lab = f"$h_0$ = {1e3 * h:g} mm"
        axes[0].plot(1e3 * (t["x_b"] - l), t["v_b"], color=c, lw=0.7, alpha=0.8, label=lab)
        axes[1].plot(1e3 * t["x_t"], t["v_t"], color=c, lw=0.7, alpha=0.8, label=lab)
        ap = t[t["mode"] == 0].groupby("hop")["x_b"].max() - l  # sampled apex of each flight
        axes[2].plot(ap.index, 1e3 * ap.to_numpy(), "o-", color=c, ms=3.5, lw=1, label=lab)
    fin = traj[traj["hop"] == last]
    for run in np.unique(fin["run"]):
        t = fin[fin["run"] == run]
        axes[0].plot(1e3 * (t["x_b"] - l), t["v_b"], color="black", lw=2.4, zorder=5)
        axes[1].plot(1e3 * t["x_t"], t["v_t"], color="black", lw=2.4, zorder=5)
    axes[0].plot([], [], color="black", lw=2.4, label=f"hop {last} (all heights)")
    axes[1].plot([], [], color="black", lw=2.4, label=f"hop {last} (all heights)")
    apex = 1e3 * float(np.nanmean(steady["apex_m"]))
    axes[2].axhline(apex, color="black", ls="--", lw=1.2, label=f"steady apex {apex:.3f} mm")
    axes[0].set_xlabel("body height above rest, $x_b - l$ [mm]")
    axes[0].set_ylabel("body velocity $v_b$ [m/s]")
    axes[0].set_title("body phase portrait")
    axes[1].set_xlabel("toe height $x_t$ [mm] (ground surface at 0)")
    axes[1].set_ylabel("toe velocity $v_t$ [m/s]")
    axes[1].set_title("toe phase portrait")
    axes[2].set_xlabel("hop number (0: release flight)")
    axes[2].set_ylabel("apex height $x_b - l$ [mm]")
    axes[2].set_title("apex of each flight")
    axes[0].legend(loc="upper right", fontsize=9)
    axes[2].legend(loc="upper right", fontsize=9)
    for ax in axes:
        ax.grid(alpha=0.3)
    r = steady.iloc[0]
    lay.title(
        fig,
        f"Phase portrait: $k_g$ = {r['k_g']:g} N/m, $k_l$ = {r['k_l']:g} N/m, "
        f"$d_g$ = {r['d_g']:g} N s/m, $d_l$ = {r['d_l']:g} N s/m, $E_{{in}}$ = {r['E_in']:g} J; "
        f"{len(heights)} release heights, {last} hops each",
    )
    return _save(fig, Path(out_dir) / "phase_portrait.png")


#: File names this module writes (an earlier run's extra files of these kinds are removed).
_OWN_FIGURES = ("apex_dl*.png", "best_leg_dl*.png", "hopping_region_*.png", "phase_portrait.png")


def figure_jobs(frame, best, portrait_steady, portrait_traj, out_dir) -> list:
    """Every figure of the study as independent jobs (stage ``"figures"``), one per file; the
    phase portrait only with its runs."""
    from hasta_ctrl.figure_pool import FigureJob

    out = Path(out_dir)
    dls = np.sort(np.unique(frame["d_l"].to_numpy(float)))
    jobs = [
        FigureJob("figures", f"apex_dl{d:g}", apex_maps, (frame, best), out, {"d_ls": [d]})
        for d in dls
    ]
    jobs += [
        FigureJob("figures", f"best_leg_dl{d:g}", best_leg_maps, (frame, best), out, {"d_ls": [d]})
        for d in dls
    ]
    jobs.append(
        FigureJob("figures", "hopping_region_by_energy", hopping_region_by_energy, (frame,), out)
    )
    jobs.append(FigureJob("figures", "hopping_region_legs", hopping_region_by_legs, (frame,), out))
    if portrait_traj is not None and len(portrait_traj):
        jobs.append(
            FigureJob(
                "figures", "phase_portrait", phase_portrait, (portrait_traj, portrait_steady), out
            )
        )
    return jobs


def remove_stale(out_dir, written) -> None:
    """Remove figures of this module's kinds in ``out_dir`` that are not in ``written`` (e.g. an
    earlier run's other ``d_l`` values), so the folder shows one run; other files stay."""
    out = Path(out_dir)
    keep = {Path(p).resolve() for p in written}
    for pattern in _OWN_FIGURES:
        for stale in out.glob(pattern):
            if stale.resolve() not in keep:
                stale.unlink()


def make_all(frame, best, portrait_steady, portrait_traj, out_dir) -> list[Path]:
    """Every figure into ``out_dir``, one after the other in this process; returns their paths.
    Figures of these kinds left in ``out_dir`` by an earlier run are removed
    (:func:`remove_stale`)."""
    from hasta_ctrl.figure_pool import run_job

    Path(out_dir).mkdir(parents=True, exist_ok=True)
    paths = []
    for job in figure_jobs(frame, best, portrait_steady, portrait_traj, out_dir):
        paths += run_job(job).paths
    remove_stale(out_dir, paths)
    return paths
