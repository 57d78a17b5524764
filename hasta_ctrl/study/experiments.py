"""The paper's hardware experiments predicted with the robot physics (``hasta reproduce``'s
"experiments" section).

The hardware grid (``data/table1.toml``, ``[experiment]``): legs ``k_l`` 3351, 4279, 5341 N/m;
grounds ``k_g`` 2401.7, 3410.8, 4420 N/m x ``d_g`` 17.1, 35.2, 53.3, 71.4 N s/m; ``E_in`` 0.97 J.
Each run is simulated with the robot physics (``SimOptions(physics="robot")``, definitions in
``docs/model.md``) to its steady state; the best leg per ground follows the paper's 1 mm tie rule
(:func:`hasta_ctrl.study.sweep.best_leg_table`).

Parameters the paper does not give for its experiments, and what is used:

* the leg damping ``d_l``: the paper could not measure it; the main setting uses Table I's 35
  N s/m, the sensitivity study the paper's own range 30, 35, 40;
* the plate mass ``m_p``: the emulator's plate is a body (the paper sees it vibrate as it
  returns to rest) of unstated mass; main setting massless, sensitivity 0.25, 0.5, 1 kg;
* the release height ``h0``: Table I's 0.05 m (the paper releases by hand; the steady state does
  not depend on it when it is unique).

The paper's experimental statements, and the rules that judge them (fixed before the results
were seen, not tuned; a leg "hops" on a ground when its run is ``ok``):

* E1 "the 5341 N/m leg fails at (2401.7, 71.4)": its run there is not ``ok``;
* E2 "every other leg hops on every ground": the other 35 runs are ``ok``;
* E3 "stiffer legs do better on hard, lightly damped ground": over the grounds with
  ``k_g`` above and ``d_g`` below the grid's medians (the claims' quadrants) where at least two
  legs hop, the stiff leg is best or tied (within 1 mm) in more than half;
* E4 "softer legs do better on soft, damped ground": over the grounds with ``k_g`` below and
  ``d_g`` above the medians where at least two legs hop, a leg softer than the stiffest is best
  or tied in more than half;
* E5 "the stiff leg performs relatively well in most scenarios": it is best or tied on more
  than half of the grounds where at least two legs hop;
* A1, A2, the two anomalies (the paper expected the soft leg to win at (2401.7, 35.2) and the
  medium leg at (3410.8, 71.4); it did not): "predicted" when the expected leg is not best or
  tied there, "not predicted" when it is the only best leg, "tie" when it is tied within 1 mm.

Outputs (into ``<out>/experiments/``): ``runs.csv`` (every setting's runs), ``best_leg.csv``,
``fig4_robot_physics.png`` (the paper's Fig. 4 style: ground grid, apexes in mm, best leg
coloured, ties split; beside it the paper physics on the same grid) and ``sensitivity.png``
(best leg per ground for every ``d_l`` x ``m_p``). Figures have fixed layouts.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = [
    "Statement",
    "ExperimentsReport",
    "experiment_grid",
    "run_experiments",
    "markdown_section",
    "SENSITIVITY_D_L",
    "SENSITIVITY_M_P",
    "MAIN_D_L",
]

#: The leg damping of the main setting [N s/m] and the sensitivity values (the paper's range).
MAIN_D_L = 35.0
SENSITIVITY_D_L = (30.0, 35.0, 40.0)
#: Plate masses of the sensitivity study [kg] (0: massless, the main setting).
SENSITIVITY_M_P = (0.0, 0.25, 0.5, 1.0)
#: The ground where the paper's stiff leg could not hop, and the two anomalies' grounds.
FAIL_GROUND = (2401.7, 71.4)
ANOMALY_SOFT = (2401.7, 35.2)
ANOMALY_MEDIUM = (3410.8, 71.4)

STATEMENT_TEXTS = {
    "E1": "The 5341 N/m leg cannot hop at (2401.7 N/m, 71.4 N s/m).",
    "E2": "Every other leg hops on every ground (35 runs).",
    "E3": "Stiffer legs do better on hard, lightly damped ground.",
    "E4": "Softer legs do better on soft, damped ground.",
    "E5": "The stiff leg performs relatively well in most scenarios.",
    "A1": "Anomaly: the soft leg did not win at (2401.7, 35.2), though expected to.",
    "A2": "Anomaly: the medium leg did not win at (3410.8, 71.4), though expected to.",
}


@dataclass(frozen=True)
class Statement:
    """One experimental statement judged in one setting: ``verdict`` is ``holds`` / ``does not
    hold`` (E1-E5) or ``predicted`` / ``not predicted`` / ``tie`` (A1, A2)."""

    key: str
    text: str
    verdict: str
    evidence: str


@dataclass
class ExperimentsReport:
    """What :func:`run_experiments` computed and wrote."""

    frame: object  # every setting's runs (pandas)
    best: object  # best leg per ground and setting (pandas)
    statements: list  # the main setting's Statements
    sensitivity: dict  # statement key -> {setting label: verdict}
    settings: list  # setting labels, main first
    files: dict = field(default_factory=dict)
    seconds: float = float("nan")


def experiment_grid() -> dict:
    """The hardware grid of ``data/table1.toml`` (``[experiment]``) with the main ``d_l``."""
    from hasta_ctrl.params import table1

    e = table1()["experiment"]
    return {
        "k_l": np.asarray(e["k_l"], float),
        "d_l": np.array([MAIN_D_L]),
        "E_in": np.array([float(e["E_in"])]),
        "k_g": np.asarray(e["k_g"], float),
        "d_g": np.asarray(e["d_g"], float),
    }


def _label(physics: str, d_l: float, m_p: float) -> str:
    if physics == "paper":
        return f"paper physics, d_l {d_l:g}"
    return f"robot, d_l {d_l:g}, m_p {m_p:g} kg"


def _settings():
    """(physics, d_l, m_p) of every setting, the main one first, the paper physics last."""
    settings = [("robot", MAIN_D_L, 0.0)]
    settings += [
        ("robot", d, m)
        for d in SENSITIVITY_D_L
        for m in SENSITIVITY_M_P
        if (d, m) != (MAIN_D_L, 0.0)
    ]
    return settings + [("paper", MAIN_D_L, 0.0)]


def _simulate_settings(progress: bool):
    """Every setting's runs in one table (columns ``setting, physics, m_p`` first): the robot
    settings in one batch (a plate mass per run), the paper physics in another."""
    import pandas as pd

    from hasta_ctrl.params import ParamBatch
    from hasta_ctrl.sim.robot import simulate_robot
    from hasta_ctrl.sim.simulate import SimOptions, simulate
    from hasta_ctrl.study.sweep import grid_batch

    base = experiment_grid()
    settings = _settings()
    batches = [grid_batch({**base, "d_l": np.array([d_l])}) for _, d_l, _ in settings]
    robot = [i for i, s in enumerate(settings) if s[0] == "robot"]
    joined = ParamBatch.from_arrays(
        **{k: np.concatenate([batches[i][k] for i in robot]) for k in batches[0].values}
    )
    m_p = np.concatenate([np.full(len(batches[i]), settings[i][2]) for i in robot])
    result = simulate_robot(joined, SimOptions(physics="robot"), plate_mass_kg=m_p).to_frame()
    frames, start = [], 0
    for i, (physics, d_l, mass) in enumerate(settings):
        if physics == "robot":
            f = result.iloc[start : start + len(batches[i])].reset_index(drop=True)
            start += len(batches[i])
        else:
            f = simulate(batches[i], SimOptions(physics=physics)).to_frame()
        f.insert(0, "m_p", mass)
        f.insert(0, "physics", physics)
        f.insert(0, "setting", _label(physics, d_l, mass))
        frames.append(f)
    return pd.concat(frames, ignore_index=True), [_label(*s) for s in settings]


def _best(frame):
    import pandas as pd

    from hasta_ctrl.study.sweep import best_leg_table

    parts = []
    for label, sub in frame.groupby("setting", sort=False):
        b = best_leg_table(sub.drop(columns=["setting", "physics", "m_p"]))
        b.insert(0, "setting", label)
        parts.append(b)
    return pd.concat(parts, ignore_index=True)


def _tied_legs(row) -> list[float]:
    return [float(x) for x in str(row["tied_k_l"]).split(";") if x]


def _at(table, ground):
    k_g, d_g = ground
    return table[np.isclose(table["k_g"], k_g) & np.isclose(table["d_g"], d_g)]


def _mm(x) -> str:
    return "n/a" if not np.isfinite(x) else f"{1e3 * x:.2f} mm"


def judge(runs, best) -> list[Statement]:
    """The statements' verdicts for one setting (``runs``: its sweep rows, ``best``: its
    best-leg rows), with the rules of the module docstring."""
    legs = np.sort(np.unique(runs["k_l"]))
    soft, medium, stiff = legs[0], legs[len(legs) // 2], legs[-1]
    out = []

    fail = runs[np.isclose(runs["k_g"], FAIL_GROUND[0]) & np.isclose(runs["d_g"], FAIL_GROUND[1])]
    stiff_there = fail[fail["k_l"] == stiff]
    st = str(stiff_there["status"].iloc[0]) if len(stiff_there) else "missing"

    def context(rows):
        parts = []
        for r in rows.itertuples():
            if r.status == "ok":
                toe = getattr(r, "last_toe_clearance_m", np.nan)
                parts.append(f"{r.k_l:g}: apex {_mm(r.apex_m)}, toe clearance {_mm(toe)}")
            else:
                parts.append(f"{r.k_l:g}: `{r.status}`")
        return "; ".join(parts)

    out.append(
        Statement(
            "E1",
            STATEMENT_TEXTS["E1"],
            "holds" if st not in ("ok", "missing") else "does not hold",
            f"the {stiff:g} N/m leg's run there is `{st}`. All legs there ({context(fail)}); a "
            "negative apex means the body never rises above its standing height `l` and the toe "
            "only lifts because the tendon retracts.",
        )
    )

    others = runs[~(runs.index.isin(stiff_there.index))]
    bad = others[others["status"] != "ok"]
    listing = ", ".join(
        f"{r.k_l:g} on ({r.k_g:g}, {r.d_g:g}): `{r.status}`" for r in bad.itertuples()
    )
    out.append(
        Statement(
            "E2",
            STATEMENT_TEXTS["E2"],
            "holds" if bad.empty else "does not hold",
            f"{len(others) - len(bad)} of {len(others)} hop"
            + (f"; not: {listing}" if listing else "")
            + f"; {int(((others['status'] == 'ok') & (others['apex_m'] > 0)).sum())} of them "
            "with a positive steady apex (the body above its standing height).",
        )
    )

    mk, md = np.median(np.unique(runs["k_g"])), np.median(np.unique(runs["d_g"]))
    comparable = best[best["n_ok"] >= 2]
    hard = comparable[(comparable["k_g"] > mk) & (comparable["d_g"] < md)]
    softq = comparable[(comparable["k_g"] < mk) & (comparable["d_g"] > md)]

    def share(rows, test):
        hits = [test(_tied_legs(r)) for _, r in rows.iterrows()]
        return sum(hits), len(hits)

    def where(rows):
        return "; ".join(
            f"({r.k_g:g}, {r.d_g:g}): best {r.best_k_l:g} ({_mm(r.best_apex_m)}), tied "
            f"{r.tied_k_l.replace(';', ', ')}"
            for r in rows.itertuples()
        )

    n, total = share(hard, lambda t: stiff in t)
    out.append(
        Statement(
            "E3",
            STATEMENT_TEXTS["E3"],
            "holds" if total and n > total / 2 else "does not hold",
            f"hard, lightly damped grounds (k_g > {mk:g}, d_g < {md:g}) with two or more legs "
            f"hopping: the {stiff:g} N/m leg is best or tied on {n} of {total}. {where(hard)}.",
        )
    )
    n, total = share(softq, lambda t: any(k < stiff for k in t))
    out.append(
        Statement(
            "E4",
            STATEMENT_TEXTS["E4"],
            "holds" if total and n > total / 2 else "does not hold",
            f"soft, damped grounds (k_g < {mk:g}, d_g > {md:g}) with two or more legs hopping: "
            f"a leg softer than {stiff:g} N/m is best or tied on {n} of {total}. "
            f"{where(softq) or 'none'}.",
        )
    )
    n, total = share(comparable, lambda t: stiff in t)
    out.append(
        Statement(
            "E5",
            STATEMENT_TEXTS["E5"],
            "holds" if total and n > total / 2 else "does not hold",
            f"the {stiff:g} N/m leg is best or tied on {n} of the {total} grounds where two or "
            "more legs hop.",
        )
    )

    for key, ground, expected in (("A1", ANOMALY_SOFT, soft), ("A2", ANOMALY_MEDIUM, medium)):
        row = _at(best, ground)
        if row.empty or int(row["n_ok"].iloc[0]) == 0:
            verdict, ev = "not predicted", "no leg hops there in the model."
        else:
            r = row.iloc[0]
            tied = _tied_legs(r)
            if expected not in tied:
                verdict = "predicted"
            elif len(tied) == 1:
                verdict = "not predicted"
            else:
                verdict = "tie"
            apexes = runs[np.isclose(runs["k_g"], ground[0]) & np.isclose(runs["d_g"], ground[1])]
            vals = ", ".join(
                f"{a.k_l:g}: {_mm(a.apex_m) if a.status == 'ok' else a.status}"
                for a in apexes.itertuples()
            )
            ev = (
                f"at ({ground[0]:g}, {ground[1]:g}) the model's best leg is {r.best_k_l:g} N/m, "
                f"tied (within 1 mm): {r.tied_k_l.replace(';', ', ')}; apexes {vals}. "
                f"The paper expected the {expected:g} N/m leg to win."
            )
        out.append(Statement(key, STATEMENT_TEXTS[key], verdict, ev))
    return out


def run_experiments(out_dir, *, progress: bool = False, figures: bool = True):
    """Simulate every setting, judge the statements, write the tables and figures into
    ``out_dir / "experiments"``; returns an :class:`ExperimentsReport`."""
    from hasta_ctrl.study.sweep import write_table

    t0 = time.perf_counter()
    folder = Path(out_dir) / "experiments"
    if folder.exists() and not folder.is_dir():
        raise ValueError(f"cannot use {folder}: it exists and is not a folder")
    folder.mkdir(parents=True, exist_ok=True)
    frame, labels = _simulate_settings(progress)
    best = _best(frame)
    main = labels[0]
    per_setting = {
        label: judge(
            frame[frame["setting"] == label].reset_index(drop=True),
            best[best["setting"] == label].reset_index(drop=True),
        )
        for label in labels
    }
    sensitivity = {
        s.key: {label: per_setting[label][i].verdict for label in labels}
        for i, s in enumerate(per_setting[main])
    }
    report = ExperimentsReport(frame, best, per_setting[main], sensitivity, labels)
    report.files["runs"] = write_table(frame, folder / "runs.csv")
    report.files["best_leg"] = write_table(best, folder / "best_leg.csv")
    if figures:
        report.files["fig4"] = fig4(
            frame, best, main, labels[-1], folder / "fig4_robot_physics.png"
        )
        report.files["sensitivity"] = sensitivity_figure(
            frame, best, labels, folder / "sensitivity.png"
        )
    report.seconds = time.perf_counter() - t0
    return report


# -- figures --------------------------------------------------------------------------------
_LEG_COLOURS = ("#3a6fc4", "#2a9d55", "#d1452f")  # soft, medium, stiff (as study.figures)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    from hasta_ctrl.atomic import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    _plt().close(fig)
    return path


def _ground_panel(ax, runs, best, legs, title, *, values=True, disc=520.0):
    """One Fig. 4 style panel: ground grid; a split disc per ground coloured by the best (and
    tied) legs, grey if none hops; the legs' apexes in mm beside it (bold: best or tied)."""
    kgs, dgs = np.sort(np.unique(runs["k_g"])), np.sort(np.unique(runs["d_g"]))
    colour = {k: _LEG_COLOURS[min(i, 2)] for i, k in enumerate(legs)}
    tied_at = {
        (float(k), float(d)): [float(x) for x in str(t).split(";") if x]
        for k, d, t in zip(best["k_g"], best["d_g"], best["tied_k_l"], strict=True)
    }
    apex_at = {
        (float(a), float(k), float(d)): (str(s), float(x))
        for a, k, d, s, x in zip(
            runs["k_l"], runs["k_g"], runs["d_g"], runs["status"], runs["apex_m"], strict=True
        )
    }
    groups: dict = {}  # (slices, slice, colour) -> points: one scatter call per wedge shape
    for ix, k_g in enumerate(kgs):
        for iy, d_g in enumerate(dgs):
            tied = tied_at.get((float(k_g), float(d_g)), [])
            colours = [colour[k] for k in tied] or ["#c8c8c8"]
            for n, c in enumerate(colours):
                groups.setdefault((len(colours), n, c), []).append((ix, iy))
            if not values:
                continue
            for n, k in enumerate(legs):
                status, apex = apex_at.get((float(k), float(k_g), float(d_g)), ("missing", np.nan))
                ax.text(
                    ix + 0.2,
                    iy + 0.17 - 0.17 * n,
                    f"({1e3 * apex:.1f})" if status == "ok" else "(fail)",
                    color=colour[k],
                    fontsize=8.5,
                    fontweight="bold" if k in tied else "normal",
                    va="center",
                    ha="left",
                )
    for (count, n, c), points in groups.items():
        a = np.linspace(n, n + 1, 24) / count * 2 * np.pi + np.pi / 2
        verts = np.column_stack([np.cos(a), np.sin(a)])
        if count > 1:
            verts = np.vstack([[0.0, 0.0], verts, [0.0, 0.0]])
        xy = np.asarray(points, float)
        ax.scatter(xy[:, 0], xy[:, 1], s=disc, marker=verts, color=c, edgecolors="white",
                   linewidths=0.8, zorder=2)  # fmt: skip
    ax.set_xlim(-0.5, len(kgs) - 0.05)
    ax.set_ylim(-0.55, len(dgs) - 0.45)
    ax.set_xticks(range(len(kgs)), [f"{k:g}" for k in kgs])
    ax.set_yticks(range(len(dgs)), [f"{d:g}" for d in dgs])
    ax.set_xlabel("ground stiffness $k_g$ [N/m]")
    ax.set_ylabel("ground damping $d_g$ [N s/m]")
    ax.grid(alpha=0.25)
    ax.set_title(title, fontsize=10)


