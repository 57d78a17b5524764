"""One simulated robot, stepped exactly in time: the plant of closed-loop simulations.

:class:`Plant` carries one robot's state across calls and advances it exactly (closed-form
phases, certified event search: the same code as :func:`hasta_ctrl.sim.simulate.simulate`), so
that a controller, an estimator or a simulated CAN bus can run against it at any rate.
Definitions (modes, guards, hops, apex): ``docs/model.md``; the API: ``docs/plant.md``.

Usage::

    from hasta_ctrl.params import HopParams
    from hasta_ctrl.sim.plant import Plant

    plant = Plant(HopParams.from_values(k_l=4279, k_g=4420, d_g=35.2, E_in=0.97))
    step = plant.advance_to(2.0, sample_times=np.arange(1, 2001) / 1000)  # 1 kHz samples
    step.events         # contact starts/ends, touchdowns, releases, retractions in (0, 2]
    step.samples.z      # (2000, 5) exact states [x_b, v_b, x_t, v_t, r]
    step.samples.touch  # the touch sensor (contact), sampled
    plant.hops          # per-hop records so far (apex as for the robot physics)
    plant.set_leg(k_l=5341)  # a new stiffness from now on (p = sqrt(2 E_in / k_l) follows)

    ext = Plant(params, controller="external")   # a controller drives the tendon:
    ext.advance_to(t)          # ... until the touch sensor fires (an event in the step)
    ext.release(); ext.advance_to(t + 0.150); ext.retract()

Physics: ``"robot"`` (default; contact and actuation as separate modes,
:mod:`hasta_ctrl.sim.robot`) or ``"paper"`` (the paper's model, built-in controller only).

Controller: ``"builtin"`` (default) releases the tendon at a touchdown (a contact start while
retracted, what the touch sensor reports) and retracts it ``liftoff_delay_s`` later; with it the
plant reproduces ``simulate(params, SimOptions(physics=...))`` hop for hop. ``"external"``
(robot physics): the tendon moves only on :meth:`Plant.release` / :meth:`Plant.retract`, at the
plant's current time, as a controller on the Pi commands it over CAN.

Time is the plant's own (s, from the release at 0). Samples are right-continuous: a sample at
an event's time shows the state after the event. Changing the leg or the ground
(:meth:`Plant.set_leg`, :meth:`Plant.set_ground`) takes effect at the current time; the slow
response of the bellows is the caller's to model (call ``set_leg`` as the stiffness moves).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cache
from types import MappingProxyType

import numpy as np

from hasta_ctrl.model import RELEASED, robot_theta
from hasta_ctrl.params import HopParams, LegParams, ParamBatch, ParameterError
from hasta_ctrl.sim.events import first_crossing, maximum_on_interval
from hasta_ctrl.sim.robot import Engine, RobotBases, robot_release_state
from hasta_ctrl.sim.simulate import HOP_FIELDS, SimOptions, _Batch, _quad, _stack, release_state

__all__ = [
    "Plant",
    "PlantEvent",
    "PlantSamples",
    "PlantStep",
    "HopRecord",
    "PlantError",
    "TouchTendon",
]

#: Event kinds, in the order they are reported when they share a time.
EVENT_KINDS = ("contact_end", "retract", "touchdown", "contact_start", "release")
_NO_TIMES = np.zeros(0)
_NO_Z = np.empty((0, 6))  # no samples' states, ``[x_b, v_b, x_t, v_t, r, v_r]``
_NO_FLAGS = np.empty(0, dtype=bool)


class PlantError(RuntimeError):
    """The plant cannot continue: a phase cannot be solved reliably (see the message)."""


@dataclass(frozen=True)
class PlantEvent:
    """One event: ``kind`` (``"touchdown"``: a contact start while retracted, what the touch
    sensor reports as a touchdown; ``"contact_start"``: a contact start while released, a bounce;
    ``"contact_end"``; ``"release"``; ``"retract"``), its time ``t_s`` and the state
    ``z = [x_b, v_b, x_t, v_t, r]`` just after it."""

    kind: str
    t_s: float
    z: np.ndarray


@dataclass(frozen=True)
class PlantSamples:
    """Exact samples at the requested times: ``t_s`` ``(k,)``, ``z`` ``(k, 5)``
    (``[x_b, v_b, x_t, v_t, r]``), the plate's velocity ``v_r``, ``contact`` (the touch sensor)
    and ``released`` (the tendon), each ``(k,)``."""

    t_s: np.ndarray
    z: np.ndarray
    v_r: np.ndarray
    contact: np.ndarray
    released: np.ndarray
    l: float = 0.0975

    @property
    def touch(self) -> np.ndarray:
        """The toe touch sensor (0/1), as the sensor log's ``touch`` column."""
        return self.contact.astype(np.int8)

    @property
    def leg_compression_m(self) -> np.ndarray:
        """``l - (x_b - x_t)`` [m], as the sensor log's ``leg_compression_m`` column."""
        return self.l - (self.z[:, 0] - self.z[:, 2])

    def __len__(self) -> int:
        return len(self.t_s)


