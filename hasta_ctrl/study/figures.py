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

matplotlib is imported inside the functions (``Agg`` backend).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = [
    "apex_maps",
    "best_leg_maps",
    "hopping_region_by_energy",
    "hopping_region_by_legs",
    "phase_portrait",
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
}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update(_FONT)
    return plt


def _panel_grid(plt, nrows: int, ncols: int, figsize):
    """A grid of map panels sharing their (k_g, d_g) axes."""
    return plt.subplots(
        nrows,
        ncols,
        figsize=figsize,
        squeeze=False,
        sharex=True,
        sharey=True,
        constrained_layout=True,
    )


def _edges(values) -> np.ndarray:
    v = np.asarray(values, float)
    if v.size == 1:
        return np.array([v[0] - 0.5, v[0] + 0.5])
    mid = (v[:-1] + v[1:]) / 2
    return np.concatenate([[v[0] - (mid[0] - v[0])], mid, [v[-1] + (v[-1] - mid[-1])]])


def _grid(sub, value: str, k_values, d_values) -> np.ndarray:
    """``sub`` pivoted to a (len(d_values), len(k_values)) array (rows d_g, columns k_g)."""
    wide = sub.pivot_table(index="d_g", columns="k_g", values=value, aggfunc="first")
    return wide.reindex(index=d_values, columns=k_values).to_numpy(float)


def _background(ax, k_values, d_values, label="failed (no steady hopping)"):
    from matplotlib.patches import Rectangle

    ke, de = _edges(k_values), _edges(d_values)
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
    ax.tick_params(axis="x", labelrotation=45)


def _leg_colour(legs, k) -> str:
    """Softest blue, stiffest red, a middle leg green (more legs: further colours)."""
    legs = list(legs)
    i = legs.index(k)
    if len(legs) == 2 and i == 1:
        return LEG_COLOURS[2]
    return LEG_COLOURS[i % len(LEG_COLOURS)]


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def _axes_values(frame):
    return (
        np.sort(np.unique(frame["k_l"].to_numpy(float))),
        np.sort(np.unique(frame["d_l"].to_numpy(float))),
        np.sort(np.unique(frame["E_in"].to_numpy(float))),
        np.sort(np.unique(frame["k_g"].to_numpy(float))),
        np.sort(np.unique(frame["d_g"].to_numpy(float))),
    )


# ---------------------------------------------------------------------------------------------
def apex_maps(frame, best, out_dir) -> list[Path]:
    """One figure per ``d_l``: rows ``E_in``, columns ``k_l``; apex [mm] heatmaps."""
    plt = _plt()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    legs, dls, Es, kgs, dgs = _axes_values(frame)
    ke, de = _edges(kgs), _edges(dgs)
    paths = []
    for d_l in dls:
        fig, axes = _panel_grid(
            plt, len(Es), len(legs), (3.6 * len(legs) + 1.2, 3.2 * len(Es) + 0.8)
        )
        for i, E in enumerate(Es):
            row = frame[(frame["d_l"] == d_l) & (frame["E_in"] == E)]
            okrow = row[row["status"] == "ok"]
            vmin = 1e3 * okrow["apex_m"].min() if len(okrow) else 0.0
            vmax = 1e3 * okrow["apex_m"].max() if len(okrow) else 1.0
            b = best[(best["d_l"] == d_l) & (best["E_in"] == E)]
            mesh = None
            for j, k in enumerate(legs):
                ax = axes[i, j]
                sub = row[row["k_l"] == k]
                z = 1e3 * np.where(sub["status"] == "ok", sub["apex_m"], np.nan)
                grid = _grid(sub.assign(z=z), "z", kgs, dgs)
                _background(ax, kgs, dgs)
                mesh = ax.pcolormesh(
                    ke, de, np.ma.masked_invalid(grid), cmap="viridis", vmin=vmin, vmax=vmax
                )
                tag = f"{k:g}"
                win = b[b["tied_k_l"].astype(str).map(lambda s, t=tag: t in s.split(";"))]
                ax.plot(win["k_g"], win["d_g"], "o", ms=2.6, color="white", mec="black", mew=0.5)
                n_fail = int((sub["status"] != "ok").sum())
                ax.set_title(
                    f"$k_l$ = {k:g} N/m, $E_{{in}}$ = {E:g} J\n"
                    f"{n_fail} of {len(sub)} profiles failed"
                )
                _label_axes(ax, left=j == 0, bottom=i == len(Es) - 1)
            cb = fig.colorbar(mesh, ax=axes[i, :].tolist(), shrink=0.9, pad=0.01)
            cb.set_label(f"steady apex [mm]\n($E_{{in}}$ = {E:g} J)")
        handles = [
            Patch(facecolor=_FAIL, edgecolor="#8a8a8a", hatch="///", label="failed (no lift-off)"),
            Line2D(
                [], [], ls="", marker="o", ms=5, color="white", mec="black",
                label="this leg is best (or tied within 1 mm)",
            ),
        ]  # fmt: skip
        fig.legend(handles=handles, loc="outside lower center", ncol=2, frameon=False)
        fig.suptitle(
            f"Steady-state apex height per leg over the ground profiles, leg damping "
            f"$d_l$ = {d_l:g} N s/m (colour scale shared within a row)"
        )
        paths.append(_save(fig, Path(out_dir) / f"apex_dl{d_l:g}.png"))
    return paths