def fig4(frame, best, main: str, contrast: str, path) -> Path:
    """The paper's Fig. 4 style for the main setting (robot physics) and, beside it, the paper
    physics on the same grid; fixed layout."""
    plt = _plt()
    from matplotlib.patches import Patch

    fig = plt.figure(figsize=(12.0, 5.2))
    legs = np.sort(np.unique(frame["k_l"]))
    heads = (
        f"robot physics, $d_l$ = {MAIN_D_L:g} N s/m, massless plate",
        f"the paper's physics (sticky ground, lift-off at $l$), $d_l$ = {MAIN_D_L:g} N s/m",
    )
    for i, (label, head) in enumerate(zip((main, contrast), heads, strict=True)):
        ax = fig.add_axes((0.07 + 0.49 * i, 0.2, 0.4, 0.66))
        runs = frame[frame["setting"] == label]
        n_ok = int((runs["status"] == "ok").sum())
        _ground_panel(
            ax,
            runs,
            best[best["setting"] == label],
            legs,
            f"{head}\n"
            + (
                f"steady apex [mm] per leg; {n_ok} of {len(runs)} runs hop"
                if i == 0
                else f"{n_ok} of {len(runs)} runs hop (values: the CSV files)"
            ),
            values=i == 0,
        )
    handles = [
        Patch(color=_LEG_COLOURS[min(i, 2)], label=f"$k_l$ = {k:g} N/m") for i, k in enumerate(legs)
    ]
    handles.append(Patch(color="#c8c8c8", label="no leg hops"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), frameon=False,
               bbox_to_anchor=(0.5, 0.01))  # fmt: skip
    fig.suptitle(
        "Hardware grid, E_in = 0.97 J: disc = best leg (split: tied within 1 mm), "
        "bold value = best or tied",
        fontsize=11,
    )
    return _save(fig, Path(path))