@dataclass(frozen=True)
class HopRecord:
    """A completed hop. ``index`` 0 is the uncounted release interval (robot physics: from the
    release to the first touchdown; paper physics: the release flight and its stance).

    ``apex_m`` (robot physics: the body's highest point between two touchdowns, minus ``l``;
    paper physics: of the hop's flight), ``t_touchdown_s`` (robot: the touchdown that starts
    the hop, NaN for hop 0; paper: the touchdown inside the hop), ``t_start_s`` and
    ``t_end_s``; ``values``: every per-hop field with the names of
    :attr:`hasta_ctrl.sim.simulate.BatchResult.hop` (``ROBOT_HOP_FIELDS`` or ``HOP_FIELDS``),
    plus ``E_parameter_change_J`` (the energy change caused by :meth:`Plant.set_leg` /
    :meth:`Plant.set_ground` during the hop).
    """

    index: int
    apex_m: float
    t_touchdown_s: float
    t_start_s: float
    t_end_s: float
    values: MappingProxyType = field(repr=False)


@dataclass(frozen=True)
class PlantStep:
    """What :meth:`Plant.advance_to` did: the interval ``(t_start_s, t_end_s]``, its events in
    time order, the samples asked for, and the hops completed in it."""

    t_start_s: float
    t_end_s: float
    events: tuple
    samples: PlantSamples
    hops: tuple


def _evaluate(phase, t0: float, times: np.ndarray) -> np.ndarray:
    """States ``(k, n_states)`` of a one-run phase at absolute ``times``: the arithmetic of
    :meth:`~hasta_ctrl.sim.modal.Phase.states` (same numbers), without its batch broadcasts."""
    P, C, lam = phase.P[0], phase.C[0], phase.lam[0]
    s = (times - t0)[:, None]
    e = np.exp(lam[None, :] * s)
    acc = e[:, 0, None] * C[None, :, 0]
    for i in range(1, C.shape[1]):
        acc = acc + e[:, i, None] * C[None, :, i]
    return P[None, :, 0] + s * (P[None, :, 1] + s * P[None, :, 2]) + acc.real


def _evaluate_one(phase, t0: float, t: float) -> np.ndarray:
    """The state ``(n_states,)`` of a one-run phase at the one time ``t``: :func:`_evaluate`'s
    operations on scalars and rows, in the same order (the same bits, tested), without the
    arrays of times (half the time: a simulated robot asks once per 1 ms tick)."""
    P, C, lam = phase.P[0], phase.C[0], phase.lam[0]
    s = t - t0
    e = np.exp(lam * s)
    acc = e[0] * C[:, 0]
    for i in range(1, C.shape[1]):
        acc = acc + e[i] * C[:, i]
    return P[:, 0] + s * (P[:, 1] + s * P[:, 2]) + acc.real


@cache
def _event_kinds(until) -> frozenset:
    """``advance_to``'s ``until`` as a set of :data:`EVENT_KINDS` (a clear error otherwise)."""
    kinds = frozenset((until,) if isinstance(until, str) else until)
    unknown = kinds - set(EVENT_KINDS)
    if unknown:
        raise ValueError(
            f"unknown event kind(s) {sorted(unknown)}; known: {', '.join(EVENT_KINDS)}"
        )
    return kinds


@cache
def _empty_samples(l: float) -> PlantSamples:
    """No samples (shared: nothing can be written to an empty array)."""
    return PlantSamples(
        t_s=_NO_TIMES, z=_NO_Z[:, :5], v_r=_NO_Z[:, 5], contact=_NO_FLAGS, released=_NO_FLAGS, l=l
    )


def _check_time(name, value) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise ValueError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return value


