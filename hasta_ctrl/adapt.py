"""``hasta adapt``: the closed loop in simulation against every fixed setting, on a ground that
may switch (``docs/closed-loop.md``).

:func:`run_adapt` runs the adaptive loop (:class:`hasta_ctrl.closed_loop.ClosedLoop` with the
ground estimator and the stiffness selector) and, on the same scenario and seed, one loop per
fixed setting (no selector, the stiffness held), and finds the best setting per ground from the
exact simulator's steady state (:func:`hasta_ctrl.closed_loop.steady_best`, same physics, 1 mm
tie rule). :class:`AdaptReport` holds them: the per-hop table (``hops_frame``), the judgement of
the issue's closed-loop targets per ground spell (``spells``), the apex regret after the switch
(``regret``), the figure (``plot``) and a printed summary (``summary_lines``).

Definitions used by the targets (per ground spell, from its first hop ``h0`` to its last):

* *choice hop*: the first hop ``h`` from which the commanded setting (``k_l_cmd``, the setpoint
  at each hop's release) is the best or tied (within 1 mm) for that ground on every later hop
  of the spell; the target is ``h - h0 <= 8``;
* *changes*: the number of hops of the spell whose ``k_l_cmd`` differs from the hop before
  (for the first spell, from the starting stiffness); the target is at most one;
* *settled apex*: the mean apex of the spell's last ``settle_hops`` hops (5), adaptive against
  the best fixed setting over the same hops; the target is a shortfall of at most 0.5 mm. The
  bellows may still be moving then (``bellows_settled`` says whether they had stopped).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from hasta_ctrl.closed_loop import (
    DEFAULT_D_L,
    DEFAULT_E_IN,
    DEFAULT_K_L0,
    ClosedLoop,
    LoopConfig,
    Terrain,
    steady_best,
)

__all__ = ["AdaptScenario", "AdaptReport", "SpellResult", "run_adapt", "TARGETS"]

#: The closed-loop targets of issue 8.
TARGETS = {"choice_hops": 8, "settled_apex_m": 0.5e-3, "changes": 1}


@dataclass(frozen=True)
class AdaptScenario:
    """One closed-loop scenario: the ground (``(k_g, d_g)``), the optional switch (to
    ``switch_to`` from hop ``at_hop``), the number of hops, the candidate settings, the physics,
    the leg (``d_l``, ``E_in``, starting stiffness ``k_l0``), the seed, the sensor noise, the
    bellows' time constant, the number of hops a settled apex is averaged over."""

    ground: tuple
    hops: int
    switch_to: tuple | None = None
    at_hop: int | None = None
    settings: tuple = (3351.0, 4279.0, 5341.0)
    physics: str = "robot"
    d_l: float = DEFAULT_D_L
    E_in: float = DEFAULT_E_IN
    k_l0: float = DEFAULT_K_L0
    seed: int = 0
    noise_m: float = 3e-4
    bellows_tau_s: float | None = None
    settle_hops: int = 5

    def __post_init__(self):
        if (self.switch_to is None) != (self.at_hop is None):
            raise ValueError("a ground switch needs both --switch-to and --at-hop")
        if isinstance(self.hops, bool) or not isinstance(self.hops, int) or self.hops < 1:
            raise ValueError(f"--hops must be a positive integer, got {self.hops!r}")
        if self.at_hop is not None and not 2 <= self.at_hop <= self.hops:
            raise ValueError(
                f"--at-hop must be between 2 and --hops ({self.hops}), got {self.at_hop!r}"
            )
        if not self.settings:
            raise ValueError("--settings needs at least one leg stiffness")
        if any(not (math.isfinite(k) and k > 0) for k in self.settings):
            raise ValueError(f"--settings must be positive stiffnesses, got {self.settings!r}")
        self.terrain()  # validates the grounds
        self.loop_config()  # validates the leg, noise, seed

    def terrain(self) -> Terrain:
        return Terrain.switch(self.ground, self.switch_to, self.at_hop)

    def loop_config(self, k_l0: float | None = None) -> LoopConfig:
        from hasta_ctrl.bellows import BELLOWS_TAU_S

        return LoopConfig(
            physics=self.physics,
            k_l0=self.k_l0 if k_l0 is None else k_l0,
            d_l=self.d_l,
            E_in=self.E_in,
            seed=self.seed,
            noise_m=self.noise_m,
            bellows_tau_s=BELLOWS_TAU_S if self.bellows_tau_s is None else self.bellows_tau_s,
        )