def sensitivity_figure(frame, best, labels, path) -> Path:
    """Best leg per ground for every robot-physics setting (rows ``d_l``, columns ``m_p``);
    fixed layout."""
    plt = _plt()

    fig = plt.figure(figsize=(12.0, 8.4))
    legs = np.sort(np.unique(frame["k_l"]))
    for i, d_l in enumerate(SENSITIVITY_D_L):
        for j, m_p in enumerate(SENSITIVITY_M_P):
            label = _label("robot", d_l, m_p)
            if label not in labels:
                continue
            ax = fig.add_axes((0.07 + 0.235 * j, 0.69 - 0.3 * i, 0.19, 0.21))
            _ground_panel(
                ax,
                frame[frame["setting"] == label],
                best[best["setting"] == label],
                legs,
                f"$d_l$ = {d_l:g} N s/m, $m_p$ = {m_p:g} kg",
                values=False,
                disc=150.0,
            )
            ax.set_xlim(-0.45, 2.45)
            if j:
                ax.set_ylabel("")
            if i < len(SENSITIVITY_D_L) - 1:
                ax.set_xlabel("")
    names = ", ".join(f"{c} {k:g}" for c, k in zip(("blue", "green", "red"), legs, strict=False))
    fig.suptitle(
        "Sensitivity of the best leg (robot physics) to the leg damping $d_l$ and the plate mass "
        f"$m_p$\n({names} N/m; split disc: tie within 1 mm; grey: no leg hops)",
        fontsize=11,
    )
    return _save(fig, Path(path))