class Plant:
    """One robot, advanced exactly between arbitrary times (see the module docstring).

    ``Plant(params, options=None, *, physics=None, controller="builtin")``: ``params`` a
    :class:`~hasta_ctrl.params.HopParams` (its ``h0`` is the release height), ``options`` a
    :class:`~hasta_ctrl.sim.simulate.SimOptions` (``liftoff_delay_s``, ``plate_mass_kg``,
    ``toe_clearance``, the limits used as search horizons; default
    ``SimOptions(physics="robot")``), ``physics`` ``"robot"`` or ``"paper"`` (overrides the
    options' default; must agree with ``options.physics`` when both are given).
    """

    #: The most parameter sets one :meth:`prepare` call builds.
    PREPARE_LIMIT = 1024

    def __init__(
        self,
        params: HopParams,
        options: SimOptions | None = None,
        *,
        physics: str | None = None,
        controller: str = "builtin",
    ):
        if not isinstance(params, HopParams):
            raise ParameterError(f"params must be a HopParams, got {type(params).__name__}")
        if options is None:
            options = SimOptions(physics=physics or "robot")
        elif not isinstance(options, SimOptions):
            raise ValueError(f"options must be a SimOptions, got {type(options).__name__}")
        elif physics is not None and physics != options.physics:
            raise ValueError(
                f"physics={physics!r} disagrees with options.physics={options.physics!r}"
            )
        if controller not in ("builtin", "external"):
            raise ValueError(f"controller must be 'builtin' or 'external', got {controller!r}")
        if controller == "external" and options.physics != "robot":
            raise ValueError("an external controller needs the robot physics")
        self._params = params
        self._options = options
        self._controller = controller
        self._hops: list[HopRecord] = []
        self._e_param = 0.0
        self._prepared: dict = {}  # _modes_key -> (HopParams, batch built, row) (prepare)
        if options.physics == "robot":
            self._core = _RobotCore(self, params, options, controller == "builtin")
        else:
            self._core = _PaperCore(self, params, options)

    # -- state ------------------------------------------------------------------------------
    @property
    def params(self) -> HopParams:
        """The current parameters (after :meth:`set_leg` / :meth:`set_ground`)."""
        return self._params

    @property
    def options(self) -> SimOptions:
        return self._options

    @property
    def physics(self) -> str:
        return self._options.physics

    @property
    def controller(self) -> str:
        return self._controller

    @property
    def t_s(self) -> float:
        """The plant's current time [s]."""
        return self._core.t

    @property
    def z(self) -> np.ndarray:
        """The current state ``[x_b, v_b, x_t, v_t, r]`` (a copy)."""
        return self._core.state_at(self._core.t)[:5].copy()

    @property
    def quiet_until_s(self) -> float:
        """Up to when nothing happens unless commanded: the end of the phase in progress as
        planned (its event, the lift-off timer, or how far its guard has been searched).
        :meth:`advance_to` to a time before it has no events."""
        return self._core.quiet_until()

    @property
    def phase_token(self) -> object:
        """An object that stays the same (``is``) while the phase in progress does: every
        event, command or parameter change starts a phase with another."""
        return self._core.phase_token()

    def states_at(self, times) -> np.ndarray:
        """The states ``(k, 5)`` (as :attr:`z`) at ``times`` in ``[t_s, quiet_until_s)``, in
        the phase in progress, without advancing: what :attr:`z` will be at each of those
        times if nothing is commanded before it (the same bits)."""
        times = np.asarray(times, dtype=float)
        if times.ndim != 1 or not times.size:
            raise ValueError("times must be a non-empty 1-D sequence")
        if not (times.min() >= self._core.t and times.max() < self.quiet_until_s):
            raise ValueError(
                f"times must lie in [t_s, quiet_until_s) = [{self._core.t!r}, "
                f"{self.quiet_until_s!r})"
            )
        return self._core.states(times)

    @property
    def v_r(self) -> float:
        """The plate's velocity [m/s] (for a massless plate, ``-k_g r / d_g`` when free)."""
        return float(self._core.state_at(self._core.t)[5])

    @property
    def contact(self) -> bool:
        """Whether the toe is on the plate (the touch sensor)."""
        return self._core.contact

    @property
    def released(self) -> bool:
        """Whether the tendon is released (leg rest length ``l``; retracted: ``l - p``)."""
        return self._core.released

    @property
    def tendon(self) -> str:
        return "released" if self.released else "retracted"

    @property
    def leg_compression_m(self) -> float:
        z = self.z
        return self._params.robot.l - (z[0] - z[2])

    @property
    def hops(self) -> list[HopRecord]:
        """Every completed hop so far (hop 0 first), a copy."""
        return list(self._hops)

    # -- commands ---------------------------------------------------------------------------
    def release(self) -> None:
        """Release the tendon now (external controller only)."""
        self._command(True)

    def retract(self) -> None:
        """Retract the tendon now (external controller only)."""
        self._command(False)

    def _command(self, released: bool) -> None:
        if self._controller != "external":
            raise ValueError(
                "release() and retract() need Plant(..., controller='external'); the built-in "
                "controller moves the tendon itself"
            )
        self._core.command(released)

    def set_leg(self, *, k_l=None, E_in=None, d_l=None) -> None:
        """New leg stiffness ``k_l`` [N/m], energy input ``E_in`` [J] (the pre-compression
        ``p = sqrt(2 E_in / k_l)`` follows) and/or damping ``d_l`` from the current time on.
        Raises :class:`~hasta_ctrl.params.ParameterError` for impossible values (nothing
        changes then)."""
        self._set_params(self.leg_params(k_l=k_l, E_in=E_in, d_l=d_l))

    def leg_params(self, *, k_l=None, E_in=None, d_l=None) -> HopParams:
        """The parameters ``set_leg(k_l=, E_in=, d_l=)`` would bring (None: as now), e.g. for
        :meth:`prepare`. Raises :class:`~hasta_ctrl.params.ParameterError` as ``set_leg``."""
        leg = self._params.leg
        new_leg = LegParams(
            k_l=leg.k_l if k_l is None else k_l, d_l=leg.d_l if d_l is None else d_l
        )
        return replace(self._params, leg=new_leg, E_in=self._params.E_in if E_in is None else E_in)

    def prepare(self, params) -> int:
        """Build now, as one batch, the constants that :meth:`set_leg` / :meth:`set_ground`
        will need for the parameter sets ``params`` (an iterable of
        :class:`~hasta_ctrl.params.HopParams`, e.g. the next values of a moving bellows from
        :meth:`leg_params`), so that each of those calls skips that work: a set's batch engine
        (mode bases, model terms) costs about a millisecond alone, a batch of a dozen little
        more (docs/plant.md). A call that brings a prepared set's robot, leg and ground
        with another ``E_in`` (a rest length: the same modes) reuses the set's
        eigendecompositions, as any call that changes ``E_in`` alone reuses the current ones.
        What a call does is unchanged, bit for bit (no run's numbers depend on its batch, and
        a reused decomposition is the same one). Replaces what an earlier call prepared; a
        prepared set is used once; sets that cannot be simulated are left out (their call
        raises as before). At most :attr:`PREPARE_LIMIT` sets. Returns how many were
        prepared."""
        params = list(params)
        for i, p in enumerate(params):
            if not isinstance(p, HopParams):
                raise ParameterError(f"prepare: set {i} must be a HopParams, got {p!r}")
        if len(params) > self.PREPARE_LIMIT:
            raise ValueError(
                f"prepare: at most {self.PREPARE_LIMIT} parameter sets, got {len(params)}"
            )
        self._prepared = {}
        if params:
            built, ok = self._core.build(params)
            for i, p in enumerate(params):
                if ok[i]:  # cut from the batch when used
                    self._prepared[_modes_key(p)] = (p, built, i)
        return len(self._prepared)

    def set_ground(self, *, k_g=None, d_g=None) -> None:
        """A new ground profile (the emulator's ``k_g`` [N/m], ``d_g`` [N s/m]) from now on."""
        gr = self._params.ground
        self._set_params(
            replace(
                self._params,
                ground=type(gr)(
                    k_g=gr.k_g if k_g is None else k_g, d_g=gr.d_g if d_g is None else d_g
                ),
            )
        )

    def _set_params(self, new: HopParams) -> None:
        if new == self._params:
            return
        self._core.set_params(new, self._constants(new))
        self._params = new

    def _constants(self, new: HopParams):
        """The core's constants for ``new`` from what is built: prepared (exactly, or rebased
        from a set of the same modes), or rebased from the current ones when only ``E_in``
        changes; None: the core builds them."""
        key = _modes_key(new)
        entry = self._prepared.pop(key, None)
        if entry is not None:
            params, built, i = entry
            constants = self._core.row(built, i)
            return constants if params == new else self._core.rebase(constants, new)
        if _modes_key(self._params) == key:
            return self._core.rebase(self._core.constants, new)
        return None

    # -- stepping ---------------------------------------------------------------------------
    def advance_to(self, t_end, sample_times=None, *, until=None) -> PlantStep:
        """Advance to ``t_end`` (>= the current time). Returns the events in ``(t, t_end]``,
        the exact state at every time of ``sample_times`` (increasing, within
        ``(t, t_end]``) and the hops completed.

        ``until``: an event kind or a collection of kinds (:data:`EVENT_KINDS`); the plant then
        stops right after the first such event (its time becomes the plant's time and the
        step's ``t_end_s``; samples later than it are not taken: ask again from there).
        """
        t_end = _check_time("t_end", t_end)
        t_start = self._core.t
        if t_end < t_start:
            raise ValueError(f"t_end = {t_end!r} is before the plant's time {t_start!r}")
        if until is not None:
            until = _event_kinds(until if isinstance(until, str) else tuple(until))
        if sample_times is None:
            times = _NO_TIMES
        else:
            times = np.asarray(sample_times, dtype=float)
            if times.ndim == 0:
                times = times[None]
            if times.ndim != 1:
                raise ValueError("sample_times must be a 1-D sequence of times")
            if times.size:
                if not (times[0] > t_start and times[-1] <= t_end):
                    raise ValueError(
                        f"sample_times must lie in (t, t_end] = ({t_start!r}, {t_end!r}]"
                    )
                if times.size > 1 and not (np.diff(times) >= 0).all():
                    raise ValueError("sample_times must be increasing (and finite)")
        if sample_times is None and t_end < self._core.quiet_until():
            # nothing happens before t_end (a simulated robot's tick, mostly): what the cores'
            # advance does then, without its loop
            self._core.t = t_end
            return PlantStep(t_start, t_end, (), _empty_samples(self._params.robot.l), ())
        n_hops = len(self._hops)
        events: list[PlantEvent] = []
        out_z = np.empty((times.size, 6))
        out_c = np.empty(times.size, dtype=bool)
        out_r = np.empty(times.size, dtype=bool)
        t_stop = self._core.advance(t_end, times, out_z, out_c, out_r, events, until)
        if t_stop < t_end:
            keep = int(np.searchsorted(times, t_stop, side="right"))
            times, out_z, out_c, out_r = times[:keep], out_z[:keep], out_c[:keep], out_r[:keep]
            t_end = t_stop
        samples = PlantSamples(
            t_s=times,
            z=out_z[:, :5],
            v_r=out_z[:, 5],
            contact=out_c,
            released=out_r,
            l=self._params.robot.l,
        )
        return PlantStep(t_start, t_end, tuple(events), samples, tuple(self._hops[n_hops:]))

    # -- used by the cores --------------------------------------------------------------------
    def _record(self, index, values: dict, t_touchdown, t_start, t_end) -> None:
        values = dict(values)
        values["E_parameter_change_J"] = self._e_param
        self._e_param = 0.0
        self._hops.append(
            HopRecord(
                index=int(index),
                apex_m=float(values["apex_m"]),
                t_touchdown_s=float(t_touchdown),
                t_start_s=float(t_start),
                t_end_s=float(t_end),
                values=MappingProxyType(values),
            )
        )