@dataclass(frozen=True)
class SpellResult:
    """The targets judged on one ground spell (see the module docstring)."""

    first_hop: int
    last_hop: int
    ground: tuple
    best_k_l: float
    ties: tuple
    choice_hop: int | None
    changes: int
    adaptive_apex_m: float
    best_fixed_k_l: float
    best_fixed_apex_m: float
    bellows_settled: bool

    @property
    def hops_to_choice(self) -> int | None:
        return None if self.choice_hop is None else self.choice_hop - self.first_hop

    @property
    def shortfall_m(self) -> float:
        return self.best_fixed_apex_m - self.adaptive_apex_m

    def met(self) -> dict:
        """Each target: True, False, or None when it cannot be judged."""
        return {
            "choice": self.hops_to_choice is not None
            and self.hops_to_choice <= TARGETS["choice_hops"],
            "changes": self.changes <= TARGETS["changes"],
            "settled_apex": None
            if math.isnan(self.shortfall_m)
            else self.shortfall_m <= TARGETS["settled_apex_m"],
        }


@dataclass
class AdaptReport:
    """What :func:`run_adapt` found (see the module docstring)."""

    scenario: AdaptScenario
    adaptive: object  # LoopResult
    fixed: dict  # {k_l: LoopResult}
    best: dict  # steady_best's
    timings: dict = field(default_factory=dict)

    # ------------------------------------------------------------------ tables
    def hops_frame(self):
        """One row per hop of the adaptive run (``HOP_COLUMNS``) with ``k_l_best`` (the best
        setting for the hop's true ground from the simulator's steady state), ``k_l_ties``
        (``;``-joined, within 1 mm) and ``apex_fixed_<k>_m`` per fixed setting."""
        frame = self.adaptive.hops_frame()
        best, ties = [], []
        for k_g, d_g in zip(frame["k_g_true"], frame["d_g_true"], strict=True):
            b, t, _ = self.best[(float(k_g), float(d_g))]
            best.append(b)
            ties.append(";".join(f"{k:g}" for k in t))
        frame["k_l_best"] = best
        frame["k_l_ties"] = ties
        for k, res in self.fixed.items():
            apex = {r["hop"]: r["apex_m"] for r in res.hops}
            frame[f"apex_fixed_{k:g}_m"] = [apex.get(h, math.nan) for h in frame["hop"]]
        return frame

    def spells(self) -> list:
        """The targets per ground spell (:class:`SpellResult`)."""
        sc = self.scenario
        frame = self.hops_frame()
        hops = frame["hop"].to_numpy()
        cmd = frame["k_l_cmd"].to_numpy()
        actual = frame["k_l_actual"].to_numpy()
        apex = frame["apex_m"].to_numpy()
        starts = [h for h, _, _ in sc.terrain().spells]
        out = []
        for i, h0 in enumerate(starts):
            h1 = starts[i + 1] - 1 if i + 1 < len(starts) else int(hops.max(initial=0))
            sel = (hops >= h0) & (hops <= h1)
            if not sel.any():
                continue
            g = sc.terrain().ground(h0)
            b, ties, _ = self.best[(float(g[0]), float(g[1]))]
            in_ties = np.array([any(abs(c - t) <= 1e-9 * c for t in ties) for c in cmd[sel]])
            choice = None
            for j in range(len(in_ties)):
                if in_ties[j:].all():
                    choice = int(hops[sel][j])
                    break
            prev = sc.k_l0 if i == 0 else cmd[hops == h0 - 1][0]
            seq = np.concatenate([[prev], cmd[sel]])
            changes = int(np.sum(seq[1:] != seq[:-1]))
            last = sel & (hops > h1 - sc.settle_hops)
            a_mean = float(np.nanmean(apex[last])) if last.any() else math.nan
            fixed = {}
            for k, res in self.fixed.items():
                fa = np.array([r["apex_m"] for r in res.hops if r["hop"] in set(hops[last])])
                fixed[k] = float(np.nanmean(fa)) if fa.size else math.nan
            good = {k: v for k, v in fixed.items() if not math.isnan(v)}
            bk = max(good, key=lambda k: good[k]) if good else math.nan
            settled = bool(np.all(np.abs(actual[last] - cmd[last]) <= 0.0021 * cmd[last]))
            out.append(
                SpellResult(
                    first_hop=h0,
                    last_hop=h1,
                    ground=(float(g[0]), float(g[1])),
                    best_k_l=b,
                    ties=tuple(ties),
                    choice_hop=choice,
                    changes=changes,
                    adaptive_apex_m=a_mean,
                    best_fixed_k_l=bk,
                    best_fixed_apex_m=good[bk] if good else math.nan,
                    bellows_settled=settled,
                )
            )
        return out

    def regret(self) -> dict:
        """Mean apex over the hops from the switch on (all hops without a switch): each fixed
        setting's minus the adaptive run's (positive: the fixed setting hopped higher)."""
        sc = self.scenario
        start = sc.at_hop or 1
        a = {r["hop"]: r["apex_m"] for r in self.adaptive.hops if r["hop"] >= start}
        mean_a = float(np.nanmean(list(a.values()))) if a else math.nan
        out = {"from_hop": start, "adaptive_apex_m": mean_a, "fixed": {}}
        for k, res in self.fixed.items():
            f = [r["apex_m"] for r in res.hops if r["hop"] in a]
            m = float(np.nanmean(f)) if f else math.nan
            out["fixed"][k] = {"apex_m": m, "regret_m": m - mean_a}
        return out

    # ------------------------------------------------------------------ outputs
    def summary_lines(self) -> list:
        sc = self.scenario
        lines = []
        sw = (
            f"; switch to ({sc.switch_to[0]:g}, {sc.switch_to[1]:g}) at hop {sc.at_hop}"
            if sc.switch_to
            else ""
        )
        tau = sc.loop_config().bellows_tau_s
        lines.append(
            f"{sc.physics} physics, d_l {sc.d_l:g} N s/m, E_in {sc.E_in:g} J, seed {sc.seed}, "
            f"bellows lag {tau:g} s; ground ({sc.ground[0]:g}, {sc.ground[1]:g}){sw}; "
            f"{sc.hops} hops from k_l {sc.k_l0:g} N/m"
        )
        lines.append(f"status: {self.adaptive.status}")
        changes = [
            (r["hop"], r["k_l_cmd"])
            for prev, r in zip([None, *self.adaptive.hops], self.adaptive.hops, strict=False)
            if prev is not None and r["k_l_cmd"] != prev["k_l_cmd"]
        ]
        text = ", ".join(f"{k:g} N/m from hop {h}" for h, k in changes) or "none"
        lines.append(f"stiffness changes commanded: {text}")
        for s in self.spells():
            m = s.met()
            ht = "never" if s.hops_to_choice is None else f"{s.hops_to_choice} hops"
            lines.append(
                f"ground ({s.ground[0]:g}, {s.ground[1]:g}), hops {s.first_hop}-{s.last_hop}: "
                f"simulator's best {s.best_k_l:g} (ties {', '.join(f'{k:g}' for k in s.ties)}); "
                f"best-or-tied held after {ht} [{_ok(m['choice'])}], {s.changes} change(s) "
                f"[{_ok(m['changes'])}]; last {sc.settle_hops} hops: adaptive "
                f"{s.adaptive_apex_m * 1e3:.3f} mm, best fixed {s.best_fixed_k_l:g} "
                f"{s.best_fixed_apex_m * 1e3:.3f} mm, shortfall {s.shortfall_m * 1e3:.3f} mm "
                f"[{_ok(m['settled_apex'])}]" + ("" if s.bellows_settled else " (bellows moving)")
            )
        reg = self.regret()
        lines.append(
            f"apex from hop {reg['from_hop']} on (mean): adaptive "
            f"{reg['adaptive_apex_m'] * 1e3:.3f} mm; "
            + "; ".join(
                f"fixed {k:g}: {v['apex_m'] * 1e3:.3f} mm (regret {v['regret_m'] * 1e3:+.3f} mm)"
                for k, v in reg["fixed"].items()
            )
        )
        return lines

    def summary(self) -> dict:
        """The numbers of :meth:`summary_lines`, for ``summary.json``."""
        sc = self.scenario
        return {
            "scenario": {
                "ground": list(sc.ground),
                "switch_to": list(sc.switch_to) if sc.switch_to else None,
                "at_hop": sc.at_hop,
                "hops": sc.hops,
                "settings": list(sc.settings),
                "physics": sc.physics,
                "d_l": sc.d_l,
                "E_in": sc.E_in,
                "k_l0": sc.k_l0,
                "seed": sc.seed,
                "noise_m": sc.noise_m,
                "bellows_tau_s": sc.loop_config().bellows_tau_s,
            },
            "status": self.adaptive.status,
            "spells": [
                {
                    "first_hop": s.first_hop,
                    "last_hop": s.last_hop,
                    "ground": list(s.ground),
                    "best_k_l": s.best_k_l,
                    "ties": list(s.ties),
                    "hops_to_choice": s.hops_to_choice,
                    "changes": s.changes,
                    "adaptive_apex_m": s.adaptive_apex_m,
                    "best_fixed_k_l": s.best_fixed_k_l,
                    "best_fixed_apex_m": s.best_fixed_apex_m,
                    "shortfall_m": s.shortfall_m,
                    "bellows_settled": s.bellows_settled,
                    "met": s.met(),
                }
                for s in self.spells()
            ],
            "regret": {
                **{k: v for k, v in self.regret().items() if k != "fixed"},
                "fixed": {f"{k:g}": v for k, v in self.regret()["fixed"].items()},
            },
            "timings_s": self.timings,
        }

    def plot(self, path) -> None:
        """``adapt.png``: apex (adaptive and every fixed setting), the estimates with their
        95 % bands against the truth, the stiffness commanded, actual and best; the switch
        marked."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        sc = self.scenario
        f = self.hops_frame()
        h = f["hop"].to_numpy()
        fig, axes = plt.subplots(4, 1, figsize=(8, 9), sharex=True, constrained_layout=True)
        ax = axes[0]
        for k in self.fixed:
            ax.plot(h, f[f"apex_fixed_{k:g}_m"] * 1e3, lw=0.9, alpha=0.7, label=f"fixed {k:g}")
        ax.plot(h, f["apex_m"] * 1e3, "k.-", lw=1.2, ms=3, label="adaptive")
        ax.set_ylabel("apex [mm]")
        ax.legend(loc="best", fontsize="small", ncol=2)
        good = f["est_status"] == "ok"
        for ax, name, unit in ((axes[1], "k_g", "N/m"), (axes[2], "d_g", "N s/m")):
            # as floats: a column of a run without a single estimate holds only None
            v, sd = (f[f"{name}{c}"].where(good).astype(float) for c in ("_est", "_sd"))
            ax.fill_between(h, v - 1.96 * sd, v + 1.96 * sd, alpha=0.3, step="mid", label="95 %")
            ax.plot(h, v, ".-", ms=3, lw=1, label="estimate")
            ax.plot(h, f[f"{name}_true"], "k--", lw=1, label="true")
            ax.set_ylabel(f"{name} [{unit}]")
            ax.legend(loc="best", fontsize="small")
        ax = axes[3]
        ax.step(h, f["k_l_cmd"], where="mid", lw=1.5, label="commanded")
        ax.plot(h, f["k_l_actual"], ".-", ms=3, lw=1, label="actual (bellows, at release)")
        ax.step(h, f["k_l_best"], "k--", where="mid", lw=1, label="best (simulator)")
        tied = [
            (hh, float(k))
            for hh, t in zip(h, f["k_l_ties"], strict=True)
            for k in t.split(";")
            if t
        ]
        if tied:
            ax.plot(
                *zip(*tied, strict=True),
                "s",
                color="0.6",
                ms=4,
                mfc="none",
                zorder=1,
                label="tied within 1 mm",
            )
        ax.set_ylabel("k_l [N/m]")
        ax.set_xlabel("hop")
        ax.legend(loc="best", fontsize="small")
        from matplotlib.ticker import MaxNLocator

        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        if sc.at_hop is not None:
            for a in axes:
                a.axvline(sc.at_hop - 0.5, color="r", lw=1, ls=":")
            axes[0].annotate(
                "ground switch",
                (sc.at_hop - 0.5, 1.0),
                xycoords=("data", "axes fraction"),
                color="r",
                fontsize="small",
                ha="left",
                va="top",
            )
        axes[0].set_title(
            f"hasta adapt: {sc.physics} physics, ground ({sc.ground[0]:g}, {sc.ground[1]:g})"
            + (
                f" -> ({sc.switch_to[0]:g}, {sc.switch_to[1]:g}) at hop {sc.at_hop}"
                if sc.switch_to
                else ""
            )
        )
        fig.savefig(path, format="png", dpi=110)
        plt.close(fig)


def _ok(value) -> str:
    return "n/a" if value is None else ("met" if value else "NOT met")


def _loop(sc: AdaptScenario, cfg, **kw) -> ClosedLoop:
    """The closed loop of ``cfg`` on the scenario's terrain; a robot and ground the plant cannot
    simulate at all (e.g. ``k_g = 1e300``) raise ``ValueError`` naming them (a failure during
    the run is the loop's status instead)."""
    from hasta_ctrl.sim.plant import PlantError

    try:
        return ClosedLoop(cfg, sc.terrain(), **kw)
    except PlantError as exc:
        raise ValueError(
            f"cannot simulate the robot (k_l {cfg.k_l0:g} N/m) on the ground "
            f"{sc.ground[0]:g} N/m, {sc.ground[1]:g} N s/m: {exc}"
        ) from None


def run_adapt(scenario: AdaptScenario, *, table=None, estimator_options=None, fixed=True):
    """Run the scenario (see the module docstring). ``table``: a prebuilt
    :class:`~hasta_ctrl.selector.ApexTable` for the scenario's settings, physics and leg (else
    one is built, a few seconds); ``estimator_options``: extra
    :class:`~hasta_ctrl.estimator.EstimatorConfig` fields; ``fixed``: also run every fixed
    setting."""
    from hasta_ctrl.estimator import EstimatorConfig
    from hasta_ctrl.selector import ApexTable, SelectorConfig, StiffnessSelector

    sc = scenario
    timings = {}
    t0 = time.process_time()
    if table is None:
        table = ApexTable.build(sc.settings, d_l=sc.d_l, E_in=sc.E_in, physics=sc.physics)
    elif (
        tuple(float(k) for k in table.settings) != tuple(sc.settings) or table.physics != sc.physics
    ):
        raise ValueError("the apex table is not for this scenario's settings and physics")
    timings["apex_table_cpu"] = time.process_time() - t0
    cfg = sc.loop_config()
    est = EstimatorConfig(
        k_l=cfg.k_l0,
        d_l=cfg.d_l,
        E_in=cfg.E_in,
        physics=sc.physics,
        noise_m=max(sc.noise_m, 1e-6),
        liftoff_delay_s=cfg.liftoff_delay_s,
        **(estimator_options or {}),
    )
    selector = StiffnessSelector(SelectorConfig(settings=tuple(sc.settings)), table)
    t0 = time.process_time()
    adaptive = _loop(sc, cfg, estimator=est, selector=selector).run(sc.hops)
    timings["adaptive_cpu"] = time.process_time() - t0
    results = {}
    if fixed:
        t0 = time.process_time()
        for k in sc.settings:
            results[float(k)] = _loop(sc, sc.loop_config(k_l0=k)).run(sc.hops)
        timings["fixed_cpu"] = time.process_time() - t0
    t0 = time.process_time()
    best = steady_best(
        sc.terrain().grounds, sc.settings, physics=sc.physics, d_l=sc.d_l, E_in=sc.E_in
    )
    timings["steady_best_cpu"] = time.process_time() - t0
    return AdaptReport(sc, adaptive, results, best, timings)
