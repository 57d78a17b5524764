"""``hasta reproduce``: the paper's whole simulation study, its claims and the emulator calibration.

:func:`reproduce` writes into one folder::

    sweep.csv          one row per run (columns hasta_ctrl.study.sweep.SWEEP_COLUMNS first)
    best_leg.csv       best leg per ground profile (hasta_ctrl.study.sweep.best_leg_table)
    phase_portrait.csv the six release heights' steady-state runs
    figures/*.png      Fig. 5 (hasta_ctrl.study.figures)
    calibration/       fits.csv, mapping.json and mapping.png of the emulator calibration
                       (with calibration_pages also the per-trial pages trials_*.png)
    experiments/       the hardware grid with the robot physics (hasta_ctrl.study.experiments)
    report.md          numbers, the six claims' verdicts with evidence, calibration vs truth

The emulator calibration runs on the shipped data set ``data/emulator``, which is synthetic.
A claim that does not hold is a finding, not an error: :attr:`ReproduceReport.ok` is False only
if a step could not run.

The figures are independent jobs (:mod:`hasta_ctrl.figure_pool`) drawn by worker processes, one
per core, while the main process goes on (the calibration fits run beside the study figures).
Every stage's wall and CPU seconds are in :attr:`ReproduceReport.stages` and the report.
"""

from __future__ import annotations

import os
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hasta_ctrl.atomic import OutputError, Staging, atomic_path

__all__ = ["ReproduceReport", "reproduce", "check_out_dir", "STAGES"]

#: The stages of :func:`reproduce` in the order they start (more figure stages may follow
#: "calibration figures"); "report" is timed after report.md is written, so only the returned
#: :attr:`ReproduceReport.stages` has it.
STAGES = (
    "sweep",
    "phase portrait",
    "claims",
    "figures",
    "calibration fits",
    "calibration figures",
    "experiments",
    "figure workers start-up",
    "report",
)


@dataclass
class ReproduceReport:
    """What :func:`reproduce` did; ``ok`` is False only if a step failed (see ``errors``)."""

    out_dir: Path
    files: dict = field(default_factory=dict)  # name -> Path
    figures: list = field(default_factory=list)
    n_runs: int = 0
    status_counts: dict = field(default_factory=dict)
    sweep_seconds: float = float("nan")
    total_seconds: float = float("nan")
    claims: list = field(default_factory=list)
    calibration: dict | None = None  # compare_to_truth(...) output
    calibration_summary: str = ""
    calibration_seconds: float = float("nan")
    errors: list = field(default_factory=list)  # (step, message)
    experiments: object = None  # hasta_ctrl.study.experiments.ExperimentsReport
    stages: dict = field(default_factory=dict)  # stage -> hasta_ctrl.figure_pool.StageTime

    @property
    def ok(self) -> bool:
        return not self.errors

    def summary(self) -> str:
        """A few lines for the terminal."""
        counts = ", ".join(f"{k} {v}" for k, v in self.status_counts.items())
        lines = [
            f"hasta reproduce: {self.n_runs} runs in {self.sweep_seconds:.2f} s ({counts}); "
            f"total {self.total_seconds:.1f} s",
            f"report:   {self.files.get('report', self.out_dir / 'report.md')}",
            "stages [s]: "
            + ", ".join(
                f"{name} {st.wall_s:.1f}"
                for name, st in self.stages.items()
                if st.wall_s == st.wall_s
            ),
        ]
        for key in ("sweep", "best_leg"):
            if key in self.files:
                lines.append(f"{key + ':':10}{self.files[key]}")
        if self.figures:
            lines.append(f"figures:  {len(self.figures)} PNGs in {self.out_dir / 'figures'}")
        for c in self.claims:
            lines.append(f"claim {c.number}: {c.verdict.upper():13} {c.text}")
        if self.calibration:
            from identification.calibration import format_comparison

            lines.append("emulator calibration (SYNTHETIC data set):")
            lines += ["  " + s for s in format_comparison(self.calibration).splitlines()]
        if self.experiments is not None:
            lines.append("hardware experiments (robot physics):")
            lines += [
                f"  {s.key}: {s.verdict.upper():13} {s.text}" for s in self.experiments.statements
            ]
        for step, msg in self.errors:
            lines.append(f"ERROR in {step}: {msg}")
        lines.append("all steps ran" if self.ok else f"{len(self.errors)} step(s) FAILED")
        return "\n".join(lines)