class TouchTendon:
    """The hopping controller's tendon for a plant with ``controller="external"``, at the
    caller's ticks: at a tick whose touch sensor (``plant.contact``) has risen, ``release()``;
    at the first tick ``delay_s`` [s] (150 ms) after that release, ``retract()`` (the
    robot's schedule, ``docs/firmware-bridge.md``). Call :meth:`step` after each
    ``advance_to(t)``; it returns the touch sensor."""

    def __init__(self, delay_s: float = 0.150):
        self.delay_s = _check_time("delay_s", delay_s)
        if self.delay_s < 0:
            raise ValueError(f"delay_s must be >= 0, got {delay_s!r}")
        self.released = False
        self.t_release = math.nan
        self._touch = False

    def step(self, plant: Plant, t: float) -> bool:
        touch = plant.contact
        if not self.released and touch and not self._touch:
            plant.release()
            self.released, self.t_release = True, t
        elif self.released and t >= self.t_release + self.delay_s - 1e-9:
            plant.retract()
            self.released = False
        self._touch = touch
        return touch


def _modes_key(params: HopParams) -> tuple:
    """What a run's mode matrices depend on: everything but ``E_in`` (a rest length, in ``b``
    only) and ``h0`` (the start)."""
    return params.robot, params.leg, params.ground


