"""Synthetic sensor logs: an exact simulated run, sampled through the sensor model.

The physics is pluggable (:class:`Physics`): anything that runs hops exactly from a flight
state and returns the phases it went through (:class:`Segment`, each with the exact state at
any time inside it). :class:`PaperPhysics` is the paper's model (``docs/model.md``), solved with
the simulator's own closed-form phases and certified guard searches. :class:`RobotPhysics`
(contact and tendon as separate modes, the relaxing plate) samples itself: it is the plant
(:class:`hasta_ctrl.sim.plant.Plant`) driven by the robot's own controller on the sample grid
(:mod:`hasta_ctrl.closed_loop`: release at the touch-onset sample, retraction at the first sample
``liftoff_delay_s`` later), so a robot-physics log is what the robot itself would record.

The sensor model (``docs/estimator.md``): samples at ``rate_hz`` on the grid ``t_j = j / rate``
(robot physics: the control grid ``t_k = k * (1 / rate)``); ``touch`` = 1 while the toe is in
contact, ``leg_compression_m = l - (x_b - x_t)`` plus Gaussian noise of standard deviation
``noise_m`` (0.3 mm by default). A terrain change happens between two hops: the next ground is
simulated from the exact state at the end of the last stance on the old one (paper physics: its
lift-off; robot physics: the first sample after its retraction with the toe in the air), so the
run is continuous across the change.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from hasta_ctrl.params import GroundParams, HopParams, ParamBatch

__all__ = [
    "Segment",
    "HopRecord",
    "PhysicsRun",
    "Physics",
    "PaperPhysics",
    "RobotPhysics",
    "GroundSpell",
    "SyntheticLog",
    "sample_segments",
    "synthetic_log",
]


@dataclass(frozen=True)
class Segment:
    """One phase of a run: ``t0_s <= t < t1_s``, ``contact`` (the toe on the ground), and
    ``states(t)`` giving the exact state rows ``[x_b, v_b, x_t, v_t]`` at absolute times."""

    t0_s: float
    t1_s: float
    contact: bool
    phase: object  # hasta_ctrl.sim.modal.Phase of one run

    def states(self, t: np.ndarray) -> np.ndarray:
        s = (np.asarray(t, dtype=float) - self.t0_s)[None, :]
        return self.phase.states(s)[0]


@dataclass(frozen=True)
class HopRecord:
    """Truth of one hop (a flight and the stance after it): touchdown and lift-off times [s],
    the flight's apex [m] (max ``x_b`` minus ``l``) and the ground of that stance."""

    t_touchdown_s: float
    t_liftoff_s: float
    apex_m: float
    k_g: float
    d_g: float


@dataclass(frozen=True)
class PhysicsRun:
    """What :meth:`Physics.run` returns: the segments in time order, the hops, the state and
    time at the end (a lift-off: the toe in the air) and a status (``ok`` or a failure)."""

    segments: list
    hops: list
    z_end: np.ndarray
    t_end_s: float
    status: str


class Physics(Protocol):
    """A simulated robot that :func:`synthetic_log` can sample."""

    def release_state(self, params: HopParams) -> np.ndarray:
        """The start state (released from rest, in flight)."""

    def run(self, params: HopParams, z0: np.ndarray, t0_s: float, n_hops: int) -> PhysicsRun:
        """``n_hops`` hops (flight, then stance) exactly, from flight state ``z0`` at ``t0_s``."""


