"""The simulated robot's physics: the exact single-run plant (``hasta_ctrl.sim.plant.Plant``)
behind the physics seam (:class:`firmware_bridge.sim.physics.Physics`).

:class:`PlantPhysics` is what the simulated robot runs by default: the robot physics (contact and
tendon as separate modes, ``docs/model.md``) with an external controller, so the tendon moves
exactly when the emulated moteus controller takes a release or retract command, and the leg is
the bellows' stiffness of the moment (``set_leg`` once per tick while they move). The paper
physics is an option (``physics="paper"``, with the robot's schedule ``robot_guards``): its
tendon is the plant's own (released at the exact touchdown, retracted 150 ms later), so the
commands are recorded but move nothing; the bellows still set the leg.

The drop. The robot hangs at rest, toe at ``h0``, until the controller first holds the
pre-compression (the first ``retract()``); the plant starts then (its time 0, the release of
``docs/plant.md``), with the leg of that moment. The robot's time ``t`` and the plant's time
``tau`` are tied by ``tau = n / rate`` for the robot's tick ``n`` ticks after the drop (the
1 kHz grid of ``hasta adapt``, ``tau_n = n / 1000``). :attr:`running` says whether the plant
has started; before, :meth:`state` is the hanging robot (the plant's starting state).

Ground changes (``switches``): the ground emulator's profile changes between hops while the toe
is in the air, on the robot's tick grid, exactly as ``hasta adapt`` does it
(``docs/closed-loop.md``, step 5): a switch "at hop N" (``GroundSwitch(N, k_g, d_g)``) is
applied at the first tick of hop ``N - 1`` at or after its retraction at which the toe is off the
plate (the touch sensor reads 0): at the end of ``advance_to`` to that tick, or at the
retraction itself when the toe is already in the air. Hops are counted as the controller counts
them: with the robot physics a hop starts at each release of the tendon (the controller releases
at a rising touch edge), with the paper physics at each rising edge of the contact sampled on the
ticks, its "retraction" the first tick without contact after it. ``N = 1`` is the ground from the
drop on.

Events come back in the robot's time: ``contact_start`` (a touchdown or a bounce) and
``contact_end`` (:class:`~firmware_bridge.sim.physics.PhysicsEvent`); :attr:`events` keeps the
plant's own kinds (``touchdown``, ``contact_start``, ``contact_end``; ``release`` and
``retract`` when the tendon switched, by a command or, paper physics, by the plant; ``drop``)
and :attr:`hops` the plant's hop records (apex, touchdown time, the ground under the
touchdown).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from firmware_bridge.sim.physics import PhysicsCommand, PhysicsError, PhysicsEvent, PhysicsState

__all__ = ["GroundSwitch", "PlantHop", "PlantPhysics", "PlantTruth"]


@dataclass(frozen=True)
class GroundSwitch:
    """The ground becomes ``(k_g, d_g)`` [N/m, N s/m] in the flight before touchdown ``hop``."""

    hop: int
    k_g: float
    d_g: float

    def __post_init__(self):
        if isinstance(self.hop, bool) or not isinstance(self.hop, int) or self.hop < 1:
            raise ValueError(f"a ground switch's hop must be an integer >= 1, got {self.hop!r}")
        for name in ("k_g", "d_g"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"a ground switch's {name} must be a positive number, got {v!r}")


@dataclass(frozen=True)
class PlantHop:
    """One hop of the plant (truth): ``hop`` (0: the drop to the first touchdown), its apex
    [m] (docs/model.md), the touchdown that starts it in the robot's time ``t_touchdown_s``
    (NaN for hop 0) and the ground ``(k_g, d_g)`` under that touchdown."""

    hop: int
    apex_m: float
    t_touchdown_s: float
    k_g: float
    d_g: float


@dataclass(frozen=True)
class PlantTruth:
    """What a finished run's plant knew (the truth :func:`firmware_bridge.session.hop_table`
    needs), as a record that crosses processes (:meth:`to_json` / :meth:`from_json`): the tick,
    the drop's time, the touchdowns ``(t, k_g, d_g, k_l)``, the hops, the plant's events
    ``(t, kind)`` and the ground changes ``(t, k_g, d_g)``, all in the robot's time."""

    tick_s: float
    t_drop: float
    touchdowns: tuple
    hops: tuple
    events: tuple
    ground_changes: tuple

    @classmethod
    def of(cls, phys: PlantPhysics) -> PlantTruth:
        return cls(
            phys.tick_s,
            phys.t_drop,
            tuple(tuple(td) for td in phys.touchdowns),
            tuple(phys.hops),
            tuple(phys.events),
            tuple(phys.ground_changes),
        )

    @property
    def running(self) -> bool:
        return math.isfinite(self.t_drop)

    def to_json(self) -> dict:
        return {
            "tick_s": self.tick_s,
            "t_drop": self.t_drop,
            "touchdowns": [list(td) for td in self.touchdowns],
            "hops": [[h.hop, h.apex_m, h.t_touchdown_s, h.k_g, h.d_g] for h in self.hops],
            "events": [list(e) for e in self.events],
            "ground_changes": [list(g) for g in self.ground_changes],
        }

    @classmethod
    def from_json(cls, d: dict) -> PlantTruth:
        return cls(
            float(d["tick_s"]),
            float(d["t_drop"]),
            tuple(tuple(td) for td in d["touchdowns"]),
            tuple(PlantHop(int(h[0]), *map(float, h[1:])) for h in d["hops"]),
            tuple((float(t), str(k)) for t, k in d["events"]),
            tuple(tuple(g) for g in d["ground_changes"]),
        )