class _RobotCore:
    """The robot physics for one run: an :class:`~hasta_ctrl.sim.robot.Engine` of size 1."""

    def __init__(self, plant: Plant, params: HopParams, options: SimOptions, builtin: bool):
        self.plant = plant
        self.options = options
        batch = ParamBatch.from_params(params)
        bases = self._bases(params)
        self.eng = Engine(
            bases,
            robot_release_state(batch, bases),
            delay_s=options.liftoff_delay_s,
            stance_limit_s=options.stance_limit_s,
            flight_limit_s=options.flight_limit_s,
            hop_limit=1 << 62,
            toe_clearance=options.toe_clearance,
            builtin=builtin,
        )
        self.idx = np.zeros(1, dtype=int)
        self.t = 0.0
        self.plan = None
        self.searched = 0.0  # the plan's guard is searched (no crossing) up to here

    def _bases(self, params: HopParams, like: RobotBases | None = None) -> RobotBases:
        bases = RobotBases(robot_theta(params, self.options.plate_mass_kg), like=like)
        if not bases.ok[0]:
            raise PlantError(f"cannot simulate these parameters: {bases.reason[0]}")
        return bases

    @property
    def contact(self) -> bool:
        return bool(self.eng.contact[0])

    @property
    def released(self) -> bool:
        return bool(self.eng.tendon[0] == RELEASED)

    # The phase in progress starts at eng.t0 from eng.z0; it is planned lazily.
    def _ensure_plan(self):
        if self.plan is None:
            eng = self.eng
            stop = float(eng.stop_time(self.idx)[0])
            if not math.isfinite(stop):  # no timer and no limit: search in chunks
                chunk = eng.stance_limit_s if eng.contact[0] else eng.flight_limit_s
                stop = float(eng.t0[0]) + chunk
            self.plan = eng.plan(self.idx, np.array([stop - eng.t0[0]]))
            if self.plan.bad[0]:
                raise PlantError(f"at t = {float(eng.t0[0])!r} s: {self.plan.bad[0]}")
            self.searched = float(self.plan.s_max[0])
        return self.plan

    def _event_time(self) -> tuple[float, str]:
        """The end of the phase in progress and why: ``guard``, ``timer`` or ``horizon``."""
        plan = self._ensure_plan()
        eng = self.eng
        t0 = float(eng.t0[0])
        if plan.found[0]:
            return t0 + float(plan.s_event[0]), "guard"
        if eng.t_due[0] <= t0 + self.searched:
            return float(eng.t_due[0]), "timer"
        return t0 + self.searched, "horizon"

    def state_at(self, t: float) -> np.ndarray:
        plan = self._ensure_plan()
        return _evaluate_one(plan.phase, float(self.eng.t0[0]), t)

    def quiet_until(self) -> float:
        return self._event_time()[0]

    def phase_token(self):
        return self._ensure_plan().phase

    def states(self, times: np.ndarray) -> np.ndarray:
        plan = self._ensure_plan()
        return _evaluate(plan.phase, float(self.eng.t0[0]), times)[:, :5]

    def _sample(self, times, lo, hi, out_z, out_c, out_r):
        if hi > lo:
            out_z[lo:hi] = _evaluate(self.plan.phase, float(self.eng.t0[0]), times[lo:hi])
            out_c[lo:hi] = self.contact
            out_r[lo:hi] = self.released

    def advance(self, t_end, times, out_z, out_c, out_r, events, until=None):
        j = 0  # next sample
        while True:
            t_ev, why = self._event_time()
            if t_ev > t_end:
                break
            k = int(np.searchsorted(times, t_ev, side="left"))  # samples before the event
            self._sample(times, j, k, out_z, out_c, out_r)
            j = k
            if why == "horizon":  # nothing yet: search the same phase further
                self._extend()
                continue
            n_before = len(events)
            self._end_phase(t_ev, why, events)
            if until and any(e.kind in until for e in events[n_before:]):
                k = int(np.searchsorted(times, t_ev, side="right"))
                self._sample(times, j, k, out_z, out_c, out_r)
                return t_ev
        self._sample(times, j, times.size, out_z, out_c, out_r)
        self.t = t_end
        return t_end

    def _extend(self):
        eng, plan = self.eng, self.plan
        chunk = eng.stance_limit_s if eng.contact[0] else eng.flight_limit_s
        stop = min(float(eng.t_due[0]), float(eng.t0[0]) + self.searched + chunk)
        s_to = np.array([stop - float(eng.t0[0])])
        s_event, found, stuck = first_crossing(plan.guard, np.array([self.searched]), s_to, -1)
        if stuck[0]:
            raise PlantError(f"at t = {float(eng.t0[0])!r} s: contact search did not converge")
        plan.found[:] = found
        plan.s_event[:] = np.where(found, s_event, np.nan)
        plan.s_max[:] = s_to
        self.searched = float(s_to[0])

    def _end_phase(self, t_ev, why, events):
        eng = self.eng
        plan = self.plan
        t0 = float(eng.t0[0])
        guard = why == "guard"
        T = np.array([plan.s_event[0] if guard else t_ev - t0])
        was_contact, was_released = self.contact, self.released
        ended = eng.end(plan, T, np.array([t_ev]), np.array([guard]))
        self.plan = None
        if ended.stuck[0] or ended.broken[0]:
            raise PlantError(f"at t = {float(t_ev)!r} s: the phase's end could not be computed")
        z = eng.z0[0, :5].copy()
        if guard and was_contact:
            events.append(PlantEvent("contact_end", t_ev, z))
        elif guard:
            kind = "touchdown" if ended.touchdown[0] else "contact_start"
            events.append(PlantEvent(kind, t_ev, z))
            if ended.touchdown[0]:
                self._record(int(ended.closed_hop[0]))
            if self.released and not was_released:
                events.append(PlantEvent("release", t_ev, z))
        if why == "timer":
            eng.switch_tendon(self.idx, False)
            events.append(PlantEvent("retract", t_ev, z))
        self.t = t_ev

    def _record(self, k: int):
        data = self.eng.ledger.data
        values = {name: float(arr[0, k]) for name, arr in data.items()}
        self.plant._record(
            k,
            values,
            values["t_start_s"] if k > 0 else math.nan,
            values["t_start_s"],
            values["t_touchdown_s"],
        )

    def _cut(self):
        """End the phase in progress at the current time (a command or a new parameter)."""
        t_ev, why = self._event_time()
        while t_ev <= self.t:  # an event due exactly now happens first
            if why == "horizon":
                self._extend()
            else:
                self._end_phase(t_ev, why, [])
            t_ev, why = self._event_time()
        eng = self.eng
        T = np.array([self.t - float(eng.t0[0])])
        ended = eng.end(self.plan, T, np.array([self.t]), np.array([False]))
        self.plan = None
        if ended.stuck[0] or ended.broken[0]:
            raise PlantError(f"at t = {float(self.t)!r} s: the phase's end could not be computed")

    def command(self, released: bool):
        if released == self.released:
            return
        self._cut()
        self.eng.switch_tendon(self.idx, released)

    def build(self, params: list[HopParams]) -> tuple[RobotBases, np.ndarray]:
        """The bases of many parameter sets, built as one batch, and which can be simulated."""
        plate = self.options.plate_mass_kg
        bases = RobotBases(np.concatenate([robot_theta(p, plate) for p in params]))
        return bases, bases.ok

    @staticmethod
    def row(bases: RobotBases, i: int) -> RobotBases:
        return bases.row(i)

    @property
    def constants(self) -> RobotBases:
        return self.eng.bases

    def rebase(self, bases: RobotBases, new: HopParams) -> RobotBases:
        """``new``'s bases from ``bases`` of the same modes (another ``E_in``)."""
        return self._bases(new, like=bases)

    def set_params(self, new: HopParams, prepared=None):
        bases = self._bases(new) if prepared is None else prepared
        self._cut()
        eng = self.eng
        e_old = eng.bases.energy(self.idx, eng.tendon[:1], eng.z0[:1])
        eng.bases = bases
        e_new = bases.energy(self.idx, eng.tendon[:1], eng.z0[:1])
        self.plant._e_param += float(e_new[0] - e_old[0])


