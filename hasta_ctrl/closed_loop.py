"""The closed loop in simulation: the robot's hopping controller on a fixed tick grid driving the
exact plant (:class:`hasta_ctrl.sim.plant.Plant`), the sensor model with noise, the ground
estimator, the stiffness selector and the bellows' lag.

The timing, tick by tick, is stated in ``docs/closed-loop.md`` (the CAN bridge's lockstep run
reproduces it); in short, at tick ``k`` (``t_k = t_0 + k * period_s``):

1. the plant is advanced to ``t_k`` (every event in ``(t_{k-1}, t_k]`` exactly);
2. the bellows take one step of their lag (:class:`hasta_ctrl.bellows.Bellows`, ``k >= 1``);
   when the stiffness moved, ``Plant.set_leg(k_l=k(t_k), E_in=E_in)`` and the estimator's
   ``set_leg(k_l=k(t_k), t_s=t_k)``;
3. the sample: ``touch`` = the contact at ``t_k`` (after any event exactly at ``t_k``),
   ``leg_compression_m = l - (x_b - x_t) + noise_m * rng.standard_normal()`` (one draw per
   tick, ``rng = numpy.random.default_rng(seed)``);
4. the controller (robot physics): in flight, a rising touch edge (touch 1 after 0) releases
   the tendon at ``t_k`` and starts a hop; in stance, the first tick with
   ``t_k >= t_release + liftoff_delay_s - 1e-9`` retracts it (paper physics: the plant's own
   guards move the tendon; a hop starts at a rising touch edge);
5. a pending ground change for hop ``N`` is applied (``Plant.set_ground``) at the first tick of
   hop ``N - 1`` after its retraction at which the touch sensor reads 0;
6. the sample goes to the estimator; a stance summary with status ``ok`` goes to the selector
   (``StiffnessSelector.step(log_mean, log_cov, t_k)``); a changed setting becomes the bellows'
   setpoint (their first step towards it is at ``t_{k+1}``).

Usage::

    from hasta_ctrl.closed_loop import ClosedLoop, LoopConfig, Terrain

    loop = ClosedLoop(LoopConfig(seed=1), Terrain.switch((4420, 17.1), (2401.7, 71.4), 20),
                      estimator=..., selector=...)
    result = loop.run(hops=40)
    result.hops_frame()   # one row per hop (HOP_COLUMNS)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hasta_ctrl.bellows import BELLOWS_MOVING_TOLERANCE, BELLOWS_TAU_S, Bellows
from hasta_ctrl.params import RobotParams, require_number, table1

__all__ = [
    "Terrain",
    "LoopConfig",
    "LoopResult",
    "ClosedLoop",
    "HOP_COLUMNS",
    "DEFAULT_D_L",
    "DEFAULT_E_IN",
    "steady_best",
]

#: Table I's robot values: the leg damping of the paper's analysis and the experiments' E_in.
DEFAULT_D_L = float(table1()["defaults"]["d_l"])
DEFAULT_E_IN = float(table1()["experiment"]["E_in"])
#: The stiffness the robot starts with (the middle hardware setting).
DEFAULT_K_L0 = float(table1()["experiment"]["k_l"][1])

#: The columns of :meth:`LoopResult.hops_frame`, in this order.
HOP_COLUMNS = (
    "hop",
    "t_s",
    "t_end_s",
    "t_touchdown_s",
    "apex_m",
    "k_g_true",
    "d_g_true",
    "k_g_est",
    "d_g_est",
    "k_g_sd",
    "d_g_sd",
    "est_status",
    "change_detected",
    "k_l_cmd",
    "k_l_actual",
    "decision_k_l",
    "changed",
    "reason",
)

#: A run that sees no new hop for this long [s] ends (``status`` says why).
STUCK_S = 5.0


@dataclass(frozen=True)
class Terrain:
    """The ground per hop: ``spells`` is ``((first_hop, k_g, d_g), ...)`` in hop order, the
    first from hop 1 (a hop's ground is the one of the last spell that started at or before
    it)."""

    spells: tuple

    def __post_init__(self):
        spells = tuple((int(h), float(k), float(d)) for h, k, d in self.spells)
        if not spells or spells[0][0] != 1:
            raise ValueError("a terrain's first ground applies from hop 1")
        for (h0, *_), (h1, *_) in zip(spells, spells[1:], strict=False):
            if h1 <= h0:
                raise ValueError(f"terrain changes must be at increasing hops, got {h0} then {h1}")
        for h, k, d in spells:
            if not (math.isfinite(k) and k > 0 and math.isfinite(d) and d > 0):
                raise ValueError(
                    f"a ground needs k_g > 0 and d_g > 0, got ({k!r}, {d!r}) at hop {h}"
                )
        object.__setattr__(self, "spells", spells)

    @classmethod
    def switch(cls, ground, switch_to=None, at_hop: int | None = None) -> Terrain:
        """``ground`` ``(k_g, d_g)`` from hop 1, and ``switch_to`` from hop ``at_hop`` (>= 2)."""
        spells = [(1, *ground)]
        if switch_to is not None:
            if at_hop is None or at_hop < 2:
                raise ValueError(f"the ground switch needs a hop >= 2, got {at_hop!r}")
            spells.append((int(at_hop), *switch_to))
        return cls(tuple(spells))

    def ground(self, hop: int) -> tuple:
        g = self.spells[0]
        for s in self.spells:
            if s[0] <= hop:
                g = s
        return g[1], g[2]

    @property
    def grounds(self) -> tuple:
        return tuple(dict.fromkeys((k, d) for _, k, d in self.spells))


@dataclass(frozen=True)
class LoopConfig:
    """The simulated robot and its controller (SI units): ``physics`` (``"robot"``, the
    default, or ``"paper"``), the starting stiffness ``k_l0``, the leg damping ``d_l`` and
    energy input ``E_in`` (held constant: ``p = sqrt(2 E_in / k_l)`` follows ``k_l``), the
    release height ``h0``, the control period, the tendon's ``liftoff_delay_s``, the
    compression noise, the seed, the bellows' lag and band, the robot's mechanics;
    ``robot_guards`` (paper physics only): the paper's sticky stance with the robot's tendon
    timer (``SimOptions(robot_guards=True)``: retracted ``liftoff_delay_s`` after the
    touchdown), the paper physics of the CAN bridge's simulated robot."""

    physics: str = "robot"
    robot_guards: bool = False
    k_l0: float = DEFAULT_K_L0
    d_l: float = DEFAULT_D_L
    E_in: float = DEFAULT_E_IN
    h0: float = 0.05
    period_s: float = 0.001
    t0_s: float = 0.0
    liftoff_delay_s: float = 0.150
    noise_m: float = 3e-4
    seed: int = 0
    bellows_tau_s: float = BELLOWS_TAU_S
    bellows_tolerance: float = BELLOWS_MOVING_TOLERANCE
    robot: RobotParams = field(default_factory=RobotParams)

    def __post_init__(self):
        if self.physics not in ("robot", "paper"):
            raise ValueError(f"LoopConfig.physics must be 'robot' or 'paper', got {self.physics!r}")
        if not isinstance(self.robot_guards, bool):
            raise ValueError(f"LoopConfig.robot_guards must be a bool, got {self.robot_guards!r}")
        if self.robot_guards and self.physics != "paper":
            raise ValueError("LoopConfig.robot_guards applies to the paper physics only")
        for name in ("k_l0", "E_in", "h0", "period_s", "liftoff_delay_s", "bellows_tau_s"):
            require_number("LoopConfig", name, getattr(self, name))
        for name in ("d_l", "noise_m", "t0_s"):
            require_number("LoopConfig", name, getattr(self, name), allow_zero=True)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"LoopConfig.seed must be a non-negative integer, got {self.seed!r}")