@dataclass(frozen=True)
class PaperPhysics:
    """The paper's hybrid model, one run, hop by hop (the simulator's closed-form phases and
    certified guard searches). ``robot_guards``: lift-off ``liftoff_delay_s`` after touchdown
    instead of the leg-length guard (the simulator's ``SimOptions(robot_guards=True)``)."""

    robot_guards: bool = False
    liftoff_delay_s: float = 0.150
    stance_limit_s: float = 1.0
    flight_limit_s: float = 10.0

    def release_state(self, params: HopParams) -> np.ndarray:
        from hasta_ctrl.sim.simulate import release_state

        batch = ParamBatch.from_params(params)
        return release_state(batch, self._bases(params)[0])[0]

    @staticmethod
    def _bases(params: HopParams):
        from hasta_ctrl.model import affine_matrices, theta_from_params
        from hasta_ctrl.sim.modal import FlightBasis, StanceBasis

        A_f, b_f, A_s, b_s = affine_matrices(theta_from_params(params)[None, :])
        r = params.robot
        flight = FlightBasis(A_f, b_f, np.array([r.m_b]), np.array([r.m_t]))
        stance = StanceBasis(A_s, b_s)
        if not (flight.ok[0] and stance.ok[0]):
            raise ValueError(f"cannot solve the modes of {params}: {flight.reason[0]}")
        return flight, stance

    def run(self, params: HopParams, z0, t0_s: float, n_hops: int) -> PhysicsRun:
        from hasta_ctrl.sim.events import first_crossing, maximum_on_interval

        flight, stance = self._bases(params)
        idx = np.zeros(1, dtype=int)
        z = np.asarray(z0, dtype=float).reshape(1, 4)
        t = float(t0_s)
        l = params.robot.l
        segments, hops = [], []
        zero = np.zeros(1)
        for _ in range(n_hops):
            fl = flight.start(idx, z)
            T, found, stuck = first_crossing(
                fl.functional(np.array([0.0, 0.0, 1.0, 0.0])),
                zero,
                np.array([self.flight_limit_s]),
                -1,
            )
            if not found[0] or stuck[0]:
                return PhysicsRun(segments, hops, z[0], t, "no_touchdown")
            best, _ = maximum_on_interval(
                fl.functional(np.array([1.0, 0.0, 0.0, 0.0])),
                fl.functional(np.array([0.0, 1.0, 0.0, 0.0])),
                T,
            )
            segments.append(Segment(t, t + float(T[0]), False, fl))
            t_td = t + float(T[0])
            z = fl.state(T)
            st = stance.start(idx, z)
            if self.robot_guards:
                T_s = np.array([self.liftoff_delay_s])
            else:
                T_s, lifted, stuck = first_crossing(
                    st.functional(np.array([1.0, 0.0, -1.0, 0.0]), -l),
                    zero,
                    np.array([self.stance_limit_s]),
                    +1,
                )
                if not lifted[0] or stuck[0]:
                    segments.append(Segment(t_td, t_td + self.stance_limit_s, True, st))
                    return PhysicsRun(segments, hops, st.state(np.array([1.0]))[0], t, "no_liftoff")
            segments.append(Segment(t_td, t_td + float(T_s[0]), True, st))
            z = st.state(T_s)
            t = t_td + float(T_s[0])
            g = params.ground
            hops.append(HopRecord(t_td, t, float(best[0]) - l, g.k_g, g.d_g))
        return PhysicsRun(segments, hops, z[0], t, "ok")


@dataclass(frozen=True)
class RobotPhysics:
    """The robot physics (``docs/model.md``) as the robot runs it: the plant with the robot's
    controller on the sample grid (:class:`hasta_ctrl.closed_loop.ClosedLoop` without estimator
    or selector, the leg fixed per spell), ``liftoff_delay_s`` the tendon's timer,
    ``plate_mass_kg`` the plate's mass (0: massless, what the estimator models). A spell's
    ``hops`` counts its stances (touchdowns); a spell's leg, if given, is set at the change
    (instantly, not through the bellows). Its hop records, one per sensed touchdown (the
    controller's hops): the plant's touchdown, its first contact end (``t_liftoff_s``), the apex
    (from this touchdown to the next) and the ground; the log ends at the sample that closes the
    last stance, whose record has no apex (it comes after the end)."""

    liftoff_delay_s: float = 0.150
    plate_mass_kg: float = 0.0
    robot_guards = None  # (the paper physics' option; recorded in SyntheticLog.meta)

    def sampled_run(self, spells, params, *, rate_hz: float, noise_m: float, seed):
        """Run ``spells`` (:class:`GroundSpell`, with ``params(spell)`` their HopParams) and
        sample every control tick: ``(t_s, touch, noisy, exact, hops, switches, status)``."""
        from hasta_ctrl.closed_loop import ClosedLoop, LoopConfig, Terrain

        first = params(spells[0])
        starts, total = [], 0
        for sp in spells:
            starts.append(total + 1)
            total += sp.hops
        terrain = Terrain(tuple((h, sp.k_g, sp.d_g) for h, sp in zip(starts, spells, strict=True)))
        cfg = LoopConfig(
            physics="robot",
            k_l0=first.leg.k_l,
            d_l=first.leg.d_l,
            E_in=first.E_in,
            h0=first.h0,
            period_s=1.0 / rate_hz,
            liftoff_delay_s=self.liftoff_delay_s,
            noise_m=noise_m,
            seed=0 if seed is None else int(seed),
            robot=first.robot,
        )
        loop = ClosedLoop(cfg, terrain, plate_mass_kg=self.plate_mass_kg)
        from hasta_ctrl.closed_loop import STUCK_S
        from hasta_ctrl.sim.plant import PlantError

        status = "ok"
        n_switch = 0
        try:
            while True:
                loop.tick()
                if len(loop.switch_times) > n_switch:  # a new spell: its leg, if any
                    n_switch = len(loop.switch_times)
                    hp = params(spells[n_switch])
                    if hp.leg.k_l != loop.plant.params.leg.k_l:
                        loop.set_leg_now(hp.leg.k_l)
                if loop.hop == total and loop.retracted_hop == total and not loop.last_touch:
                    break
                if loop.t - loop._t_last_hop > STUCK_S:
                    status = "no_liftoff" if loop.plant.contact else "no_touchdown"
                    break
        except PlantError as exc:
            status = f"plant stopped: {exc}"
        res = loop.result()
        s = res.samples
        from hasta_ctrl.closed_loop import _hop_apexes

        apex = _hop_apexes(loop.rows, res.plant_hops)
        lift = {h.t_touchdown_s: h.values["t_liftoff_s"] for h in res.plant_hops}
        hops = [
            HopRecord(
                r["t_touchdown_s"],
                lift.get(r["t_touchdown_s"], math.nan),
                apex.get(r["hop"], math.nan),
                r["k_g_true"],
                r["d_g_true"],
            )
            for r in loop.rows[:total]
        ]
        return (
            s["t_s"],
            s["touch"].astype(bool),
            s["leg_compression_m"],
            s["compression_true_m"],
            hops,
            list(res.switch_times_s),
            status,
        )