def best_leg_maps(frame, best, out_dir) -> list[Path]:
    """One figure per ``d_l``: top row the best leg per profile (ties split the cell, all-fail
    hatched grey, a dot where only one leg hops), bottom row the margin over the runner-up."""
    plt = _plt()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Rectangle

    legs, dls, Es, kgs, dgs = _axes_values(frame)
    ke, de = _edges(kgs), _edges(dgs)
    margin_max = 1e3 * np.nanmax(best["margin_m"]) if best["margin_m"].notna().any() else 1.0
    paths = []
    for d_l in dls:
        fig, axes = _panel_grid(plt, 2, len(Es), (4.0 * len(Es) + 1.0, 8.0))
        mesh = None
        for j, E in enumerate(Es):
            b = best[(best["d_l"] == d_l) & (best["E_in"] == E)]
            ax = axes[0, j]
            _background(ax, kgs, dgs)
            for _, r in b.iterrows():
                tied = [float(x) for x in str(r["tied_k_l"]).split(";") if x]
                if not tied:
                    continue
                tied.sort()
                ix, iy = np.searchsorted(kgs, r["k_g"]), np.searchsorted(dgs, r["d_g"])
                x0, w = ke[ix], (ke[ix + 1] - ke[ix]) / len(tied)
                for n, k in enumerate(tied):
                    ax.add_patch(
                        Rectangle(
                            (x0 + n * w, de[iy]),
                            w,
                            de[iy + 1] - de[iy],
                            facecolor=_leg_colour(legs, k),
                            edgecolor="none",
                            zorder=1,
                        )
                    )
                ax.add_patch(
                    Rectangle(
                        (x0, de[iy]),
                        ke[ix + 1] - ke[ix],
                        de[iy + 1] - de[iy],
                        facecolor="none",
                        edgecolor="white",
                        lw=0.6,
                        zorder=1.5,
                    )
                )
                if int(r["n_ok"]) == 1:
                    ax.plot(r["k_g"], r["d_g"], "o", ms=3, color="black", zorder=2)
            n_tie = int((b["tied_k_l"].astype(str).str.count(";") > 0).sum())
            n_none = int((b["n_ok"] == 0).sum())
            ax.set_title(
                f"best leg, $E_{{in}}$ = {E:g} J\n{n_tie} ties, {n_none} profiles where all fail"
            )
            _label_axes(ax, left=j == 0, bottom=False)
            ax = axes[1, j]
            _background(ax, kgs, dgs, label="fewer than two legs hop")
            grid = 1e3 * _grid(b, "margin_m", kgs, dgs)
            mesh = ax.pcolormesh(
                ke, de, np.ma.masked_invalid(grid), cmap="magma_r", vmin=0, vmax=margin_max
            )
            bk = _grid(b, "best_k_l", kgs, dgs)
            for k in legs:
                mask = bk == k
                ax.plot(
                    np.broadcast_to(kgs, mask.shape)[mask],
                    np.broadcast_to(dgs[:, None], mask.shape)[mask],
                    "s",
                    ms=2.2,
                    color=_leg_colour(legs, k),
                    mec="white",
                    mew=0.3,
                )
            ax.set_title(f"margin of the best leg over the runner-up,\n$E_{{in}}$ = {E:g} J")
            _label_axes(ax, left=j == 0, bottom=True)
        cb = fig.colorbar(mesh, ax=axes[1, :].tolist(), shrink=0.9, pad=0.01)
        cb.ax.axhline(1.0, color="black", lw=1.5)
        cb.set_label("margin [mm] (below the black line, 1 mm: a tie)")
        handles = [
            Patch(facecolor=_leg_colour(legs, k), label=f"$k_l$ = {k:g} N/m") for k in legs
        ] + [
            Patch(facecolor=_FAIL, edgecolor="#8a8a8a", hatch="///", label="all legs fail"),
            Line2D([], [], ls="", marker="o", ms=4, color="black", label="only one leg hops"),
        ]
        fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), frameon=False)
        fig.suptitle(
            f"Best leg stiffness per ground profile, $d_l$ = {d_l:g} N s/m "
            "(split cells: tie within 1 mm; small squares: best leg)"
        )
        paths.append(_save(fig, Path(out_dir) / f"best_leg_dl{d_l:g}.png"))
    return paths