class PlantPhysics:
    """The plant behind the physics seam (module docstring).

    ``params``: a :class:`~hasta_ctrl.params.HopParams` (leg, ground, ``E_in``, ``h0``);
    ``physics``: ``"robot"`` (default) or ``"paper"``; ``switches``: :class:`GroundSwitch` es;
    ``tick_s``: the robot's tick (the plant's time grid); ``options``: a
    :class:`~hasta_ctrl.sim.simulate.SimOptions` (default: the physics' own, with
    ``robot_guards`` for the paper physics).
    """

    def __init__(
        self,
        params,
        *,
        physics: str = "robot",
        switches=(),
        tick_s: float = 0.001,
        options=None,
    ):
        from hasta_ctrl.params import HopParams
        from hasta_ctrl.sim.simulate import SimOptions

        if not isinstance(params, HopParams):
            raise ValueError(f"params must be a HopParams, got {type(params).__name__}")
        if physics not in ("robot", "paper"):
            raise ValueError(f"physics must be 'robot' or 'paper', got {physics!r}")
        if not (math.isfinite(tick_s) and tick_s > 0):
            raise ValueError(f"tick_s must be a positive number, got {tick_s!r}")
        if options is None:
            options = (
                SimOptions(physics="robot")
                if physics == "robot"
                else SimOptions(physics="paper", robot_guards=True)
            )
        elif options.physics != physics:
            raise ValueError(f"options.physics={options.physics!r} disagrees with {physics!r}")
        switches = tuple(sorted(switches, key=lambda s: s.hop))
        if len({s.hop for s in switches}) != len(switches):
            raise ValueError("two ground switches at the same hop")
        self.physics = physics
        self.options = options
        self.tick_s = float(tick_s)
        rate = 1.0 / self.tick_s
        self._rate = float(round(rate)) if abs(rate - round(rate)) < 1e-9 * rate else rate
        self.switches = switches
        self._params = params
        self.l = params.robot.l
        self._t = 0.0
        self._plant = None
        self._block = None  # (phase token, {plant time: state}) of _plant_state
        self._hanging = None
        self._ground0 = (params.ground.k_g, params.ground.d_g)
        self._n0 = 0  # the robot's tick of the drop
        self._t0 = math.nan  # the robot's time of the drop
        self._sensed_hops = 0  # hops as the controller counts them (module docstring)
        self._sensed_retracted = False  # the tendon retracted since the last hop started
        self._touch = False  # the contact at the last tick
        self._next_switch = 0
        self._hops: list[PlantHop] = []
        self._td_ground: list[tuple] = []  # (t_robot, k_g, d_g, k_l) per touchdown
        self.commands: list[PhysicsCommand] = []
        self.events: list[tuple[float, str]] = []  # (robot time, plant event kind)
        self.ground_changes: list[tuple[float, float, float]] = []  # (robot time, k_g, d_g)
        self._check_plant(params)  # the parameters can be simulated, or a clear error now

    # ------------------------------------------------------------------------ helpers
    def _check_plant(self, params):
        from hasta_ctrl.params import ParameterError
        from hasta_ctrl.sim.plant import Plant, PlantError

        try:
            # kept for the drop: building a plant takes milliseconds, the drop must not (it
            # happens while the emulated moteus controller answers a command)
            self._ready = Plant(params, self.options, controller=self._controller())
        except (PlantError, ParameterError) as exc:
            raise PhysicsError(f"the plant cannot run these parameters: {exc}") from None

    def _controller(self) -> str:
        return "external" if self.physics == "robot" else "builtin"

    def _tau(self, t: float) -> float:
        """The plant's time of the robot's time ``t`` (exact grid ``n / rate`` on ticks)."""
        n = (t - self._t0) * self._rate
        k = round(n)
        if abs(n - k) < 1e-6:
            return k / self._rate
        return t - self._t0

    def _robot_time(self, tau: float) -> float:
        return self._t0 + tau

    @property
    def running(self) -> bool:
        """Whether the plant has started (the drop, at the first ``retract()``)."""
        return self._plant is not None

    @property
    def plant(self):
        """The :class:`~hasta_ctrl.sim.plant.Plant` (None before the drop)."""
        return self._plant

    @property
    def t_drop(self) -> float:
        """The robot's time of the drop (NaN before it)."""
        return self._t0

    @property
    def params(self):
        return self._plant.params if self._plant is not None else self._params

    @property
    def hop(self) -> int:
        """The plant's hop now: the number of touchdowns so far."""
        return len(self._td_ground)

    @property
    def touchdowns(self) -> list[tuple]:
        """Every touchdown so far: ``(t, k_g, d_g, k_l)``, the robot's time, the ground and the
        leg's stiffness then."""
        return list(self._td_ground)

    @property
    def hops(self) -> list[PlantHop]:
        """The plant's completed hops (truth), hop 0 first."""
        return list(self._hops)

    # -------------------------------------------------------------------- the seam
    @property
    def t(self) -> float:
        return self._t

    def state(self) -> PhysicsState:
        if self._plant is None:
            if self._hanging is None or self._hanging[0] != self._params:
                start = self._ready
                if start is None or start.params != self._params:
                    self._check_plant(self._params)
                    start = self._ready
                self._hanging = (self._params, start.z, start.contact, start.leg_compression_m)
            _, z, contact, comp = self._hanging
            x_b, v_b, x_t, v_t, r = z.tolist()
        else:
            pl = self._plant
            # one evaluation of the phase (Plant.leg_compression_m would redo it)
            x_b, v_b, x_t, v_t, r = self._plant_state(pl)
            contact, comp = pl.contact, pl.params.robot.l - (x_b - x_t)
        return PhysicsState(
            t=self._t,
            x_b=x_b,
            v_b=v_b,
            x_t=x_t,
            v_t=v_t,
            r=r,
            contact=bool(contact),
            leg_compression_m=float(comp),
        )

    #: Ticks of states evaluated at once (:meth:`_plant_state`).
    LOOKAHEAD_TICKS = 16

    def _plant_state(self, pl) -> list[float]:
        """``pl.z`` as floats, the same bits: on the tick grid the states of the next
        :attr:`LOOKAHEAD_TICKS` ticks of the phase in progress are evaluated at once
        (``Plant.states_at``, one array evaluation for the cost of one) and kept while the
        phase lasts (``Plant.phase_token``: an event, a command or a new leg or ground starts
        another, and the ticks before it are evaluated anew)."""
        tau, token = pl.t_s, pl.phase_token
        block = self._block
        if block is not None and block[0] is token:
            row = block[1].get(tau)
            if row is not None:
                return row
        rate = self._rate
        k = round(tau * rate)
        if k / rate != tau:  # off the grid: this time alone
            return pl.z.tolist()
        quiet = pl.quiet_until_s
        times = [t for t in ((k + j) / rate for j in range(self.LOOKAHEAD_TICKS)) if t < quiet]
        if not times:  # the phase ends at this tick (an event due now)
            return pl.z.tolist()
        rows = pl.states_at(times).tolist()
        self._block = (token, dict(zip(times, rows, strict=True)))
        return rows[0]

    def advance_to(self, t_end: float) -> list[PhysicsEvent]:
        if not t_end >= self._t - 1e-12:
            raise PhysicsError(f"cannot go back in time from {self._t:g} s to {t_end:g} s")
        self._t = max(self._t, float(t_end))
        if self._plant is None:
            return []
        from hasta_ctrl.sim.plant import PlantError

        pl = self._plant
        tau_end = self._tau(self._t)
        out: list[PhysicsEvent] = []
        try:
            while pl.t_s < tau_end:
                step = pl.advance_to(tau_end, until=("contact_end",))
                for ev in step.events:
                    self._on_event(ev, out)
                for rec in step.hops:
                    self._on_hop(rec)
            if self.physics == "paper":  # the hops the touch sensor sees on the ticks
                touch = bool(pl.contact)
                if touch and not self._touch:
                    self._sensed_hops += 1
                    self._sensed_retracted = False
                elif self._touch and not touch:
                    self._sensed_retracted = True
                self._touch = touch
            self._maybe_switch()
        except PlantError as exc:
            raise PhysicsError(
                f"the plant stopped at t = {self._t:.3f} s (robot time): {exc}"
            ) from None
        return out

    def _on_event(self, ev, out) -> None:
        t = self._robot_time(ev.t_s)
        self.events.append((t, ev.kind))
        if ev.kind in ("touchdown", "contact_start"):
            out.append(PhysicsEvent(t, "contact_start"))
        elif ev.kind == "contact_end":
            out.append(PhysicsEvent(t, "contact_end"))
        if ev.kind == "touchdown":
            p = self._plant.params
            self._td_ground.append((t, p.ground.k_g, p.ground.d_g, p.leg.k_l))

    def _on_hop(self, rec) -> None:
        i = rec.index
        if i == 0:
            t_td, (k_g, d_g) = math.nan, self._ground0
        else:
            t_td, k_g, d_g, _ = self._td_ground[i - 1]
        self._hops.append(PlantHop(i, float(rec.apex_m), t_td, k_g, d_g))

    def _maybe_switch(self) -> None:
        """Apply the next ground switch if its moment has come (module docstring)."""
        if self._next_switch >= len(self.switches):
            return
        sw = self.switches[self._next_switch]
        pl = self._plant
        if self._sensed_hops == sw.hop - 1 and self._sensed_retracted and not pl.contact:
            pl.set_ground(k_g=sw.k_g, d_g=sw.d_g)
            self.ground_changes.append((self._t_now(), sw.k_g, sw.d_g))
            self._next_switch += 1

    def _t_now(self) -> float:
        return self._robot_time(self._plant.t_s)

    def _drop(self) -> None:
        from dataclasses import replace

        from hasta_ctrl.params import GroundParams
        from hasta_ctrl.sim.plant import Plant

        self._t0 = self._t
        self._n0 = round(self._t * self._rate)
        params = self._params
        if self.switches and self.switches[0].hop == 1:
            sw = self.switches[0]
            params = replace(params, ground=GroundParams(k_g=sw.k_g, d_g=sw.d_g))
            self.ground_changes.append((self._t, sw.k_g, sw.d_g))
            self._next_switch = 1
        self._params = params
        self._ground0 = (params.ground.k_g, params.ground.d_g)
        ready, self._ready = self._ready, None
        if ready is None or ready.params != params:
            ready = Plant(params, self.options, controller=self._controller())
        self._plant = ready
        self.events.append((self._t, "drop"))

    def release(self) -> None:
        self.commands.append(PhysicsCommand(self._t, "release"))
        if self._plant is None or self.physics != "robot":
            return
        if not self._plant.released:
            self._plant.release()
            self.events.append((self._t, "release"))
            self._sensed_hops += 1  # the controller releases once per hop
            self._sensed_retracted = False

    def retract(self) -> None:
        self.commands.append(PhysicsCommand(self._t, "retract"))
        if self._plant is None:
            self._drop()
            return
        if self.physics != "robot":
            return
        if self._plant.released:
            self._plant.retract()
            self.events.append((self._t, "retract"))
            self._sensed_retracted = self._sensed_hops > 0
        self._maybe_switch()

    def set_leg(self, *, k_l: float, E_in: float | None = None) -> None:
        """The leg stiffness ``k_l`` (and the energy the tendon holds, ``E_in``; None: as
        before) from now on (before the drop: the leg the plant will start with)."""
        from dataclasses import replace

        from hasta_ctrl.params import LegParams, ParameterError

        self.commands.append(
            PhysicsCommand(self._t, "set_leg", float(k_l), math.nan if E_in is None else E_in)
        )
        from hasta_ctrl.sim.plant import PlantError

        try:
            if self._plant is None:  # validated now (HopParams), built at the drop
                p = self._params
                self._params = replace(
                    p,
                    leg=LegParams(k_l=k_l, d_l=p.leg.d_l),
                    E_in=p.E_in if E_in is None else E_in,
                )
                return
            self._plant.set_leg(k_l=k_l, E_in=E_in)
        except (ParameterError, PlantError) as exc:
            raise PhysicsError(
                f"the leg k_l = {k_l!r}, E_in = {E_in!r} is impossible: {exc}"
            ) from None

    def prepare_legs(self, legs) -> int:
        """A hint: the legs ``(k_l, E_in)`` (``E_in`` None: as now) that :meth:`set_leg` is
        about to bring, built ahead as one batch (``Plant.prepare``; a later ``set_leg`` does
        exactly what it would have done, only faster). Before the drop, or for a leg that is
        impossible, nothing (``set_leg`` raises then as before). Returns how many were
        prepared."""
        if self._plant is None:
            return 0
        from hasta_ctrl.params import ParameterError

        params = []
        for k_l, E_in in legs:
            try:
                params.append(self._plant.leg_params(k_l=k_l, E_in=E_in))
            except ParameterError:
                continue
        return self._plant.prepare(params)

    # ------------------------------------------------------------------- after a run
    def finish(self) -> PlantTruth:
        """After a run: :meth:`finish_hops`, then what the plant knew (:class:`PlantTruth`)."""
        self.finish_hops()
        return PlantTruth.of(self)

    def finish_hops(self, max_s: float = 2.0) -> None:
        """Paper physics: a hop's record (its apex) is complete at the lift-off after the next
        touchdown; advance the plant (its own tendon) until the hop in progress is recorded,
        at most ``max_s`` (after the controller stopped; nothing else is sent to the robot)."""
        if self._plant is None or self.physics != "paper":
            return
        from hasta_ctrl.sim.plant import PlantError

        n = len(self._hops)
        pl = self._plant
        t_stop = pl.t_s + max_s
        try:
            while len(self._hops) == n and pl.t_s < t_stop:
                step = pl.advance_to(t_stop, until=("contact_end",))
                for ev in step.events:
                    self._on_event(ev, [])
                for rec in step.hops:
                    self._on_hop(rec)
        except PlantError:
            return