@dataclass(frozen=True)
class GroundSpell:
    """``hops`` consecutive hops on the ground ``(k_g, d_g)``; ``k_l`` [N/m], if given, is the
    leg stiffness during this spell (the pre-compression follows it), else the log's ``k_l``."""

    k_g: float
    d_g: float
    hops: int
    k_l: float | None = None


@dataclass(frozen=True)
class SyntheticLog:
    """A generated log: the samples (``t_s``, ``touch`` 0/1, ``leg_compression_m``), the noise-free
    compression, and the truth: per hop (:class:`HopRecord`, hop 0 is the release hop), the
    times of the ground changes (the lift-off after which the new ground applies) and the run's
    status."""

    t_s: np.ndarray
    touch: np.ndarray
    leg_compression_m: np.ndarray
    compression_true_m: np.ndarray
    hops: list
    switch_times_s: list
    status: str
    params: HopParams
    noise_m: float
    rate_hz: float
    meta: dict = field(default_factory=dict)

    def to_frame(self):
        """The log as a table with the sensor-log columns ``t, touch, leg_compression_m``."""
        import pandas as pd

        return pd.DataFrame(
            {
                "t": self.t_s,
                "touch": self.touch.astype(int),
                "leg_compression_m": self.leg_compression_m,
            }
        )

    def truth_frame(self):
        """One row per hop: ``hop, t_touchdown_s, t_liftoff_s, apex_m, k_g, d_g``."""
        import pandas as pd

        return pd.DataFrame(
            {
                "hop": np.arange(len(self.hops)),
                "t_touchdown_s": [h.t_touchdown_s for h in self.hops],
                "t_liftoff_s": [h.t_liftoff_s for h in self.hops],
                "apex_m": [h.apex_m for h in self.hops],
                "k_g": [h.k_g for h in self.hops],
                "d_g": [h.d_g for h in self.hops],
            }
        )

    def sensor_log(self):
        """The samples as a validated :class:`hasta_ctrl.sensorlog.SensorLog`."""
        from hasta_ctrl.sensorlog import validate_arrays

        return validate_arrays(self.t_s, self.touch, self.leg_compression_m, source="<synthetic>")