def check_out_dir(out_dir) -> Path:
    """Raise ``ValueError`` saying why if ``out_dir`` cannot be created or written (nothing is
    created: the outputs are staged and published at the end, see :func:`reproduce`)."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"cannot use {out} as the output folder: it exists and is not a folder")
    for sub in ("figures", "calibration", "experiments"):
        if (out / sub).exists() and not (out / sub).is_dir():
            raise ValueError(f"cannot use {out}: {out / sub} exists and is not a folder")
    exists = out.is_dir()
    probe_dir = Path(os.path.realpath(out))
    while not probe_dir.exists():
        probe_dir = probe_dir.parent
    what = "write into" if exists else "create"
    if not probe_dir.is_dir():
        raise ValueError(f"cannot create the output folder {out}: {probe_dir} is not a folder")
    if not os.access(probe_dir, os.W_OK | os.X_OK):
        raise ValueError(f"cannot {what} the output folder {out}: permission denied")
    try:
        fd, probe = tempfile.mkstemp(prefix=".probe-", dir=probe_dir)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise ValueError(f"cannot {what} the output folder {out}: {exc.strerror or exc}") from None
    return out


def _write_text(path: Path, text: str) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return path


def reproduce(
    out_dir="out",
    *,
    progress: bool = True,
    grid: dict | None = None,
    calibration: bool = True,
    calibration_figures: bool = True,
    calibration_pages: bool = False,
    experiments: bool = True,
    options=None,
    figure_workers: int | None = None,
) -> ReproduceReport:
    """Run the study into ``out_dir`` (see the module doc) and return the report.

    ``grid`` replaces Table I's sweep grid (for tests); ``calibration=False`` skips the emulator
    calibration; ``calibration_figures=False`` skips its figure (``mapping.png``);
    ``calibration_pages=True`` adds the 15 pages of per-trial fits (``trials_*.png``, about
    13 CPU seconds; ``hasta calibrate-emulator`` draws them by default). ``figure_workers``:
    processes drawing figures (default one per core; 0 draws them in this process);
    ``experiments=False`` skips the hardware experiments with the robot physics
    (:mod:`hasta_ctrl.study.experiments`, written to ``experiments/``).
    Raises ``ValueError`` before any work if ``out_dir`` cannot be created or written.

    All or nothing: the files are written into a staging folder and published together at the
    end (:class:`hasta_ctrl.atomic.Staging`); files in ``out_dir`` that this run does not write
    are left alone, except its own earlier outputs that it no longer writes. A failure to write
    (e.g. a full disk) raises :class:`hasta_ctrl.atomic.OutputError` naming the path, and
    Ctrl-C or SIGTERM raise ``KeyboardInterrupt``; either way ``out_dir`` is left as it was.
    """
    from hasta_ctrl.figure_pool import FigurePool

    # Leaving this block by an exception (Ctrl-C, SIGTERM, a full disk) cancels the figure jobs
    # and terminates the workers before the exception goes on, so the staging folder they write
    # into is removed only once they have stopped.
    with FigurePool(figure_workers) as pool:
        return _reproduce(
            out_dir,
            pool,
            progress=progress,
            grid=grid,
            calibration=calibration,
            calibration_figures=calibration_figures,
            calibration_pages=calibration_pages,
            experiments=experiments,
            options=options,
        )


def _reproduce(
    out_dir,
    pool,
    *,
    progress,
    grid,
    calibration,
    calibration_figures,
    calibration_pages,
    experiments,
    options,
) -> ReproduceReport:
    from hasta_ctrl.figure_pool import describe_error
    from hasta_ctrl.progress import Progress
    from hasta_ctrl.sim.simulate import simulate
    from hasta_ctrl.study import claims as claims_mod
    from hasta_ctrl.study.sweep import best_leg_table, default_grid, grid_batch, write_table

    t_start = time.perf_counter()
    out = check_out_dir(out_dir)
    report = ReproduceReport(out_dir=out)
    grid = default_grid() if grid is None else grid
    batch = grid_batch(grid)  # invalid grids raise here, before any output
    import pandas  # noqa: F401 - loaded before the figure workers fork, so they share it

    pool.start()  # the figure workers load matplotlib while the sweep runs
    clock = _Clock(report.stages)

    # Everything is written into a staging folder and published at the end: a failure, a full
    # disk, Ctrl-C or SIGTERM leaves `out` as it was (hasta_ctrl.atomic.Staging).
    with Staging(out) as stage:
        s = stage.path
        t0 = time.perf_counter()
        with Progress(len(batch), "sweep", enabled=None if progress else False) as bar:
            result = simulate(batch, options, progress=bar.set)
        frame = result.to_frame()
        report.sweep_seconds = time.perf_counter() - t0
        report.n_runs = len(frame)
        report.status_counts = {str(k): int(v) for k, v in frame["status"].value_counts().items()}
        best = best_leg_table(frame)
        report.files["sweep"] = write_table(frame, s / "sweep.csv")
        report.files["best_leg"] = write_table(best, s / "best_leg.csv")
        clock.lap("sweep")

        portrait = traj = None
        try:
            portrait, traj = claims_mod.phase_portrait_runs(options=options)
            report.files["phase_portrait"] = write_table(portrait, s / "phase_portrait.csv")
        except Exception as exc:  # noqa: BLE001 - reported, the rest still runs
            _step_failed(report, stage, "phase portrait", exc, s / "phase_portrait.csv")
        clock.lap("phase portrait")

        try:
            if portrait is None:
                raise RuntimeError("no phase-portrait runs")
            report.claims = claims_mod.evaluate_claims(frame, best, portrait)
        except Exception as exc:  # noqa: BLE001
            _step_failed(report, stage, "claims", exc, s)
            try:  # the sweep claims do not need the portrait
                report.claims = claims_mod.evaluate_claims(frame, best, _empty_portrait())[:5]
            except Exception:  # noqa: BLE001
                pass
        clock.lap("claims")

        # Figure jobs, drawn by the pool while this process goes on. More figure stages are
        # added by appending their jobs (hasta_ctrl.figure_pool.FigureJob, own stage name).
        from hasta_ctrl.study import figures

        figure_jobs = []
        try:
            figure_jobs += figures.figure_jobs(frame, best, portrait, traj, s / "figures")
        except Exception as exc:  # noqa: BLE001
            _step_failed(report, stage, "figures", exc, s / "figures")
        pool.submit(figure_jobs)

        if calibration:
            t0 = time.perf_counter()
            try:
                from hasta_ctrl.params import data_dir
                from identification import calibration_figures as cal_figures
                from identification.calibration import compare_to_truth, run_calibration

                emu = data_dir() / "emulator"
                cal = run_calibration(
                    emu / "manifest.csv", out_dir=s / "calibration", progress=progress
                )
                report.calibration = compare_to_truth(cal, emu / "truth.json")
                report.calibration_summary = cal.summary()
                report.files["calibration"] = s / "calibration"
                if calibration_figures:
                    pool.submit(
                        cal_figures.figure_jobs(cal, s / "calibration", pages=calibration_pages)
                    )
            except Exception as exc:  # noqa: BLE001
                _step_failed(report, stage, "emulator calibration", exc, s / "calibration")
            report.calibration_seconds = time.perf_counter() - t0
            clock.lap("calibration fits")

        # The hardware experiments with the robot physics (hasta_ctrl/study/experiments.py).
        if experiments:
            try:
                from hasta_ctrl.study.experiments import run_experiments

                report.experiments = run_experiments(s, progress=progress)
                report.files.update(
                    {f"experiments_{k}": v for k, v in report.experiments.files.items()}
                )
            except Exception as exc:  # noqa: BLE001
                _step_failed(report, stage, "experiments", exc, s / "experiments")
            clock.lap("experiments")

        for job, res in pool.results():
            if isinstance(res, BaseException):
                if stage.owns(res):  # a full disk: ends the run, naming the path
                    _step_failed(report, stage, job.stage, res, s / "figures")
                report.errors.append((job.stage, f"{job.name}: {describe_error(res)}"))
            elif job.stage == "figures":
                report.figures += res.paths
        clock.wait()
        report.stages.update(pool.stage_times())
        order = {name: n for n, name in enumerate(STAGES)}
        ordered = sorted(report.stages.items(), key=lambda kv: order.get(kv[0], len(order)))
        report.stages.clear()
        report.stages.update(ordered)

        # the report names the files where they will be once published
        report.files = {k: stage.final(v) for k, v in report.files.items()}
        report.figures = [stage.final(p) for p in report.figures]
        if report.experiments is not None:
            report.experiments.files = {
                k: stage.final(v) for k, v in report.experiments.files.items()
            }
        report.total_seconds = time.perf_counter() - t_start
        _write_text(s / "report.md", _markdown(report, frame, best, grid, portrait, calibration))
        report.files["report"] = out / "report.md"
        stage.publish(last=("report.md",))
    clock.lap("report")
    return report


class _Clock:
    """Wall and CPU (this process) seconds of consecutive stages, into ``stages``."""

    def __init__(self, stages: dict):
        self.stages = stages
        self.t, self.c = time.perf_counter(), time.process_time()

    def lap(self, name: str) -> None:
        from hasta_ctrl.figure_pool import StageTime

        t, c = time.perf_counter(), time.process_time()
        self.stages[name] = StageTime(t - self.t, c - self.c)
        self.t, self.c = t, c

    def wait(self) -> None:
        """Restart without a stage (the time spent waiting for the figure workers)."""
        self.t, self.c = time.perf_counter(), time.process_time()


def _step_failed(report, stage: Staging, step: str, exc: Exception, into: Path) -> None:
    """Record a failed step; a failure to write the outputs (a full disk...) ends the run with
    an error naming where the step was writing (``into``, a path in the staging folder)."""
    if not stage.owns(exc):
        report.errors.append((step, _err(exc)))
        return
    named = str(stage.path) in f"{exc} {getattr(exc, 'filename', '') or ''}"
    if isinstance(exc, OutputError) or named:
        raise exc
    raise OutputError(
        f"cannot write the {step} into {stage.final(into)}: {exc.strerror or exc}",
        exc.errno,
        stage.final(into),
    ) from None


def _err(exc: BaseException) -> str:
    tb = traceback.extract_tb(exc.__traceback__)
    where = f" ({Path(tb[-1].filename).name}:{tb[-1].lineno})" if tb else ""
    return f"{type(exc).__name__}: {exc}{where}"


def _empty_portrait():
    import pandas as pd

    return pd.DataFrame(columns=["h0", "apex_m", "status", "hops"])


def _fmt_axis(values) -> str:
    v = np.asarray(values, float)
    if v.size > 4:
        steps = np.diff(v)
        if np.allclose(steps, steps[0]):
            return f"{v[0]:g}:{steps[0]:g}:{v[-1]:g} ({v.size} values)"
    return ", ".join(f"{x:g}" for x in v)


def _markdown(report: ReproduceReport, frame, best, grid, portrait, calibration) -> str:
    out = report.out_dir
    units = {"k_l": "N/m", "d_l": "N s/m", "E_in": "J", "k_g": "N/m", "d_g": "N s/m"}
    L = ["# HASTA simulation study: reproduction report", ""]
    L.append(
        f"Generated by `hasta reproduce` on {time.strftime('%Y-%m-%d %H:%M:%S')}. "
        "Definitions: `docs/model.md` of hasta-ctrl; claim tests: `hasta_ctrl/study/claims.py`."
    )
    L += ["", "## Sweep", ""]
    L.append("| axis | values |")
    L.append("|---|---|")
    for k, v in grid.items():
        L.append(f"| `{k}` [{units.get(k, 'SI')}] | {_fmt_axis(v)} |")
    counts = ", ".join(f"{k}: {v}" for k, v in report.status_counts.items())
    L += [
        "",
        f"- **{report.n_runs} runs** in {report.sweep_seconds:.2f} s; statuses: {counts}.",
        f"- {len(best)} ground-profile groups (`d_l`, `E_in`, `k_g`, `d_g`) in `best_leg.csv`; "
        f"{int((best['n_ok'] == 0).sum())} where every leg fails, "
        f"{int((best['tied_k_l'].astype(str).str.count(';') > 0).sum())} with a tie "
        "(legs within 1 mm of the best).",
        "- Files: [`sweep.csv`](sweep.csv), [`best_leg.csv`](best_leg.csv)"
        + (", [`phase_portrait.csv`](phase_portrait.csv)" if portrait is not None else "")
        + ".",
        "",
        "Successful runs (`status == ok`) per leg and input energy:",
        "",
    ]
    Es = np.sort(np.unique(frame["E_in"]))
    L.append("| `k_l` [N/m] | " + " | ".join(f"E_in = {e:g} J" for e in Es) + " | failed |")
    L.append("|---" * (len(Es) + 2) + "|")
    for k in np.sort(np.unique(frame["k_l"])):
        sub = frame[frame["k_l"] == k]
        cells = [
            f"{int(((sub['E_in'] == e) & (sub['status'] == 'ok')).sum())}/"
            f"{int((sub['E_in'] == e).sum())}"
            for e in Es
        ]
        L.append(f"| {k:g} | " + " | ".join(cells) + f" | {int((sub['status'] != 'ok').sum())} |")
    if portrait is not None and len(portrait):
        r = portrait.iloc[0]
        L += [
            "",
            f"Phase portrait (`k_l` = {r['k_l']:g}, `d_l` = {r['d_l']:g}, `k_g` = {r['k_g']:g}, "
            f"`d_g` = {r['d_g']:g}, `E_in` = {r['E_in']:g}): steady apex "
            + ", ".join(f"{1e3 * a:.6f}" for a in portrait["apex_m"])
            + " mm for h0 = "
            + ", ".join(f"{1e3 * h:g}" for h in portrait["h0"])
            + " mm (docs/model.md's reference: 11.6149 mm).",
        ]

    L += ["", "## The paper's claims", ""]
    if report.claims:
        n_hold = sum(c.holds for c in report.claims)
        L.append(
            f"{n_hold} of {len(report.claims)} claims hold under the definitions fixed in "
            "`hasta_ctrl/claims.py`; a claim that fails is reported as such, the definitions were "
            "not adjusted to make it pass."
        )
        L.append("")
        L.append("| # | claim | verdict | figure |")
        L.append("|---|---|---|---|")
        for c in report.claims:
            L.append(
                f"| {c.number} | {c.text} | **{c.verdict}** | [{Path(c.figure).name}]({c.figure}) |"
            )
        for c in report.claims:
            L += [
                "",
                f"### Claim {c.number}: {c.verdict}",
                "",
                f"> {c.text}",
                "",
                f"{c.evidence}",
                "",
                f"Figure: [{c.figure}]({c.figure})",
            ]
    else:
        L.append("The claims could not be evaluated (see Errors).")

    L += ["", "## Figures", ""]
    for p in report.figures:
        rel = Path(p).relative_to(out) if Path(p).is_relative_to(out) else Path(p)
        L.append(f"- [`{rel}`]({rel.as_posix()})")
    if not report.figures:
        L.append("No figures were written (see Errors).")

    L += ["", "## Ground-emulator calibration (SYNTHETIC data)", ""]
    if not calibration:
        L.append("Skipped (`calibration=False`).")
    elif report.calibration is None:
        L.append("The calibration did not run (see Errors).")
    else:
        L.append(
            "**The emulator data set shipped in `data/emulator` is synthetic**: simulated trials "
            "with known ground parameters (`truth.json`), not measurements of the real "
            "emulator. The numbers below test the calibration pipeline, not the hardware."
        )
        L += [
            "",
            "| map | true slope | recovered slope (95 % CI) | slope error | true intercept | "
            "recovered intercept | median per-trial error (full / all) |",
            "|---|---|---|---|---|---|---|",
        ]
        for q in ("k_g", "d_g"):
            c = report.calibration[q]
            ci = c.get("slope_ci95", [np.nan, np.nan])
            inside = "" if c.get("true_slope_in_ci95", True) else " (true slope outside CI)"
            L.append(
                f"| `{q}` vs `{c['vs']}` | {c['true_slope']:.5g} | {c['slope']:.5g} "
                f"[{ci[0]:.5g}, {ci[1]:.5g}]{inside} | {c['slope_rel_error']:+.2%} | "
                f"{c['true_intercept']:.5g} | {c['intercept']:.5g} | "
                f"{c['median_rel_error_full']:.2%} (n {c['n_full']}) / "
                f"{c['median_rel_error_all']:.2%} (n {c['n_all']}) |"
            )
        L += ["", "Calibration run summary:", "", "```", report.calibration_summary, "```"]
        L.append("")
        L.append(
            f"Files: [`calibration/`](calibration/) (fits.csv, mapping.json, figures); "
            f"{report.calibration_seconds:.1f} s."
        )

    if report.experiments is not None or any(step == "experiments" for step, _ in report.errors):
        from hasta_ctrl.study.experiments import markdown_section

        L += markdown_section(report.experiments, out)

    L += ["", "## Run", ""]
    L.append(f"Total time {report.total_seconds:.1f} s.")
    if report.stages:
        L += [
            "",
            "Stages (figure stages run in worker processes beside the main process, so their "
            "times overlap; CPU: seconds of CPU time summed over the processes):",
            "",
            "| stage | wall [s] | CPU [s] |",
            "|---|---|---|",
        ]
        for name, st in report.stages.items():
            wall = "" if st.wall_s != st.wall_s else f"{st.wall_s:.2f}"
            L.append(f"| {name} | {wall} | {st.cpu_s:.2f} |")
        L.append("")
    if report.errors:
        L += ["", "## Errors", ""]
        for step, msg in report.errors:
            L.append(f"- **{step}**: {msg}")
    else:
        L.append("Every step ran.")
    return "\n".join(L) + "\n"