class _PaperCore:
    """The paper physics for one run, with the building blocks (and order of operations) of
    :func:`hasta_ctrl.sim.simulate._hop`, so that it reproduces ``simulate`` exactly."""

    def __init__(self, plant: Plant, params: HopParams, options: SimOptions):
        self.plant = plant
        self.options = options
        self.params = ParamBatch.from_params(params)
        self.batch = self._batch(self.params)
        self.idx = np.zeros(1, dtype=int)
        self.t = 0.0
        self.k = 0  # hop index
        self.z0 = release_state(self.params, self.batch.flight)
        self.t0 = 0.0
        self.stance = False
        self.phase = None
        self.T_end = math.nan  # the phase's end (guard or limit) since t0
        self.lifted = False
        self.t_td = math.nan  # the touchdown of the stance in progress
        self.rec = self._new_record(0.0)

    @staticmethod
    def _batch(params: ParamBatch, like: _Batch | None = None):
        batch = _Batch(params, like=like)
        if not batch.ok[0]:
            raise PlantError(f"cannot simulate these parameters: {batch.reason[0]}")
        return batch

    def _new_record(self, t):
        rec = {name: math.nan for name in HOP_FIELDS}
        rec["t_flight_start_s"] = t
        rec["E_mech_start_J"] = float(
            _quad(self.batch.terms, "energy_flight", self.idx, self.z0)[0]
        )
        return rec

    @property
    def contact(self) -> bool:
        return self.stance

    @property
    def released(self) -> bool:
        return self.stance

    def _plan(self):
        if self.phase is not None:
            return
        opts, b, idx = self.options, self.batch, self.idx
        zeros = np.zeros(1)
        if not self.stance:
            fl = b.flight.start(idx, self.z0)
            T, found, stuck = first_crossing(
                b.functional(fl, "touchdown", idx), zeros, np.full(1, opts.flight_limit_s), -1
            )
            if stuck[0]:
                raise PlantError("touchdown search did not converge (tangency)")
            self.phase, self.found = fl, bool(found[0])
            self.T_end = float(T[0]) if found[0] else opts.flight_limit_s
        else:
            st = b.stance.start(idx, self.z0)
            if opts.robot_guards:  # the timer runs from the touchdown, across cuts
                d = opts.liftoff_delay_s
                d = d if self.t0 == self.t_td else max(self.t_td + d - self.t0, 0.0)
                T, lifted = np.full(1, d), np.ones(1, dtype=bool)
            else:
                T, lifted, stuck = first_crossing(
                    b.functional(st, "liftoff", idx), zeros, np.full(1, opts.stance_limit_s), +1
                )
                if stuck[0]:
                    raise PlantError("lift-off search did not converge (tangency)")
            self.phase, self.found = st, bool(lifted[0])
            self.T_end = float(T[0]) if lifted[0] else opts.stance_limit_s

    def quiet_until(self) -> float:
        self._plan()
        return self.t0 + self.T_end

    def phase_token(self):
        self._plan()
        return self.phase

    def states(self, times: np.ndarray) -> np.ndarray:
        self._plan()
        z = _evaluate(self.phase, self.t0, times)
        out = np.empty((times.size, 5))
        out[:, :4] = z
        out[:, 4] = z[:, 2] if self.stance else 0.0
        return out

    def state_at(self, t):
        self._plan()
        z = _evaluate_one(self.phase, self.t0, t)
        out = np.empty(6)
        out[:4] = z
        out[4:] = z[2:4] if self.stance else 0.0
        return out

    def _sample(self, times, lo, hi, out_z, out_c, out_r):
        if hi > lo:
            z = _evaluate(self.phase, self.t0, times[lo:hi])
            out_z[lo:hi, :4] = z
            out_z[lo:hi, 4] = z[:, 2] if self.stance else 0.0
            out_z[lo:hi, 5] = z[:, 3] if self.stance else 0.0
            out_c[lo:hi] = self.stance
            out_r[lo:hi] = self.stance

    def advance(self, t_end, times, out_z, out_c, out_r, events, until=None):
        j = 0
        while True:
            self._plan()
            t_ev = self.t0 + self.T_end
            if t_ev > t_end:
                break
            if not self.found:  # the paper's failures: the run cannot go on
                kind = "no_liftoff" if self.stance else "no_touchdown"
                raise PlantError(
                    f"{kind} at t = {float(t_ev)!r} s (the paper physics ends the run)"
                )
            k = int(np.searchsorted(times, t_ev, side="left"))
            self._sample(times, j, k, out_z, out_c, out_r)
            j = k
            n_before = len(events)
            self._end_phase(t_ev, events)
            if until and any(e.kind in until for e in events[n_before:]):
                k = int(np.searchsorted(times, t_ev, side="right"))
                self._sample(times, j, k, out_z, out_c, out_r)
                return t_ev
        self._sample(times, j, times.size, out_z, out_c, out_r)
        self.t = t_end
        return t_end

    def _end_phase(self, t_ev, events, T=None, cut=False):
        b, idx, rec, opts, terms = self.batch, self.idx, self.rec, self.options, self.batch.terms
        T = np.array([self.T_end if T is None else T])
        if not self.stance:
            fl = self.phase
            rows = [0, 2] if opts.toe_clearance else [0]
            unit = np.eye(4)
            pos = _stack([fl.functional(unit[r]) for r in rows])
            vel = _stack([fl.functional(unit[r + 1]) for r in rows])
            best, stuck = maximum_on_interval(pos, vel, np.tile(T, len(rows)))
            if stuck.any():
                raise PlantError("apex search did not converge (tangency)")
            apex = float(best[0] - self.params["l"][0])
            rec["apex_m"] = apex if math.isnan(rec["apex_m"]) else max(rec["apex_m"], apex)
            if opts.toe_clearance:
                toe = float(best[1])
                old = rec["toe_clearance_m"]
                rec["toe_clearance_m"] = toe if math.isnan(old) else max(old, toe)
            (e_leg,) = b.rate_integrals(fl, ["leg"], idx, T)
            z = fl.state(T)
            self._add(rec, "flight_duration_s", float(T[0]))
            self._add(rec, "E_leg_damper_J", float(e_leg[0]))
            self.z0, self.t0, self.phase = z, t_ev, None
            if cut:
                return
            rec["t_touchdown_s"] = t_ev
            self.t_td = t_ev
            rec["E_injected_touchdown_J"] = float(_quad(terms, "rest_length_switch", idx, z)[0])
            self.stance = True
            zz = z[0]
            events.append(PlantEvent("touchdown", t_ev, np.array([*zz, zz[2]])))
            events.append(PlantEvent("release", t_ev, np.array([*zz, zz[2]])))
        else:
            st = self.phase
            z = st.state(T)
            e_leg, e_ground = b.rate_integrals(st, ["leg", "ground"], idx, T)
            self._add(rec, "stance_duration_s", float(T[0]))
            rec["E_leg_damper_J"] = float(rec["E_leg_damper_J"] + e_leg[0])
            self._add(rec, "E_ground_damper_J", float(e_ground[0]))
            self.z0, self.t0, self.phase = z, t_ev, None
            if cut:
                return
            rec["t_liftoff_s"] = t_ev
            rec["E_ground_spring_left_J"] = float(_quad(terms, "ground_spring", idx, z)[0])
            rec["E_injected_liftoff_J"] = float(-_quad(terms, "rest_length_switch", idx, z)[0])
            self.stance = False
            zz = z[0]
            events.append(PlantEvent("contact_end", t_ev, np.array([*zz, 0.0])))
            events.append(PlantEvent("retract", t_ev, np.array([*zz, 0.0])))
            self.plant._record(self.k, rec, rec["t_touchdown_s"], rec["t_flight_start_s"], t_ev)
            self.k += 1
            self.rec = self._new_record(t_ev)
        self.t = t_ev

    @staticmethod
    def _add(rec, key, value):
        rec[key] = value if math.isnan(rec[key]) else rec[key] + value

    def command(self, released):  # pragma: no cover - refused by Plant
        raise ValueError("an external controller needs the robot physics")

    def build(self, params: list[HopParams]) -> tuple[tuple, np.ndarray]:
        """``(ParamBatch, _Batch)`` of many parameter sets, built as one batch, and which can
        be simulated."""
        batch_params = ParamBatch.from_params(params)
        batch = _Batch(batch_params)
        return (batch_params, batch), batch.ok

    @staticmethod
    def row(built: tuple, i: int) -> tuple:
        return built[0].row(i), built[1].row(i)

    @property
    def constants(self) -> tuple:
        return self.params, self.batch

    def rebase(self, constants: tuple, new: HopParams) -> tuple:
        """``new``'s constants from those of the same modes (another ``E_in``)."""
        return self._constants_of(new, like=constants[1])

    def _constants_of(self, new: HopParams, like: _Batch | None = None) -> tuple:
        params = ParamBatch.from_params(new)
        return params, self._batch(params, like=like)

    def set_params(self, new: HopParams, prepared=None):
        params, batch = self._constants_of(new) if prepared is None else prepared
        self._plan()
        if self.t0 + self.T_end <= self.t:  # an event due exactly now happens first
            self.advance(self.t, _NO_TIMES, _NO_Z, _NO_FLAGS, _NO_FLAGS, [])
            self._plan()
        spring = "energy_stance" if self.stance else "energy_flight"
        self._end_phase(self.t, [], T=self.t - self.t0, cut=True)
        e_old = _quad(self.batch.terms, spring, self.idx, self.z0)
        self.batch = batch
        self.params = params
        e_new = _quad(batch.terms, spring, self.idx, self.z0)
        self.plant._e_param += float(e_new[0] - e_old[0])