def hopping_region_by_energy(frame, out_dir) -> Path:
    """Rows ``d_l``, columns ``k_l``: the lowest ``E_in`` at which the leg keeps hopping."""
    plt = _plt()
    from matplotlib.colors import BoundaryNorm, ListedColormap

    legs, dls, Es, kgs, dgs = _axes_values(frame)
    ke, de = _edges(kgs), _edges(dgs)
    cmap = ListedColormap(plt.get_cmap("YlGnBu_r")(np.linspace(0.1, 0.8, len(Es))))
    norm = BoundaryNorm(np.arange(len(Es) + 1) - 0.5, len(Es))
    fig, axes = _panel_grid(plt, len(dls), len(legs), (3.6 * len(legs) + 1.2, 3.2 * len(dls) + 0.6))
    mesh = None
    for i, d_l in enumerate(dls):
        for j, k in enumerate(legs):
            sub = frame[(frame["d_l"] == d_l) & (frame["k_l"] == k)]
            first = np.full((len(dgs), len(kgs)), np.nan)
            for n, E in reversed(list(enumerate(Es))):
                s = sub[sub["E_in"] == E]
                okg = _grid(s.assign(z=(s["status"] == "ok").astype(float)), "z", kgs, dgs)
                first[okg == 1] = n
            ax = axes[i, j]
            _background(ax, kgs, dgs)
            mesh = ax.pcolormesh(ke, de, np.ma.masked_invalid(first), cmap=cmap, norm=norm)
            counts = [int(((sub["E_in"] == E) & (sub["status"] == "ok")).sum()) for E in Es]
            ax.set_title(
                f"$k_l$ = {k:g} N/m, $d_l$ = {d_l:g} N s/m\nhopping profiles: "
                + " / ".join(map(str, counts))
            )
            _label_axes(ax, left=j == 0, bottom=i == len(dls) - 1)
    cb = fig.colorbar(mesh, ax=axes.ravel().tolist(), shrink=0.6, ticks=range(len(Es)))
    cb.ax.set_yticklabels([f"{E:g} J" for E in Es])
    cb.set_label(
        "lowest $E_{in}$ at which the leg keeps hopping\n(grey hatched: fails at every $E_{in}$)"
    )
    fig.suptitle(
        "Successful-hopping region vs input energy (titles: hopping profiles at $E_{in}$ = "
        + " / ".join(f"{E:g}" for E in Es)
        + " J)"
    )
    return _save(fig, Path(out_dir) / "hopping_region_by_energy.png")


def _cell_edges(ax, mask, ke, de, colour, lw):
    """Draw the borders between cells where ``mask`` (rows d_g, columns k_g) changes."""
    segs = []
    ny, nx = mask.shape
    for iy in range(ny):
        for ix in range(nx - 1):
            if mask[iy, ix] != mask[iy, ix + 1]:
                segs.append([(ke[ix + 1], de[iy]), (ke[ix + 1], de[iy + 1])])
    for iy in range(ny - 1):
        for ix in range(nx):
            if mask[iy, ix] != mask[iy + 1, ix]:
                segs.append([(ke[ix], de[iy + 1]), (ke[ix + 1], de[iy + 1])])
    if segs:
        from matplotlib.collections import LineCollection

        ax.add_collection(LineCollection(segs, colors=colour, linewidths=lw, capstyle="round"))