# -- report ---------------------------------------------------------------------------------
def markdown_section(report: ExperimentsReport | None, out_dir, error: str = "") -> list[str]:
    """The report's "experiments" section (markdown lines)."""
    L = ["", "## The hardware experiments, predicted with the robot physics", ""]
    if report is None:
        L.append(f"The experiments section could not run ({error or 'see Errors'}).")
        return L
    main = report.settings[0]
    runs = report.frame[report.frame["setting"] == main]
    best = report.best[report.best["setting"] == main]
    legs = np.sort(np.unique(runs["k_l"]))
    L += [
        "The paper's hardware grid (legs 3351, 4279, 5341 N/m; `k_g` 2401.7, 3410.8, 4420 N/m; "
        "`d_g` 17.1, 35.2, 53.3, 71.4 N s/m; `E_in` 0.97 J) simulated with the robot physics "
        "(contact and actuation as separate modes, the touch sensor and the 150 ms timer, a "
        "relaxing plate; `docs/model.md`). Main setting: "
        f"**{main}**, `h0` 0.05 m. The paper gives neither the leg damping of its robot (it could "
        "not measure it) nor the plate's mass: they are assumptions here, and the sensitivity "
        "study below shows what they change. The source of the paper at hand does not contain the "
        "measured apexes of its Fig. 4, so the model is judged against the paper's statements "
        "about them, with rules fixed before the results were seen "
        "(`hasta_ctrl/study/experiments.py`).",
        "",
        "Steady apex [mm] per leg and ground (main setting; `fail`: the run is not `ok`); best "
        "leg with the 1 mm tie rule:",
        "",
        "| `k_g` [N/m] | `d_g` [N s/m] | "
        + " | ".join(f"{k:g}" for k in legs)
        + " | best (tied) | margin [mm] |",
        "|---|---|" + "---|" * len(legs) + "---|---|",
    ]
    for r in best.itertuples():
        cells = []
        for k in legs:
            x = runs[
                (runs["k_l"] == k) & np.isclose(runs["k_g"], r.k_g) & np.isclose(runs["d_g"], r.d_g)
            ]
            ok = len(x) and x["status"].iloc[0] == "ok"
            cells.append(f"{1e3 * x['apex_m'].iloc[0]:.2f}" if ok else f"`{x['status'].iloc[0]}`")
        tied = r.tied_k_l.replace(";", ", ") if r.tied_k_l else "none hops"
        margin = f"{1e3 * r.margin_m:.2f}" if np.isfinite(r.margin_m) else "n/a"
        L.append(f"| {r.k_g:g} | {r.d_g:g} | " + " | ".join(cells) + f" | {tied} | {margin} |")
    paper = report.frame[report.frame["physics"] == "paper"]
    if len(paper):
        pb = report.best[report.best["setting"] == report.settings[-1]]
        n_ok, n_none = int((paper["status"] == "ok").sum()), int((pb["n_ok"] == 0).sum())
        counts = ", ".join(f"{k} {v}" for k, v in paper["status"].value_counts().items())
        L += [
            "",
            f"For contrast, the paper's physics on the same grid: {n_ok} of {len(paper)} runs "
            f"hop; on {n_none} of {len(pb)} grounds no leg hops (statuses: {counts}). The real "
            "robot hopped on all but one.",
        ]
    L += ["", "### The paper's experimental statements (main setting)", ""]
    L.append("| | statement | verdict |")
    L.append("|---|---|---|")
    for s in report.statements:
        L.append(f"| {s.key} | {s.text} | **{s.verdict}** |")
    for s in report.statements:
        L += ["", f"- **{s.key}, {s.verdict}**: {s.evidence}"]
    L += [
        "",
        "### Sensitivity to the parameters the paper does not give",
        "",
        "Each statement's verdict in every setting (rows: the statements; columns: leg damping "
        "`d_l` [N s/m] and plate mass `m_p` [kg] of the robot physics, and the paper's physics):",
        "",
    ]
    heads = [s.replace("robot, ", "").replace(" kg", "") for s in report.settings]
    L.append("| | " + " | ".join(heads) + " |")
    L.append("|---" * (len(heads) + 1) + "|")
    for key, row in report.sensitivity.items():
        L.append(f"| {key} | " + " | ".join(row[s] for s in report.settings) + " |")
    robot_labels = [s for s in report.settings if s.startswith("robot")]
    changes = []
    for key, row in report.sensitivity.items():
        verdicts = {row[s] for s in robot_labels}
        if len(verdicts) > 1:
            changes.append(key)
    L += [
        "",
        (
            "Verdicts that depend on the assumed parameters: "
            + ", ".join(changes)
            + ". They are not settled by the model until the leg damping and the plate mass are "
            "measured."
        )
        if changes
        else "No verdict changes over these settings.",
    ]
    out = Path(out_dir)
    files = []
    for p in report.files.values():
        rel = Path(p).relative_to(out) if Path(p).is_relative_to(out) else Path(p)
        files.append(f"[`{rel.as_posix()}`]({rel.as_posix()})")
    L += ["", "Files: " + ", ".join(files) + f"; {report.seconds:.1f} s."]
    return L