def sample_segments(segments, *, l: float, rate_hz: float, noise_m: float, rng):
    """The sensor model on exact segments (any :class:`Physics`): samples on the grid
    ``t_j = j / rate_hz`` from the first segment's start to the last one's end, ``touch`` =
    the segment's contact, ``leg_compression_m = l - (x_b - x_t)`` plus ``N(0, noise_m^2)``
    from ``rng`` (a ``numpy.random.Generator``; unused when ``noise_m`` is 0). Returns
    ``(t_s, touch, noisy, exact)`` arrays; a closed loop can call it hop by hop on the segments
    of each hop."""
    if not segments:
        empty = np.zeros(0)
        return empty, np.zeros(0, dtype=bool), empty, empty
    j_first = math.ceil(segments[0].t0_s * rate_hz - 1e-9)
    j_end = math.ceil(segments[-1].t1_s * rate_hz - 1e-9)
    n = max(j_end - j_first, 0)
    t_s = (j_first + np.arange(n)) / rate_hz
    touch = np.zeros(n, dtype=bool)
    comp = np.full(n, np.nan)
    for seg in segments:
        j0 = math.ceil(seg.t0_s * rate_hz - 1e-9) - j_first
        j1 = min(math.ceil(seg.t1_s * rate_hz - 1e-9) - j_first, n)
        if j1 <= j0:
            continue
        states = seg.states(t_s[j0:j1])
        touch[j0:j1] = seg.contact
        comp[j0:j1] = l - (states[:, 0] - states[:, 2])
    noisy = comp + noise_m * rng.standard_normal(n) if noise_m > 0 else comp.copy()
    return t_s, touch, noisy, comp


def synthetic_log(
    spells,
    *,
    k_l: float,
    d_l: float,
    E_in: float,
    h0: float = 0.05,
    rate_hz: float = 1000.0,
    noise_m: float = 3e-4,
    seed: int | None = 0,
    physics: Physics | None = None,
    robot=None,
) -> SyntheticLog:
    """Simulate a run released from rest (toe at ``h0``) over the ground spells in order and
    sample it. ``spells``: :class:`GroundSpell` objects or ``(k_g, d_g, hops)`` tuples; the
    first spell's first hop is the release hop (hop 0), so ``spells[0].hops`` counts it.
    ``physics`` defaults to :class:`PaperPhysics` (``PaperPhysics(robot_guards=True)`` for the
    robot's guards; :class:`RobotPhysics` for the robot physics, where a spell's ``hops`` counts
    its stances). Deterministic for a given ``seed``.
    """
    from hasta_ctrl.params import LegParams, RobotParams

    physics = physics or PaperPhysics()
    spells = [s if isinstance(s, GroundSpell) else GroundSpell(*s) for s in spells]
    if not spells:
        raise ValueError("synthetic_log needs at least one ground spell")
    for s in spells:
        if isinstance(s.hops, bool) or not isinstance(s.hops, int) or s.hops < 1:
            raise ValueError(
                f"a ground spell needs a positive whole number of hops, got {s.hops!r}"
            )
    if not (isinstance(rate_hz, int | float) and math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be a positive number, got {rate_hz!r}")
    if not (isinstance(noise_m, int | float) and math.isfinite(noise_m) and noise_m >= 0):
        raise ValueError(f"noise_m must be a non-negative number, got {noise_m!r}")
    robot = robot or RobotParams()

    def hp(s: GroundSpell) -> HopParams:
        leg = LegParams(k_l=s.k_l if s.k_l is not None else k_l, d_l=d_l)
        return HopParams(robot=robot, leg=leg, ground=GroundParams(s.k_g, s.d_g), E_in=E_in, h0=h0)

    if hasattr(physics, "sampled_run"):  # a physics that samples itself (the robot's)
        t_s, touch, noisy, comp, hops, switches, status = physics.sampled_run(
            spells, hp, rate_hz=float(rate_hz), noise_m=float(noise_m), seed=seed
        )
        meta = {"physics": "robot", "robot_guards": None}
    else:
        z = physics.release_state(hp(spells[0]))
        t = 0.0
        segments, hops, switches = [], [], []
        status = "ok"
        for i, s in enumerate(spells):
            if i:
                switches.append(t)
            run = physics.run(hp(s), z, t, s.hops)
            segments += run.segments
            hops += run.hops
            z, t, status = run.z_end, run.t_end_s, run.status
            if status != "ok":
                break
        rng = np.random.default_rng(seed)
        t_s, touch, noisy, comp = sample_segments(
            segments, l=robot.l, rate_hz=rate_hz, noise_m=noise_m, rng=rng
        )
        meta = {"physics": "paper", "robot_guards": getattr(physics, "robot_guards", None)}
    return SyntheticLog(
        t_s=t_s,
        touch=touch,
        leg_compression_m=noisy,
        compression_true_m=comp,
        hops=hops,
        switch_times_s=switches,
        status=status,
        params=hp(spells[0]),
        noise_m=float(noise_m),
        rate_hz=float(rate_hz),
        meta=meta,
    )
