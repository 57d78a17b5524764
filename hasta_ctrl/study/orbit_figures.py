"""Figures of the return-map results: which parameter matters most where, and the continuous
optimal leg over the ground profiles (PNG, matplotlib's ``Agg`` backend, imported lazily).

* :func:`dominant_parameter_maps`: per ``d_l``, rows ``E_in`` and columns ``k_l``; each ground
  profile ``(k_g, d_g)`` coloured by the parameter whose 1 % change moves the steady apex most
  (``|theta / 100 . d apex / d theta|``, exact sensitivities at the fixed point) among ``k_l,
  d_l, E_in, k_g, d_g``; runs without a steady hop hatched grey.
* :func:`effect_maps`: those five apex changes [mm per 1 %] of one ``(k_l, d_l, E_in)`` slice.
* :func:`optimal_leg_maps`: ``k_l*`` [N/m], the apex gained over the best hardware setting
  [mm] and the optimal apex [mm] over the ground profiles, per ``(d_l, E_in)``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["dominant_parameter_maps", "effect_maps", "optimal_leg_maps", "STUDY_PARAMETERS"]

#: The parameters compared in the maps (the study's five; the robot's own are fixed).
STUDY_PARAMETERS = ("k_l", "d_l", "E_in", "k_g", "d_g")
_COLOURS = ("#d1452f", "#8e44ad", "#e69f00", "#3a6fc4", "#2a9d55")
_LABELS = {
    "k_l": "$k_l$ (leg stiffness)",
    "d_l": "$d_l$ (leg damping)",
    "E_in": "$E_{in}$ (energy input)",
    "k_g": "$k_g$ (ground stiffness)",
    "d_g": "$d_g$ (ground damping)",
}
_FAIL = "#c8c8c8"


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _edges(values) -> np.ndarray:
    v = np.asarray(values, float)
    if v.size == 1:
        return np.array([v[0] - 0.5, v[0] + 0.5])
    mid = (v[:-1] + v[1:]) / 2
    return np.concatenate([[2 * v[0] - mid[0]], mid, [2 * v[-1] - mid[-1]]])


def _pivot(sub, value: str, k_values, d_values) -> np.ndarray:
    wide = sub.pivot_table(index="d_g", columns="k_g", values=value, aggfunc="first")
    return wide.reindex(index=d_values, columns=k_values).to_numpy(float)


def _failed_background(ax, ke, de):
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
        )
    )
    ax.set_xlim(ke[0], ke[-1])
    ax.set_ylim(de[0], de[-1])


def _save(fig, path: Path) -> Path:
    """Save atomically (a temporary file beside ``path``, renamed when complete)."""
    from hasta_ctrl.atomic import atomic_path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110, format="png")
    finally:
        _plt().close(fig)
    return path


def _effects(frame):
    """Apex change [m] per 1 % change of each study parameter, for the ``ok`` runs."""
    from hasta_ctrl.study.sensitivity import percent_effects

    return percent_effects(frame, STUDY_PARAMETERS).where(frame["status"] == "ok")


def dominant_parameter_maps(frame, out_dir) -> list[Path]:
    """One figure per ``d_l`` of a fixed-point sweep table with sensitivity columns (see the
    module docstring); returns the paths (``dominant_parameter_dl<d_l>.png``)."""
    plt = _plt()
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    el = _effects(frame)
    data = frame.assign(
        dominant=np.where(
            el.notna().all(axis=1), np.argmax(np.abs(el.fillna(0).to_numpy()), axis=1), np.nan
        )
    )
    k_l, d_l, E_in = (np.unique(frame[c]) for c in ("k_l", "d_l", "E_in"))
    k_g, d_g = np.unique(frame["k_g"]), np.unique(frame["d_g"])
    ke, de = _edges(k_g), _edges(d_g)
    cmap = ListedColormap(_COLOURS)
    paths = []
    for dl in d_l:
        fig, axes = plt.subplots(
            len(E_in),
            len(k_l),
            figsize=(3.2 * len(k_l) + 1.5, 2.8 * len(E_in) + 0.9),
            squeeze=False,
            sharex=True,
            sharey=True,
        )
        counts = np.zeros(len(STUDY_PARAMETERS), dtype=int)
        for r, e in enumerate(E_in):
            for c, k in enumerate(k_l):
                ax = axes[r, c]
                sub = data[(data["d_l"] == dl) & (data["E_in"] == e) & (data["k_l"] == k)]
                grid = _pivot(sub, "dominant", k_g, d_g)
                _failed_background(ax, ke, de)
                ax.pcolormesh(ke, de, np.ma.masked_invalid(grid), cmap=cmap, vmin=-0.5, vmax=4.5)
                counts += np.bincount(grid[np.isfinite(grid)].astype(int), minlength=5)
                ax.set_title(f"$k_l$ = {k:g} N/m, $E_{{in}}$ = {e:g} J", fontsize=9)
                if c == 0:
                    ax.set_ylabel("$d_g$ [N s/m]")
                if r == len(E_in) - 1:
                    ax.set_xlabel("$k_g$ [N/m]")
        handles = [
            Patch(color=_COLOURS[i], label=f"{_LABELS[p]}: {counts[i]} profiles")
            for i, p in enumerate(STUDY_PARAMETERS)
        ]
        handles.append(Patch(facecolor=_FAIL, hatch="///", label="no steady hop"))
        fig.legend(handles=handles, loc="lower center", ncol=3, fontsize=8, frameon=False)
        fig.suptitle(
            "Which parameter matters most: the one whose 1 % change moves the steady apex "
            f"most (exact sensitivities), $d_l$ = {dl:g} N s/m",
            fontsize=11,
        )
        fig.subplots_adjust(left=0.08, right=0.98, top=0.9, bottom=0.16, wspace=0.08, hspace=0.3)
        paths.append(_save(fig, Path(out_dir) / f"dominant_parameter_dl{dl:g}.png"))
    return paths


def effect_maps(frame, out_dir, *, k_l=None, d_l=None, E_in=None) -> Path:
    """The apex change [mm] per 1 % change of each study parameter over the ground profiles for
    one ``(k_l, d_l, E_in)`` (default: the middle value of each axis);
    ``apex_effects_<k_l>_<d_l>_<E_in>.png``."""
    plt = _plt()

    def middle(col, v):
        vals = np.unique(frame[col])
        return float(vals[len(vals) // 2]) if v is None else float(v)

    k, dl, e = middle("k_l", k_l), middle("d_l", d_l), middle("E_in", E_in)
    sub = frame[(frame["k_l"] == k) & (frame["d_l"] == dl) & (frame["E_in"] == e)]
    el = _effects(sub) * 1e3
    k_g, d_g = np.unique(frame["k_g"]), np.unique(frame["d_g"])
    ke, de = _edges(k_g), _edges(d_g)
    fig, axes = plt.subplots(1, 5, figsize=(17, 3.6), sharey=True, squeeze=False)
    for ax, p in zip(axes[0], STUDY_PARAMETERS, strict=True):
        grid = _pivot(sub.assign(el=el[p]), "el", k_g, d_g)
        lim = np.nanmax(np.abs(grid)) if np.isfinite(grid).any() else 1.0
        _failed_background(ax, ke, de)
        mesh = ax.pcolormesh(ke, de, np.ma.masked_invalid(grid), cmap="RdBu_r", vmin=-lim, vmax=lim)
        fig.colorbar(mesh, ax=ax, shrink=0.85)
        ax.set_title(_LABELS[p], fontsize=9)
        ax.set_xlabel("$k_g$ [N/m]")
    axes[0, 0].set_ylabel("$d_g$ [N s/m]")
    fig.suptitle(
        f"Steady apex change [mm] for a 1 % increase of each parameter, "
        f"$k_l$ = {k:g} N/m, $d_l$ = {dl:g} N s/m, $E_{{in}}$ = {e:g} J",
        fontsize=11,
    )
    fig.subplots_adjust(left=0.05, right=0.98, top=0.82, bottom=0.17, wspace=0.25)
    return _save(fig, Path(out_dir) / f"apex_effects_{k:g}_{dl:g}_{e:g}.png")


def optimal_leg_maps(table, out_dir) -> list[Path]:
    """One figure per ``(d_l, E_in)`` of an optimal-leg table
    (:meth:`hasta_ctrl.study.optimal_leg.OptimalLeg.to_frame`): ``k_l*``, the gain over the best
    hardware setting and the optimal apex; ``optimal_leg_dl<d_l>_E<E_in>.png``."""
    plt = _plt()
    k_g, d_g = np.unique(table["k_g"]), np.unique(table["d_g"])
    ke, de = _edges(k_g), _edges(d_g)
    paths = []
    for (dl, e), sub in table.groupby(["d_l", "E_in"]):
        fig, axes = plt.subplots(1, 3, figsize=(15, 4.2), sharey=True, squeeze=False)
        panels = (
            ("k_l_star", 1.0, "$k_l^*$ [N/m]", "viridis"),
            ("gain_m", 1e3, "apex gained over the best of the 3 settings [mm]", "magma"),
            ("apex_star_m", 1e3, "optimal steady apex [mm]", "cividis"),
        )
        for ax, (col, scale, title, cmap) in zip(axes[0], panels, strict=True):
            grid = _pivot(sub, col, k_g, d_g) * scale
            _failed_background(ax, ke, de)
            mesh = ax.pcolormesh(ke, de, np.ma.masked_invalid(grid), cmap=cmap)
            fig.colorbar(mesh, ax=ax, shrink=0.9)
            ax.set_title(title, fontsize=10)
            ax.set_xlabel("$k_g$ [N/m]")
        at_limit = sub["kind"].isin(["bound", "edge"]).astype(float)
        kinds = _pivot(sub.assign(b=at_limit), "b", k_g, d_g)
        kc, dc = np.meshgrid(k_g, d_g)
        mark = kinds == 1
        axes[0, 0].plot(kc[mark], dc[mark], "k.", ms=3, label="at a bound or hopping edge")
        if mark.any():
            axes[0, 0].legend(loc="upper right", fontsize=7)
        axes[0, 0].set_ylabel("$d_g$ [N s/m]")
        lo, hi = np.nanmin(sub["k_l_star"]), np.nanmax(sub["k_l_star"])
        fig.suptitle(
            f"Continuous optimal leg, $d_l$ = {dl:g} N s/m, $E_{{in}}$ = {e:g} J "
            f"($k_l^*$ from {lo:.0f} to {hi:.0f} N/m; grey: no stiffness in range hops)",
            fontsize=11,
        )
        fig.subplots_adjust(left=0.05, right=0.98, top=0.86, bottom=0.14, wspace=0.15)
        paths.append(_save(fig, Path(out_dir) / f"optimal_leg_dl{dl:g}_E{e:g}.png"))
    return paths