@dataclass
class LoopResult:
    """A closed-loop run: one dict per hop (:data:`HOP_COLUMNS`), the samples (``t_s``,
    ``touch``, ``leg_compression_m``, the noise-free ``compression_true_m``, the bellows'
    ``k_l_actual``), every selector decision ``(t_s, Decision)``, the times of the ground
    changes, every stance summary ``(hop, StanceEstimate)``, and ``status`` (``ok`` or why the
    run ended early)."""

    config: LoopConfig
    terrain: Terrain
    hops: list
    samples: dict
    decisions: list
    switch_times_s: list
    estimates: list
    status: str
    plant_hops: list = field(default_factory=list)

    def hops_frame(self):
        import pandas as pd

        return pd.DataFrame(self.hops, columns=list(HOP_COLUMNS))

    def samples_frame(self):
        """The sensor log of the run (``t, touch, leg_compression_m`` first, as
        ``hasta estimate`` reads it) with the bellows' stiffness."""
        import pandas as pd

        s = self.samples
        return pd.DataFrame(
            {
                "t": s["t_s"],
                "touch": s["touch"].astype(int),
                "leg_compression_m": s["leg_compression_m"],
                "k_l_actual": s["k_l_actual"],
            }
        )


class ClosedLoop:
    """The simulated robot, its controller, and (optionally) the estimator and the selector.

    ``estimator``: an :class:`~hasta_ctrl.estimator.EstimatorConfig` whose leg is the loop's
    starting leg and whose physics and delay are the loop's (None: no estimation);
    ``selector``: a :class:`~hasta_ctrl.selector.StiffnessSelector` (None: the stiffness stays
    ``k_l0``); its ``current`` is set to ``k_l0`` if unset. ``plate_mass_kg`` (robot physics)
    is the plant's plate mass (the estimator assumes a massless plate).
    """

    def __init__(
        self,
        config: LoopConfig,
        terrain: Terrain,
        *,
        estimator=None,
        selector=None,
        plate_mass_kg: float = 0.0,
    ):
        from hasta_ctrl.params import GroundParams, HopParams, LegParams
        from hasta_ctrl.sim.plant import Plant
        from hasta_ctrl.sim.simulate import SimOptions

        self.config = cfg = config
        self.terrain = terrain
        k_g, d_g = terrain.ground(1)
        self._hp = HopParams(
            robot=cfg.robot,
            leg=LegParams(k_l=cfg.k_l0, d_l=cfg.d_l),
            ground=GroundParams(k_g, d_g),
            E_in=cfg.E_in,
            h0=cfg.h0,
        )
        self.robot_physics = cfg.physics == "robot"
        opts = SimOptions(
            physics=cfg.physics,
            robot_guards=cfg.robot_guards,
            liftoff_delay_s=cfg.liftoff_delay_s,
            plate_mass_kg=plate_mass_kg,
            toe_clearance=False,
        )
        self.plant = Plant(
            self._hp, opts, controller="external" if self.robot_physics else "builtin"
        )
        self.bellows = Bellows(
            cfg.k_l0, tau_s=cfg.bellows_tau_s, moving_tolerance=cfg.bellows_tolerance
        )
        self.rng = np.random.default_rng(cfg.seed)
        self.estimator = None
        if estimator is not None:
            from hasta_ctrl.estimator import GroundEstimator

            for name, want in (
                ("physics", cfg.physics),
                ("robot_guards", cfg.robot_guards),
                ("k_l", cfg.k_l0),
                ("d_l", cfg.d_l),
                ("E_in", cfg.E_in),
                ("liftoff_delay_s", cfg.liftoff_delay_s),
            ):
                if getattr(estimator, name) != want:
                    raise ValueError(
                        f"the estimator's {name} = {getattr(estimator, name)!r} is not the "
                        f"loop's {want!r}"
                    )
            self.estimator = GroundEstimator(estimator)
        if selector is not None and self.estimator is None:
            raise ValueError("a selector needs an estimator")
        self.selector = selector
        if selector is not None and selector.current is None:
            selector.current = float(cfg.k_l0)
        self.k = 0
        self.t = cfg.t0_s
        if cfg.t0_s != 0.0:
            self.plant.advance_to(cfg.t0_s)
        self.hop = 0
        self.in_stance = False  # the controller's phase (robot physics): the tendon released
        self.t_release = math.nan
        self.last_touch = False
        self.retracted_hop = 0  # the last hop whose tendon was retracted
        self.rows: list = []
        self.decisions: list = []
        self.estimates: list = []
        self.switch_times: list = []
        self._next_spell = 1
        self._t_last_hop = cfg.t0_s
        self._t_touchdown = math.nan
        self._samples = {
            k: [] for k in ("t_s", "touch", "leg_compression_m", "compression_true_m", "k_l_actual")
        }
        self.status = "ok"

    # ------------------------------------------------------------------------- a tick
    def tick(self) -> None:
        """One control period at ``t_k = t_0 + k * period_s`` (see the module docstring)."""
        cfg = self.config
        plant = self.plant
        t = cfg.t0_s + self.k * cfg.period_s
        for e in plant.advance_to(t).events:
            if e.kind == "touchdown":
                self._t_touchdown = e.t_s
        if self.k > 0 and self.bellows.step(cfg.period_s):
            plant.set_leg(k_l=self.bellows.k_l, E_in=cfg.E_in)
            if self.estimator is not None:
                self.estimator.set_leg(k_l=self.bellows.k_l, t_s=t)
        touch = plant.contact
        c_true = plant.leg_compression_m
        c = c_true + cfg.noise_m * float(self.rng.standard_normal())
        rising = touch and not self.last_touch
        if self.robot_physics:
            if not self.in_stance and rising:
                plant.release()
                self._start_hop(t)
                self.in_stance = True
                self.t_release = t
            elif self.in_stance and t >= self.t_release + cfg.liftoff_delay_s - 1e-9:
                plant.retract()
                self.in_stance = False
                self.retracted_hop = self.hop
        else:  # the plant's own guards: a hop starts at a sensed touchdown
            if rising:
                self._start_hop(t)
            if self.last_touch and not touch:
                self.retracted_hop = self.hop
        self.last_touch = touch
        spells = self.terrain.spells
        if (
            self._next_spell < len(spells)
            and self.hop == spells[self._next_spell][0] - 1
            and self.retracted_hop == self.hop
            and not touch
        ):
            _, k_g, d_g = spells[self._next_spell]
            plant.set_ground(k_g=k_g, d_g=d_g)
            self.switch_times.append(t)
            self._next_spell += 1
        s = self._samples
        s["t_s"].append(t)
        s["touch"].append(touch)
        s["leg_compression_m"].append(c)
        s["compression_true_m"].append(c_true)
        s["k_l_actual"].append(self.bellows.k_l)
        if self.estimator is not None:
            est = self.estimator.update((t, touch, c))
            if est is not None:
                self._on_estimate(t, est)
        self.t = t
        self.k += 1

    def set_leg_now(self, k_l: float) -> None:
        """An instant leg change at the current tick, bypassing the bellows (a synthetic log's
        leg per spell): the plant, the bellows' stiffness and setpoint, and the estimator."""
        self.plant.set_leg(k_l=k_l, E_in=self.config.E_in)
        self.bellows.k_l = self.bellows.target = float(k_l)
        if self.estimator is not None:
            self.estimator.set_leg(k_l=k_l, t_s=self.t)

    def _start_hop(self, t: float) -> None:
        if self.rows:
            self.rows[-1]["t_end_s"] = t
        self.hop += 1
        self._t_last_hop = t
        k_g, d_g = self.plant.params.ground.k_g, self.plant.params.ground.d_g
        self.rows.append(
            {
                "hop": self.hop,
                "t_s": t,
                "t_end_s": math.nan,
                "t_touchdown_s": self._t_touchdown,
                "apex_m": math.nan,
                "k_g_true": k_g,
                "d_g_true": d_g,
                "k_g_est": math.nan,
                "d_g_est": math.nan,
                "k_g_sd": math.nan,
                "d_g_sd": math.nan,
                "est_status": "",
                "change_detected": 0,
                "k_l_cmd": self.bellows.target,
                "k_l_actual": self.bellows.k_l,
                "decision_k_l": math.nan,
                "changed": 0,
                "reason": "",
            }
        )

    def _on_estimate(self, t: float, est) -> None:
        self.estimates.append((self.hop, est))
        if self.rows:
            row = self.rows[-1]
            row.update(
                k_g_est=est.k_g,
                d_g_est=est.d_g,
                k_g_sd=est.k_g_sd,
                d_g_sd=est.d_g_sd,
                est_status=est.status,
                change_detected=int(est.change),
            )
        if self.selector is None or est.status != "ok":
            return
        d = self.selector.step(est.log_mean, est.log_cov, t)
        self.decisions.append((t, d))
        if self.rows:
            self.rows[-1].update(decision_k_l=d.k_l, changed=int(d.changed), reason=d.reason)
        if d.changed:
            self.bellows.set_target(d.k_l)

    # -------------------------------------------------------------------------- a run
    def run(self, hops: int) -> LoopResult:
        """Tick until ``hops`` hops are complete (and their apexes known), or the robot stops
        hopping (``status``)."""
        from hasta_ctrl.sim.plant import PlantError

        if isinstance(hops, bool) or not isinstance(hops, int) or hops < 1:
            raise ValueError(f"hops must be a positive integer, got {hops!r}")
        try:
            while not (self.hop > hops and len(self.plant.hops) > hops):
                self.tick()
                if self.t - self._t_last_hop > STUCK_S:
                    self.status = (
                        f"no new hop for {STUCK_S:g} s after t = {self._t_last_hop:.3f} s "
                        + (
                            "(the toe stays on the plate)"
                            if self.plant.contact
                            else "(no touchdown)"
                        )
                    )
                    break
        except PlantError as exc:
            self.status = f"the plant stopped: {exc}"
        return self.result(hops)

    def result(self, hops: int | None = None) -> LoopResult:
        """The run so far (the first ``hops`` complete hops)."""
        rows = [dict(r) for r in self.rows if not math.isnan(r["t_end_s"])]
        if hops is not None:
            rows = rows[:hops]
        apex = _hop_apexes(self.rows, self.plant.hops, paper=not self.robot_physics)
        for r in rows:
            r["apex_m"] = apex.get(r["hop"], math.nan)
        samples = {k: np.asarray(v) for k, v in self._samples.items()}
        return LoopResult(
            config=self.config,
            terrain=self.terrain,
            hops=rows,
            samples=samples,
            decisions=list(self.decisions),
            switch_times_s=list(self.switch_times),
            estimates=list(self.estimates),
            status=self.status,
            plant_hops=list(self.plant.hops),
        )