def hopping_region_by_legs(frame, out_dir) -> Path:
    """Rows ``d_l``, columns ``E_in``: how many legs keep hopping on each ground profile."""
    plt = _plt()
    from matplotlib.colors import BoundaryNorm, ListedColormap

    legs, dls, Es, kgs, dgs = _axes_values(frame)
    ke, de = _edges(kgs), _edges(dgs)
    n = len(legs)
    colours = [_FAIL] + list(plt.get_cmap("YlOrBr")(np.linspace(0.08, 0.45, n)))
    cmap = ListedColormap(colours)
    norm = BoundaryNorm(np.arange(n + 2) - 0.5, n + 1)
    fig, axes = _panel_grid(plt, len(dls), len(Es), (3.6 * len(Es) + 1.2, 3.2 * len(dls) + 0.6))
    mesh = None
    for i, d_l in enumerate(dls):
        for j, E in enumerate(Es):
            sub = frame[(frame["d_l"] == d_l) & (frame["E_in"] == E)]
            cnt = (
                sub.assign(z=(sub["status"] == "ok").astype(float))
                .groupby(["k_g", "d_g"])["z"]
                .sum()
                .reset_index()
            )
            grid = _grid(cnt, "z", kgs, dgs)
            ax = axes[i, j]
            _background(ax, kgs, dgs)
            mesh = ax.pcolormesh(ke, de, np.ma.masked_equal(grid, 0), cmap=cmap, norm=norm)
            for n_leg, k in enumerate(legs):  # each leg's region edge, along cell borders
                s = sub[sub["k_l"] == k]
                okg = _grid(s.assign(z=(s["status"] == "ok").astype(float)), "z", kgs, dgs) == 1
                _cell_edges(ax, okg, ke, de, _leg_colour(legs, k), lw=4.2 - 3.0 * n_leg / n)
            ax.set_xlim(ke[0], ke[-1])
            ax.set_ylim(de[0], de[-1])
            ax.set_title(f"$E_{{in}}$ = {E:g} J, $d_l$ = {d_l:g} N s/m")
            _label_axes(ax, left=j == 0, bottom=i == len(dls) - 1)
    cb = fig.colorbar(mesh, ax=axes.ravel().tolist(), shrink=0.6, ticks=range(n + 1))
    cb.set_label("number of legs that keep hopping (0: grey hatched)")
    from matplotlib.lines import Line2D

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
    fig.legend(handles=handles, loc="outside lower center", ncol=n, frameon=False)
    fig.suptitle("Successful-hopping region: how many of the legs keep hopping")
    return _save(fig, Path(out_dir) / "hopping_region_legs.png")


def phase_portrait(traj, steady, out_dir, *, hop_frame=None) -> Path:
    """Body and toe phase portraits of the release heights in ``steady`` (rows in ``traj``'s
    ``run`` order), the last sampled hop emphasised, and the apex per hop."""
    plt = _plt()

    l = float(steady["l"].iloc[0]) if "l" in steady else 0.0975
    heights = steady["h0"].to_numpy(float)
    cmap = plt.get_cmap("plasma")
    colours = [cmap(x) for x in np.linspace(0.0, 0.85, len(heights))]
    fig, axes = plt.subplots(1, 3, figsize=(17, 5.4), constrained_layout=True)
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
    fig.suptitle(
        f"Phase portrait: $k_g$ = {r['k_g']:g} N/m, $k_l$ = {r['k_l']:g} N/m, "
        f"$d_g$ = {r['d_g']:g} N s/m, $d_l$ = {r['d_l']:g} N s/m, $E_{{in}}$ = {r['E_in']:g} J; "
        f"{len(heights)} release heights, {last} hops each"
    )
    return _save(fig, Path(out_dir) / "phase_portrait.png")


#: File names this module writes (an earlier run's extra files of these kinds are removed).
_OWN_FIGURES = ("apex_dl*.png", "best_leg_dl*.png", "hopping_region_*.png", "phase_portrait.png")


def make_all(frame, best, portrait_steady, portrait_traj, out_dir) -> list[Path]:
    """Every figure into ``out_dir``; returns their paths. Figures of these kinds left in
    ``out_dir`` by an earlier run (e.g. another grid's ``d_l`` values) are removed, so the folder
    shows this run only; other files are not touched."""
    out = Path(out_dir)
    paths = apex_maps(frame, best, out)
    paths += best_leg_maps(frame, best, out)
    paths.append(hopping_region_by_energy(frame, out))
    paths.append(hopping_region_by_legs(frame, out))
    if portrait_traj is not None and len(portrait_traj):
        paths.append(phase_portrait(portrait_traj, portrait_steady, out))
    written = {p.resolve() for p in paths}
    for pattern in _OWN_FIGURES:
        for stale in out.glob(pattern):
            if stale.resolve() not in written:
                stale.unlink()
    return paths
