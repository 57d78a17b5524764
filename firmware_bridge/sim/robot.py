"""The simulated robot: the Pico, Arduino, ESP32 and the moteus controller on one bus, and the
robot's physics behind them.

It joins a ``hasta_virtual`` channel (``firmware_bridge.sim.vbus``) like any other node and
answers exactly as the real boards would (same DBC, same moteus protocol, same periods). Two
ways to run it:

- lockstep: a :class:`~firmware_bridge.clock.LockstepClock` calls :meth:`service` (act on the
  frames received, at the current simulated time) and :meth:`tick` (advance to the next tick);
- real time: :meth:`start` runs the same two calls from a thread on the wall clock, and the
  physics apart (:class:`ThreadedPhysics`, a second thread, or :class:`ProcessPhysics`, a
  process of its own, which ``python -m firmware_bridge.sim.serve`` uses): its work
  (milliseconds for each new phase of the plant) must not delay a moteus reply, so the bus
  thread hands it the tendon and leg calls in order and the Pico reports the newest state the
  physics has published (a few ticks old when the plant computes a new phase, at a touchdown;
  lockstep has no such lag). A process of its own computes ``RobotConfig.pipeline_ticks``
  ticks ahead, and each tick reports its own state (a command then acts that many ticks after
  the tick it was taken after). In a thread the physics still shares the interpreter lock with
  the bus thread; a process shares nothing.

One tick ``t_{k-1} -> t_k`` (:meth:`tick`): the moteus emulator integrates the motor with the
tendon load of the current leg compression, the bellows lag and the power monitor advance, the
physics advances to ``t_k`` (``Physics.advance_to``), scheduled faults fire, then the nodes send
what is due at ``t_k`` (the Pico every tick, the others at their periods) and delayed frames
whose time has come.

The tendon and the physics: the physics switches the tendon instantly (its model), so the robot
tells it what the motor is *commanded* to do, at the simulated time the emulated moteus
controller takes the command (in :meth:`service`): a commanded position at or below the taut
angle of the spool, or any mode but position control (stopped, fault, timeout: the motor no
longer holds the tendon), is ``release()``; a commanded position above it is ``retract()``
after ``set_leg(k_l=<bellows now>, E_in=...)``. The energy the tendon holds depends on
``RobotConfig.tendon``:

- ``"spool"`` (default, the robot): ``E_in = k_l p^2 / 2`` with ``p`` the spool model's
  compression at the commanded angle (``firmware_bridge.spool``, the robot's truth, which the
  compression table only approximates);
- ``"exact"`` (an ideal tendon: the semantics of ``hasta adapt``): any angle above the taut
  point holds exactly the physics' own ``E_in`` (``p = sqrt(2 E_in / k_l)`` at every stiffness),
  so only the timing of the commands reaches the physics.

Only a new commanded position (or mode) is news to the physics; while the bellows move,
``set_leg`` follows them every ``RobotConfig.leg_update_s`` (20 ms by default, the Arduino's
status period: the physics' leg changes as often as the Pi learns of it; every tick for the
ideal robot), tendon released or retracted (the stiffness matters in both), after the physics
has advanced to that tick (so with per-tick updates the leg over ``(t_{k-1}, t_k]`` is the
bellows' stiffness at ``t_{k-1}``). Each update starts a new phase of the plant (about a
millisecond of work), hence the default period. In real time, while the bellows move, three
things make the updates cheaper: a new hold angle of the tendon already retracted (the
controller keeping ``E_in`` as the stiffness changes) waits for the next update instead of
being one of its own; a retract brings the stiffness of the last update (its energy the new
one), the next update the bellows' own; and the robot foresees the bellows' next values and
has the plant prepare them as one batch (``RobotConfig.leg_forecast``; ``Plant.prepare``),
which changes no number. The motor's own motion (PD, trajectory limits, the tendon's load) is
what the moteus replies report.

Noise: the leg compression's noise is the only draw of its own stream,
``numpy.random.default_rng(seed)``, one ``normal(0, compression_noise_m)`` per Pico sample while
the physics runs (``Physics.running``), in tick order: draw ``n`` for the sample at the plant's
tick ``n`` (draw 0 is the drop's own tick, whose sample went out before the drop: it is
skipped), as ``hasta adapt`` draws them; every other noise (touch voltage, pressures, the
compression while the robot hangs before the drop) comes from a second stream,
``default_rng([seed, 1])``.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from firmware_bridge.protocol import Protocol, ProtocolError, is_robot_node_id
from firmware_bridge.sim.faults import CAN_ERR_BUSOFF, CAN_ERR_PROT, FaultInjector
from firmware_bridge.sim.moteus_emu import POSITION, MoteusConfig, MoteusEmulator
from firmware_bridge.sim.nodes import ArduinoConfig, SimArduino, SimEsp32, SimPico
from firmware_bridge.spool import SpoolModel
from hasta_ctrl.params import require_integer, require_number

__all__ = ["ProcessPhysics", "RobotConfig", "SimRobot", "ThreadedPhysics"]


class _Published:
    """What a physics run apart has published: its time (the last ``advance_to``) and whether
    it runs."""

    _t: float
    _running: bool

    @property
    def t(self) -> float:
        return self._t

    @property
    def running(self) -> bool:
        return self._running


class ThreadedPhysics(_Published):
    """A :class:`~firmware_bridge.sim.physics.Physics` run in its own thread (real time): the
    calls are queued in order and return at once; :meth:`state` is the newest state the
    thread has published; :meth:`advance_to` returns the contact events that came since the
    last call. An exception in the thread is raised again by the next call."""

    def __init__(self, inner):
        import queue

        self.inner = inner
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._state = inner.state()
        self._running = bool(getattr(inner, "running", True))
        self._t = float(inner.t)
        self._events: list = []
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._work, name="sim-physics", daemon=True)
        self._thread.start()

    def _work(self) -> None:
        while True:
            op = self._q.get()
            if op is None:
                return
            if self._error is not None:
                continue
            name, args, kwargs = op
            try:
                out = getattr(self.inner, name)(*args, **kwargs)
                if name == "advance_to":
                    if self._q.qsize() > 2:  # behind: publish only the newest state
                        with self._lock:
                            self._events.extend(out)
                        continue
                    st = self.inner.state()
                    with self._lock:
                        self._events.extend(out)
                        self._state = st
                        self._running = bool(getattr(self.inner, "running", True))
                elif name in ("retract", "release"):
                    with self._lock:
                        self._running = bool(getattr(self.inner, "running", True))
            except BaseException as exc:  # noqa: BLE001 - raised again in the bus thread
                self._error = exc

    def _check(self) -> None:
        if self._error is not None:
            raise self._error

    def state(self):
        self._check()
        with self._lock:
            return self._state

    def advance_to(self, t_end: float) -> list:
        self._check()
        self._t = float(t_end)
        self._q.put(("advance_to", (t_end,), {}))
        with self._lock:
            out, self._events = self._events, []
        return out

    def release(self) -> None:
        self._check()
        self._q.put(("release", (), {}))

    def retract(self) -> None:
        self._check()
        self._q.put(("retract", (), {}))

    def set_leg(self, **kwargs) -> None:
        self._check()
        self._q.put(("set_leg", (), kwargs))

    def prepare_legs(self, legs) -> None:
        self._check()
        if hasattr(self.inner, "prepare_legs"):
            self._q.put(("prepare_legs", (list(legs),), {}))

    def close(self, timeout_s: float = 5.0) -> None:
        self._q.put(None)
        self._thread.join(timeout_s)


class _PhysicsHost:
    """:class:`ProcessPhysics`'s object in the worker: ``factory(*args, **kwargs)`` whose calls
    answer with what the bus side publishes."""

    def __init__(self, factory, args, kwargs, *, realtime: bool = False):
        self.inner = factory(*args, **kwargs)
        if realtime:  # a tick waits for this process: no collector pauses while it runs
            from firmware_bridge.clock import collector_paused

            collector_paused().__enter__()  # for the process's life

    def _running(self) -> bool:
        return bool(getattr(self.inner, "running", True))

    def snapshot(self) -> tuple:
        return float(self.inner.t), self._running(), self.inner.state()

    def advance_to(self, t_end: float) -> tuple:
        events = self.inner.advance_to(t_end)
        return float(t_end), events, self.inner.state(), self._running()

    def release(self) -> bool:
        self.inner.release()
        return self._running()

    def retract(self) -> bool:
        self.inner.retract()
        return self._running()

    def set_leg(self, **kwargs) -> None:
        self.inner.set_leg(**kwargs)

    def prepare_legs(self, legs) -> None:
        prepare = getattr(self.inner, "prepare_legs", None)  # a hint: optional (.physics)
        if prepare is not None:
            prepare(legs)

    def finish(self):
        """The inner physics' ``finish()`` (the plant's truth), None without one."""
        fn = getattr(self.inner, "finish", None)
        return fn() if fn is not None else None


class ProcessPhysics(_Published):
    """A :class:`~firmware_bridge.sim.physics.Physics` (``factory(*args, **kwargs)``) run in a
    process of its own (:class:`~firmware_bridge.worker.WorkerProcess`), with the semantics of
    :class:`ThreadedPhysics`: the calls are sent in order and return at once; :meth:`state` is
    the newest state the physics has published; :meth:`advance_to` returns the contact events
    that came since the last call. An error in the physics is raised by the next call.
    :meth:`wait_until` waits (bounded) for the state at a time, so that the robot's sample of
    a tick can report the state of that tick, as lockstep does. :meth:`close` ends the process
    and returns the physics' ``finish()`` (the plant's truth,
    :meth:`~firmware_bridge.sim.plant_physics.PlantPhysics.finish`). ``rt_priority``: the
    process's ``SCHED_FIFO`` priority where permitted (0: ordinary scheduling)."""

    def __init__(self, factory, *args, rt_priority: int = 0, **kwargs):
        from firmware_bridge.worker import WorkerProcess

        self._worker = WorkerProcess(
            _PhysicsHost, factory, args, kwargs, realtime=rt_priority > 0, rt_priority=rt_priority
        )
        self._t, self._running, self._state = self._worker.call_wait("snapshot")
        self._published_t = self._t  # the time of the newest state received
        self._events: list = []
        self._by_t: dict = {}  # the states received for the times asked (the last few)

    def _take(self, wait_s: float = 0.0) -> None:
        for name, value in self._worker.results(wait_s):
            if name == "advance_to":
                self._published_t, events, self._state, self._running = value
                self._events.extend(events)
                self._by_t[round(self._published_t, 9)] = self._state
                if len(self._by_t) > 64:
                    del self._by_t[next(iter(self._by_t))]
            elif name in ("release", "retract"):
                self._running = value

    def wait_until(self, t: float, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` [s] for the state at ``t`` (an ``advance_to(t)`` sent);
        True when it is there (then :meth:`state` and :meth:`take_events` are up to ``t``)."""
        self._take()
        t_end = time.monotonic() + timeout_s
        while self._published_t < t and (left := t_end - time.monotonic()) > 0:
            self._take(left)
        return self._published_t >= t

    def fileno(self) -> int:
        """Readable when the physics has published something (for ``select``)."""
        return self._worker.fileno()

    def take_events(self) -> list:
        """The contact events received since the last call (or :meth:`advance_to`)."""
        self._take()
        out, self._events = self._events, []
        return out

    def state(self):
        self._take()
        return self._state

    def state_at(self, t: float):
        """The state published for time ``t`` (an ``advance_to(t)`` sent), else the newest."""
        self._take()
        return self._by_t.get(round(float(t), 9), self._state)

    def advance_to(self, t_end: float) -> list:
        self._t = float(t_end)
        self._worker.call("advance_to", t_end)
        self._take()
        out, self._events = self._events, []
        return out

    def release(self) -> None:
        self._worker.call("release")

    def retract(self) -> None:
        self._worker.call("retract")

    def set_leg(self, **kwargs) -> None:
        self._worker.call("set_leg", **kwargs)

    def prepare_legs(self, legs) -> None:
        self._worker.call("prepare_legs", list(legs))

    def close(self, timeout_s: float = 30.0):
        return self._worker.close("finish", timeout_s)


@dataclass(frozen=True)
class RobotConfig:
    """The simulated robot: its tick, moteus id, starting leg, spool, the tendon model
    (``"spool"`` or ``"exact"``, module docstring), sensor noise, seed, the period of
    ``set_leg`` while the bellows move, ``status_first``: a tick's Arduino status goes out
    before its Pico sample (default: after), and ``physics_wait_s``: real time, how long after
    it was due a tick waits for a physics of its own process to publish the tick's state [s],
    ``pipeline_ticks``: real time, how many ticks ahead of the robot such a physics computes
    (a command the robot takes between ticks ``k`` and ``k + 1`` acts from tick
    ``k + pipeline_ticks``; more ticks give the plant more time for a new phase, fewer stale
    samples, and a longer command latency), ``leg_forecast``: real time, how many of
    ``set_leg``'s next legs the robot prepares as one batch while the bellows move
    (:meth:`SimRobot._anticipate_legs`; 0: none)."""

    tick_s: float = 0.001
    moteus_id: int = 1
    k_l0: float = 4279.0
    spool: SpoolModel = SpoolModel()
    moteus: MoteusConfig = MoteusConfig()
    arduino: ArduinoConfig = ArduinoConfig()
    compression_noise_m: float = 3e-4
    seed: int = 0
    tendon: str = "spool"
    leg_update_s: float = 0.020
    status_first: bool = False
    physics_wait_s: float = 0.0002
    pipeline_ticks: int = 1
    leg_forecast: int = 12

    def __post_init__(self):
        if self.tendon not in ("spool", "exact"):
            raise ValueError(f"tendon must be 'spool' or 'exact', got {self.tendon!r}")
        if not (math.isfinite(self.leg_update_s) and self.leg_update_s > 0):
            raise ValueError(f"leg_update_s must be a positive number, got {self.leg_update_s!r}")
        if not (math.isfinite(self.physics_wait_s) and self.physics_wait_s >= 0):
            raise ValueError(
                f"physics_wait_s must be a non-negative number, got {self.physics_wait_s!r}"
            )
        require_integer("RobotConfig", "pipeline_ticks", self.pipeline_ticks, 1, 100)
        require_integer("RobotConfig", "leg_forecast", self.leg_forecast, 0, 1000)
        require_number(
            "RobotConfig", "compression_noise_m", self.compression_noise_m, allow_zero=True
        )
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")

    @classmethod
    def ideal(cls, **kw) -> RobotConfig:
        """The robot of ``hasta adapt``'s semantics (docs/firmware-bridge.md, "Lockstep
        semantics"): an exact tendon, an Arduino status every tick sent before the Pico's
        sample (so a sample carries the bellows' stiffness of its own tick), the bellows'
        lag of :class:`hasta_ctrl.bellows.Bellows` (its 0.2 % band included) followed by the
        physics every tick."""
        tick = kw.get("tick_s", 0.001)
        arduino = kw.pop("arduino", ArduinoConfig(period_s=tick))
        return cls(
            tendon="exact",
            arduino=arduino,
            leg_update_s=kw.pop("leg_update_s", tick),
            status_first=kw.pop("status_first", True),
            **kw,
        )


class SimRobot:
    """The robot on ``channel`` with ``physics`` (a ``Physics``, :mod:`.physics`)."""

    def __init__(
        self,
        physics,
        channel: str,
        *,
        config: RobotConfig | None = None,
        faults: FaultInjector | None = None,
        protocol: Protocol | None = None,
        interface: str = "hasta_virtual",
    ):
        import can

        self.config = cfg = config or RobotConfig()
        self.physics = physics
        self.protocol = protocol or Protocol()
        self.faults = faults or FaultInjector()
        self.channel = channel
        self.bus = can.Bus(
            interface=interface,
            channel=channel,
            preserve_timestamps=True,
            receive_own_messages=False,
        )
        self.t = float(physics.t)
        self.pico = SimPico(
            self.protocol,
            np.random.default_rng([cfg.seed, 1]),
            compression_rng=np.random.default_rng(cfg.seed),
            t0=self.t,
            compression_noise_m=cfg.compression_noise_m,
            rate_hz=1.0 / cfg.tick_s,
        )
        self.arduino = SimArduino(self.protocol, k_l0=cfg.k_l0, t0=self.t, config=cfg.arduino)
        self.esp32 = SimEsp32(self.protocol, t0=self.t)
        self._spool_load = cfg.spool.load_torque_nm  # asked for every moteus substep
        self.moteus = MoteusEmulator(
            cfg.moteus_id, cfg.moteus, t=self.t, load_torque=self._load_torque
        )
        self._state = physics.state()
        self._moteus_alive = True
        self._delayed: list[tuple[float, int, object]] = []
        self._seq = 0
        self.replies_sent = 0
        self.ticks = 0
        self.stale_ticks = 0  # real time: ticks whose samples reported an older state
        self.late_ticks = 0  # real time: ticks that began over a tick after they were due
        self.max_tick_lateness_s = 0.0  # real time: the latest start of a tick [s]
        self._tick_due_wall = math.inf  # real time: the wall time the current tick is due
        self._requested_t = -math.inf  # real time: the time the plant was last sent to
        self.frames_sent = 0
        self.frames_received = 0
        self.events = []  # physics contact events with their exact times
        self._last_target = None
        self._released = None
        self._last_k_set = None
        self._next_leg_t = -math.inf
        self._leg_pending = False  # real time: a new hold angle waits for the next leg update
        self._grid: tuple[float, int] | None = None  # real time: (t of tick 0, this tick)
        self._leg_forecast: collections.deque = collections.deque()  # the k_l foreseen
        self.leg_updates = 0  # set_leg calls with a new stiffness
        self.leg_forecast_hits = 0  # real time: those whose stiffness was foreseen (prepared)
        self._drop_draw = False
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._pump = None
        self._stop = threading.Event()
        self.error: BaseException | None = None
        self.realtime = False

    # ---------------------------------------------------------------------- the tendon
    def _load_torque(self, theta_rev: float) -> float:
        return self._spool_load(theta_rev, self._state.leg_compression_m)

    def _couple_tendon(self) -> None:
        """Tell the physics what the tendon motor does now (see the module docstring)."""
        emu = self.moteus
        holding = emu.mode == POSITION or (
            emu.mode in (2, 3, 4) and emu._cmd.get("mode") == POSITION
        )
        target = emu.command_target if holding else None
        spool = self.config.spool
        if target is None or not math.isfinite(target) or target <= spool.theta_taut_rev:
            if self._released is not True:
                self.physics.release()
                self._released = True
                if self._last_k_set is None:
                    self._last_k_set = self.arduino.k_l
            self._last_target = target
            return
        k = self.arduino.k_l
        if self._released is False and target != self._last_target and self._defer_hold():
            self._leg_pending = True  # the next leg update brings it (with the bellows' k)
        elif self._released is not False or target != self._last_target:
            if self._defer_hold() and self._last_k_set is not None:
                k = self._last_k_set  # the leg of the last leg update; the next brings the new
            self._set_leg(k, target, on_grid=False)
            self.physics.retract()
            self._released = False
        self._last_target = target

    def _defer_hold(self) -> bool:
        """Real time, while the bellows move: a new hold angle of the tendon already
        retracted (the controller keeping ``E_in`` as the stiffness changes) reaches the
        physics with the next leg update, as the stiffness does (``RobotConfig.leg_update_s``),
        not as a leg change of its own (a plant phase each); and a retract brings the
        stiffness of the last leg update (a change of the energy alone, which the plant
        rebases cheaply), not the bellows' of its moment, which the next leg update brings."""
        return self.realtime and self.arduino.moving

    def _leg_energy(self, k: float, target: float | None) -> float | None:
        """The energy [J] the tendon held at ``target`` gives the leg of stiffness ``k``:
        ``k p^2 / 2`` with ``p`` the spool's compression; None (the physics keeps its own)
        when the tendon is slack (``target`` None) or exact."""
        if target is None or self.config.tendon == "exact":
            return None
        p = self.config.spool.compression_m(target, k)
        return 0.5 * k * p * p

    def _set_leg(self, k: float, target: float | None, *, on_grid: bool = True) -> None:
        """The leg to the physics: the stiffness ``k`` and, with the spool model and the tendon
        held at ``target``, the energy it holds (None: the tendon is slack, or exact);
        ``on_grid``: at a leg update (False: a retract's)."""
        E_in = self._leg_energy(k, target)
        self._anticipate_legs(k, target, on_grid=on_grid)
        if E_in is None:
            self.physics.set_leg(k_l=k)
        else:
            self.physics.set_leg(k_l=k, E_in=E_in)
        self._last_k_set = k
        self._leg_pending = False

    def _anticipate_legs(self, k: float, target: float | None, *, on_grid: bool = True) -> None:
        """Real time, while the bellows move: unless the stiffness ``k`` is the one foreseen
        (or the one the physics has), foresee the stiffness at the next
        ``RobotConfig.leg_forecast`` leg updates (the bellows' values on this tick grid,
        :meth:`SimArduino.forecast`) and hand those legs, with ``k``, to the physics'
        ``prepare_legs`` as one batch, with the energy of the tendon's ``target`` now. They
        come true while the setpoint and the Arduino stay as they are; a new hold angle
        changes only the energy, and so does the tendon going slack or taut (a slack tendon's
        energy is the physics' own): the plant rebases a prepared leg of another energy
        cheaply. A retract (``on_grid`` False) that brings the bellows' stiffness of its
        moment, between two leg updates (where it does not bring the last update's:
        :meth:`_defer_hold`), brings one no forecast holds: the physics builds that leg, and
        the forecast stays for the leg updates to come. Anything else costs a new forecast
        (the physics builds a leg it was not told of, as before)."""
        if k == self._last_k_set:  # the energy alone (a new hold angle): nothing to foresee
            return
        forecast = self._leg_forecast
        self.leg_updates += 1
        if forecast and forecast[0] == k:
            if on_grid:
                forecast.popleft()
            self.leg_forecast_hits += 1
            return
        if forecast and not on_grid:
            return
        forecast.clear()
        prepare = getattr(self.physics, "prepare_legs", None)
        cfg = self.config
        if prepare is None or cfg.leg_forecast == 0 or self._grid is None:
            return
        if not self.arduino.moving:
            return
        t_sim0, k_now = self._grid
        times, updates, next_t = [], [], self._next_leg_t
        while len(updates) < cfg.leg_forecast:  # the ticks that will follow the bellows
            t = t_sim0 + (k_now + len(times) + 1) * cfg.tick_s
            if self._leg_update_due(t, next_t):
                updates.append(len(times))
                next_t = t + cfg.leg_update_s
            times.append(t)
        values = self.arduino.forecast(times)
        forecast.extend(values[i] for i in updates)
        prepare([(kk, self._leg_energy(kk, target)) for kk in (k, *forecast)])

    def _leg_update_due(self, t: float, next_t: float) -> bool:
        """Whether the tick at ``t`` follows the bellows, the next leg update being due at
        ``next_t`` (:meth:`tick`, and the forecast of :meth:`_anticipate_legs`)."""
        return t >= next_t - 1e-9 * self.config.tick_s

    def _follow_bellows(self) -> None:
        k = self.arduino.k_l
        if self._last_k_set is not None and (k != self._last_k_set or self._leg_pending):
            self._set_leg(k, self._last_target if self._released is False else None)

    # --------------------------------------------------------------------- the bus
    def _send(self, node: str, msg, t: float) -> None:
        for t_send, m in self.faults.outgoing(node, msg, t, self.protocol):
            if t_send <= t + 1e-12:
                m.timestamp = t
                self._transmit(m)
            else:
                self._seq += 1
                self._delayed.append((t_send, self._seq, m))

    def _transmit(self, msg) -> None:
        if self.realtime:  # real time: frames carry the wall clock, as a real bus stamps them
            msg.timestamp = time.time()
        self.bus.send(msg)
        self.frames_sent += 1
        if (
            msg.arbitration_id >> 8 & 0x7F == self.config.moteus_id
            and not msg.is_error_frame
            and not is_robot_node_id(msg.arbitration_id, msg.is_extended_id)
        ):
            self.replies_sent += 1

    def service(self) -> int:
        """Act on every frame received so far, at the current time; the number received."""
        import can

        with self._lock:
            n = 0
            while True:
                msg = self.bus.recv(0)
                if msg is None:
                    break
                n += 1
                self.frames_received += 1
                if msg.is_error_frame:
                    continue
                if is_robot_node_id(msg.arbitration_id, msg.is_extended_id):
                    try:
                        dec = self.protocol.decode(msg)
                    except ProtocolError:
                        continue  # a node's firmware drops a frame that fails its checks
                    self.arduino.on_frame(dec, self.t)
                    continue
                if not self._moteus_alive or self.faults.silenced("moteus", self.t):
                    continue
                reply = self.moteus.handle(msg.arbitration_id, bytes(msg.data))
                if reply is not None:  # the reply first: the physics' work must not delay it
                    out = can.Message(
                        arbitration_id=reply.arbitration_id,
                        is_extended_id=reply.arbitration_id > 0x7FF,
                        is_fd=True,
                        bitrate_switch=True,
                        data=reply.data,
                        timestamp=self.t,
                    )
                    self._send("moteus", out, self.t)
                self._couple_tendon()
            return n

    # ---------------------------------------------------------------------- time
    def tick(self, t: float) -> None:
        """Advance from the current time to ``t`` and send what is due (module docstring)."""
        import can

        with self._lock:
            t_prev = self.t
            cfg = self.config
            self.ticks += 1
            self.moteus.advance_to(t)
            self.arduino.advance_to(t)
            self.esp32.advance_to(
                t,
                motor_torque_nm=self.moteus.torque,
                motor_velocity_rev_s=self.moteus.velocity,
                torque_constant=cfg.moteus.torque_constant_nm_per_a,
                bellows_moving=self.arduino.moving,
            )
            pipelined = self.realtime and isinstance(self.physics, ProcessPhysics)
            if not (pipelined and self._requested_t >= t - 1e-9 * cfg.tick_s):
                self.events.extend(self.physics.advance_to(t))
            if pipelined:
                self._await_physics(t)
                self._state = self.physics.state_at(t)  # the tick's own (the plant is ahead)
            else:
                self._state = self.physics.state()
            self.t = t
            if self._leg_update_due(t, self._next_leg_t):
                self._next_leg_t = t + cfg.leg_update_s
                self._follow_bellows()
            if self._last_target is not None or self._released is not None:
                # a stopped or faulted motor no longer holds the tendon
                self._couple_tendon()
            for i, spec, what in self.faults.scheduled(t_prev, t):
                self._fire(i, spec, what, t, can)
            nodes = (("pico", self.pico), ("arduino", self.arduino), ("esp32", self.esp32))
            if cfg.status_first:
                nodes = (nodes[1], nodes[0], nodes[2])
            for name, node in nodes:
                if not node.due(t) or self.faults.silenced(name, t):
                    if node.due(t):
                        node._schedule(t)
                    continue
                if name == "pico":
                    running = getattr(self.physics, "running", True)
                    if running and not self._drop_draw:
                        # draw 0 belongs to the drop's own tick (plant time 0), whose sample
                        # went out before the drop: the sample at plant tick n gets draw n
                        self._drop_draw = True
                        if math.isfinite(getattr(self.physics, "t_drop", math.nan)):
                            node.skip_compression_draw()
                    msg = node.sample(t, self._state, self.arduino.k_l, running=running)
                elif name == "arduino":
                    msg = node.status(t)
                else:
                    msg = node.power(t)
                self._send(name, msg, t)
            if self._delayed:
                self._delayed.sort()
                while self._delayed and self._delayed[0][0] <= t + 1e-12:
                    _, _, m = self._delayed.pop(0)
                    m.timestamp = t
                    self._transmit(m)
            if pipelined:  # the plant computes the next ticks while this one's frames go out
                for j in range(1, cfg.pipeline_ticks + 1):
                    t_next = t + j * cfg.tick_s
                    if t_next > self._requested_t + 1e-9 * cfg.tick_s:
                        self._requested_t = t_next
                        self.events.extend(self.physics.advance_to(t_next))

    def _await_physics(self, t: float) -> None:
        """Real time with a physics of its own process: the state at ``t`` was asked for at the
        end of the previous tick and is usually there; wait for it at most
        ``RobotConfig.physics_wait_s`` after the tick was due (asleep, acting on the frames that
        come meanwhile). A state that has not come then (the plant computing a new phase, a
        millisecond or more at a touchdown) is counted in :attr:`stale_ticks`, and the tick's
        samples report the newest state there is: a robot that waited longer would fall
        behind real time, and it could not catch up (every tick costs a round trip to the
        plant)."""
        # from the tick's scheduled wall time: a plant that falls behind makes stale samples,
        # never a growing lag
        t_end = self._tick_due_wall + self.config.physics_wait_s
        pump, fd = self._pump, self.physics.fileno()
        while not self.physics.wait_until(t, 0.0):
            left = t_end - time.monotonic()
            if left <= 0:
                self.stale_ticks += 1
                break
            # asleep until a frame or the physics' answer comes (never spinning: that would
            # take the core from the physics it waits for)
            if pump is not None:
                pump(left, wake=(fd,))
            else:
                self._wait_frame(left, wake=(fd,))
            self._service_and_reply()
        self.events.extend(self.physics.take_events())

    def _fire(self, i: int, spec, what: str, t: float, can) -> None:
        if spec.kind == "moteus_fault":
            self.moteus.inject_fault(spec.code)
            self.faults.note_action(i, t, f"moteus fault {spec.code}")
        elif spec.kind in ("error_frame", "bus_off"):
            err = CAN_ERR_PROT if spec.kind == "error_frame" else CAN_ERR_BUSOFF
            self._transmit(
                can.Message(
                    arbitration_id=err,
                    is_error_frame=True,
                    is_extended_id=False,
                    dlc=8,
                    data=bytes(8),
                    timestamp=t,
                )
            )
            self.faults.note_action(i, t, spec.kind)
        elif spec.kind == "reboot":
            if what == "start":
                self.faults.note_action(i, t, "reboot")
                if spec.node == "moteus":
                    self._moteus_alive = False
            else:
                if spec.node == "moteus":
                    self._moteus_alive = True
                    self.moteus = MoteusEmulator(
                        self.config.moteus_id,
                        self.config.moteus,
                        t=t,
                        position_rev=self.moteus.position,
                        load_torque=self._load_torque,
                    )
                else:
                    getattr(self, spec.node).reboot(t)

    # ------------------------------------------------------------------ real time
    def start(self, *, pump=None, inline_physics: bool = False) -> None:
        """Run on the wall clock from a thread (tick ``k`` at ``start + k * tick_s``), the
        physics from another (:class:`ThreadedPhysics`) unless it is a
        :class:`ProcessPhysics` or ``inline_physics``: then the bus thread itself calls the
        physics in each tick, as lockstep does (every command acts from the next tick, no
        sample is stale; a tick that computes a new phase of the plant, a millisecond or so,
        is that much late: :attr:`late_ticks`, :attr:`max_tick_lateness_s`). The interpreter's
        thread switch interval is lowered to 0.2 ms meanwhile, so that no thread holds the
        others (the bus, the controller) for the default 5 ms.

        ``pump``: the bus's relay when this thread is to run it
        (:meth:`firmware_bridge.sim.ipcbus.IpcHub.pump` of a hub made with ``thread=False``):
        the loop then waits for frames in ``pump(timeout_s)`` and calls ``pump(0)`` after
        each of its own sends, so a command and its reply cross no other thread."""
        import sys

        if self._thread is not None:
            raise RuntimeError("the simulated robot is already running")
        self._stop.clear()
        self._pump = pump
        self.realtime = True
        if not inline_physics and not isinstance(self.physics, ThreadedPhysics | ProcessPhysics):
            self.physics = ThreadedPhysics(self.physics)
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(min(self._switch_interval, 2e-4))
        self._thread = threading.Thread(target=self._run, name="sim-robot", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        tick = self.config.tick_s
        t_sim0 = self.t
        wall0 = time.monotonic()
        k = 0
        try:
            pump = self._pump
            while not self._stop.is_set():
                k += 1
                due = wall0 + k * tick
                while True:
                    self._service_and_reply()
                    left = due - time.monotonic()
                    if left <= 0 or self._stop.is_set():
                        break
                    # wake at once for a frame (a moteus command wants its reply now)
                    if self._wait_frame(min(left, tick)):
                        continue
                self._tick_due_wall = due
                late = time.monotonic() - due
                if late > tick:
                    self.late_ticks += 1
                self.max_tick_lateness_s = max(self.max_tick_lateness_s, late)
                self._grid = (t_sim0, k)
                self.tick(t_sim0 + k * tick)
                if pump is not None:
                    pump(0.0)
        except BaseException as exc:  # noqa: BLE001 - reported to the owner
            self.error = exc

    def _service_and_reply(self) -> None:
        """Act on the frames received; with the bus hub relayed here, send the replies at once."""
        if self.service() and self._pump is not None:
            self._pump(0.0)

    def _wait_frame(self, timeout: float, *, wake=()) -> bool:
        """Wait up to ``timeout`` for a frame (or until a file descriptor in ``wake`` is
        readable); whether a frame came."""
        import select

        if self._pump is not None:
            return self._pump(timeout, wake=wake) > 0
        try:
            bus_fd = self.bus.fileno()
            ready, _, _ = select.select([bus_fd, *wake], [], [], timeout)
        except (OSError, ValueError, NotImplementedError):
            time.sleep(timeout)
            return False
        return bus_fd in ready

    def stop(self) -> None:
        import sys

        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        if isinstance(self.physics, ThreadedPhysics):
            self.physics.close()
            self.physics = self.physics.inner
        if getattr(self, "_switch_interval", None) is not None:
            sys.setswitchinterval(self._switch_interval)
            self._switch_interval = None

    def close(self) -> None:
        self.stop()
        self.bus.shutdown()