def _hop_apexes(rows, records, *, paper: bool = False) -> dict:
    """Each complete hop's apex. Robot physics: the highest of the plant's hop records from the
    touchdown that started it to the next hop's. (Usually one record; a contact that breaks and
    closes again within a tick after a retraction is a touchdown to the plant but not to the
    sensor, and splits the hop into two records.) Paper physics: the apex of the flight after
    the hop's stance, i.e. of the plant's records whose touchdown (the one inside a paper
    record, after its flight) is the next hop's (up to the one after it)."""
    out = {}
    starts = [r["t_touchdown_s"] for r in rows] + [math.inf]
    shift = 1 if paper else 0
    for i, r in enumerate(rows[:-1]):
        lo, hi = starts[i + shift], starts[i + 1 + shift]
        inside = [h.apex_m for h in records if h.index > 0 and lo <= h.t_touchdown_s < hi]
        if inside and math.isfinite(starts[i]) and math.isfinite(lo):
            out[r["hop"]] = max(inside)
    return out


def steady_best(
    grounds,
    settings,
    *,
    physics: str,
    d_l: float,
    E_in: float,
    tie_m=None,
    robot_guards: bool = False,
):
    """The best setting per ground from the exact simulator's steady state (``docs/model.md``:
    the highest steady apex among ``ok`` runs, legs within ``tie_m`` (1 mm) tied), with
    ``SimOptions(physics=physics, robot_guards=robot_guards)`` (the latter for the paper
    physics only). Returns ``{(k_g, d_g): (best_k_l, ties, {k_l: apex_m or NaN})}``
    (``best_k_l`` NaN when no setting hops). The one definition of "best setting" that
    ``hasta adapt`` and the CAN bridge's ``lockstep_hops`` share."""
    from hasta_ctrl.params import ParamBatch
    from hasta_ctrl.sim.simulate import SimOptions, simulate
    from hasta_ctrl.study.sweep import TIE_M

    tie_m = TIE_M if tie_m is None else tie_m
    grounds = list(dict.fromkeys((float(k), float(d)) for k, d in grounds))
    settings = [float(k) for k in settings]
    kk = np.repeat(settings, len(grounds))
    gg = np.tile(np.arange(len(grounds)), len(settings))
    batch = ParamBatch.from_arrays(
        k_l=kk,
        d_l=d_l,
        E_in=E_in,
        k_g=np.array([grounds[i][0] for i in gg]),
        d_g=np.array([grounds[i][1] for i in gg]),
    )
    r = simulate(batch, SimOptions(physics=physics, robot_guards=robot_guards, toe_clearance=False))
    out = {}
    for i, g in enumerate(grounds):
        apex = {}
        for j in np.flatnonzero(gg == i):
            apex[float(kk[j])] = float(r.apex_m[j]) if r.status[j] == "ok" else math.nan
        good = {k: a for k, a in apex.items() if not math.isnan(a)}
        if not good:
            out[g] = (math.nan, (), apex)
            continue
        best = max(good, key=lambda k: good[k])
        ties = tuple(k for k in settings if k in good and good[k] >= good[best] - tie_m)
        out[g] = (best, ties, apex)
    return out
