"""The hopping controller that runs on the Pi (asyncio).

Each control period (1 ms by default) it

1. drains the bus (:meth:`Backend.drain`), writes every frame to the log, decodes the robot's
   frames strictly and checks them (:mod:`firmware_bridge.safety`), and hands each Pico sample
   to the sample sinks (the sensor log; the ground estimator);
2. checks how old each node's newest frame is;
3. runs the hop: in flight it holds the pre-compression angle
   ``theta_hold = f_p^-1(sqrt(2 E_in / k_l), k_l)`` with ``k_l`` the stiffness the Arduino
   reports (so the energy put in stays ``E_in`` while the bellows move); a rising touch sensor
   releases the tendon (``theta_release``, below the taut point); ``liftoff_delay_s`` (150 ms)
   after the touch sample it retracts to ``theta_hold`` again. A hop runs from one sensed
   touchdown to the next. Every sample also goes to the ground estimator, if any; when it
   returns a stance's estimate (or hands one out through ``poll()``), the selector, if any,
   chooses the next stiffness setpoint at once;
4. sends the heartbeat (10 ms) and the stiffness setpoint (50 ms and on change);
5. sends the tendon motor its position command (with the moteus watchdog) and checks the reply:
   at once when the command changes (release, retract, a new hold angle, the stop), else every
   ``motor_period_s`` (4 ms: it feeds the 50 ms watchdog and brings the motor's state). In real
   time the exchange runs beside the loop (one at a time; its reply is checked in the period it
   arrives, its timeout bounds it), so a slow reply never holds the loop; in lockstep the reply
   comes at the same simulated time and the step waits for it.

A fault at any step latches the safe state (module :mod:`firmware_bridge.safety`): a moteus stop,
the bellows held, the heartbeat in ``safe`` mode with the reason; the controller keeps logging
and repeating the stop and the hold until :meth:`HoppingController.reset` or the end.

Timing is measured every period: the wake-up lateness against the schedule, the period, the
computation time (wall clock) and the moteus round trip; and per hop the touch-to-release
latency. A period that ends after the next one was due is not caught up: the missed periods
are skipped and counted (``missed_periods`` in ``summary.json``). ``hops.csv``,
``timing.csv``, ``samples.csv``, ``events.csv`` and ``summary.json`` are written at the end
(:meth:`HoppingController.write_tables`).
"""

from __future__ import annotations

import asyncio
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import can

from firmware_bridge.backend import BusError
from firmware_bridge.canlog import FrameLog, TendonTracker, classify, sample_from
from firmware_bridge.clock import RunQueueWait, collector_paused
from firmware_bridge.hooks import GroundEstimate, SensorSample
from firmware_bridge.protocol import (
    MalformedFrame,
    Protocol,
    ProtocolError,
    UnknownFrame,
    is_robot_node_id,
)
from firmware_bridge.safety import SafeReason, SafetyLatch, SafetyLimits
from firmware_bridge.tendon import (
    MODE_FAULT,
    MODE_POSITION,
    MODE_STOPPED,
    MODE_TIMEOUT,
    MotorReplyError,
    MotorReplyTimeout,
    MotorState,
    TendonMotor,
)
from hasta_ctrl.params import require_integer

__all__ = [
    "TIMING_COLUMNS",
    "ControllerConfig",
    "HopRecord",
    "HoppingController",
    "Phase",
    "SensorLog",
    "is_start_marker",
]

#: The fields of a row of :attr:`HoppingController.timing` (one per control period), in order:
#: the columns of ``timing.csv``. ``compute_s`` is wall time, ``compute_cpu_s`` the loop
#: thread's CPU time over the same span; ``queued_s`` (real time, Linux; else NaN) how long
#: the loop thread waited to run since the previous period began (runnable, the kernel running
#: something else first: :class:`~firmware_bridge.clock.RunQueueWait`).
TIMING_COLUMNS = (
    "t_sched_s",
    "t_wake_s",
    "lateness_s",
    "period_s",
    "compute_s",
    "moteus_rtt_s",
    "phase",
    "compute_cpu_s",
    "queued_s",
)

PREPARING_MODES = (2, 3, 4)  # moteus enabling, calibrating, calibration complete
PI_MODES = {"init": 0, "run": 1, "safe": 2, "shutdown": 3}


def is_start_marker(msg, protocol: Protocol) -> bool:
    """Whether ``msg`` is the controller's start marker: a valid ``PI_HEARTBEAT`` with
    ``boot = 1`` (:meth:`HoppingController.run`)."""
    if msg.is_error_frame or not is_robot_node_id(msg.arbitration_id, msg.is_extended_id):
        return False
    try:
        dec = protocol.decode(msg)
    except ProtocolError:
        return False
    return dec.name == "PI_HEARTBEAT" and bool(dec["boot"])


class Phase:
    STARTUP = "startup"
    FLIGHT = "flight"
    STANCE = "stance"
    SAFE = "safe"
    DONE = "done"


@dataclass(frozen=True)
class ControllerConfig:
    """What the controller does: energy ``E_in`` [J] per hop, the leg stiffness ``k_l`` [N/m]
    it commands (until a selector chooses), its period, the lift-off delay, the release angle
    (``release_margin_rev`` below the compression table's first angle), the velocity and
    acceleration limits of the release and retract moves (the moteus trajectory planner; a
    14 V / 10 A supply cannot feed full-torque moves),
    the moteus limits and the period of the motor's keep-alive exchange, the node periods, the
    time the nodes get to appear, the safety limits; ``tendon_lag_samples``: real time, how
    many Pico samples after the last one before moteus's reply a tendon switch takes effect
    (1 for a robot that acts from the next sample; the simulated robot's ``pipeline_ticks``,
    0 with its plant in its bus thread).
    """

    E_in: float = 0.97
    k_l: float = 4279.0
    period_s: float = 0.001
    liftoff_delay_s: float = 0.150
    release_margin_rev: float = 0.1
    release_velocity_rev_s: float = 15.0
    release_accel_rev_s2: float = 1000.0
    retract_velocity_rev_s: float = 5.0
    retract_accel_rev_s2: float = 200.0
    moteus_id: int = 1
    max_torque_nm: float = 2.0
    motor_period_s: float = 0.004
    watchdog_timeout_s: float = 0.05
    reply_timeout_s: float = 0.010
    heartbeat_period_s: float = 0.010
    setpoint_period_s: float = 0.050
    startup_timeout_s: float = 0.5
    safety: SafetyLimits = field(default_factory=SafetyLimits)
    tendon_lag_samples: int = 1

    def __post_init__(self):
        for name in (
            "E_in",
            "k_l",
            "period_s",
            "liftoff_delay_s",
            "release_velocity_rev_s",
            "release_accel_rev_s2",
            "retract_velocity_rev_s",
            "retract_accel_rev_s2",
            "max_torque_nm",
            "motor_period_s",
            "watchdog_timeout_s",
            "reply_timeout_s",
            "heartbeat_period_s",
            "setpoint_period_s",
            "startup_timeout_s",
        ):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        require_integer("ControllerConfig", "tendon_lag_samples", self.tendon_lag_samples, 0, 100)
        if not (math.isfinite(self.release_margin_rev) and self.release_margin_rev >= 0):
            raise ValueError("release_margin_rev must be >= 0")
        if not (isinstance(self.moteus_id, int) and 1 <= self.moteus_id < 0x20):
            raise ValueError(
                f"moteus_id must be 1..31 (ids from 0x20 up would collide with the robot's "
                f"frames, docs/can-protocol.md), got {self.moteus_id!r}"
            )
        if self.motor_period_s >= self.watchdog_timeout_s:
            raise ValueError(
                f"motor_period_s = {self.motor_period_s:g} s must be shorter than the moteus "
                f"watchdog_timeout_s = {self.watchdog_timeout_s:g} s"
            )


@dataclass
class HopRecord:
    """One hop, from its sensed touchdown to the next (SI units; NaN where not known)."""

    hop: int
    t_s: float  # controller time of the touchdown sample
    t_pico_s: float  # the touchdown on the Pico's clock
    k_l_cmd: float
    k_l_actual: float
    theta_hold_rev: float
    p_cmd_m: float
    E_in_cmd_j: float
    release_latency_s: float = math.nan
    # real time: the Pico times the tendon's release and retraction took effect (PI_TENDON)
    t_release_pico_s: float = math.nan
    t_retract_pico_s: float = math.nan
    stance_s: float = math.nan
    flight_s: float = math.nan
    max_compression_m: float = math.nan
    energy_j: float = math.nan
    max_motor_torque_nm: float = math.nan
    period_max_s: float = math.nan
    lateness_max_s: float = math.nan
    k_g_est: float = math.nan
    d_g_est: float = math.nan
    k_g_sd: float = math.nan
    d_g_sd: float = math.nan
    est_status: str = ""  # the estimator's status for this hop's stance ("" if none came)
    t_est_s: float = math.nan  # when the estimate came out (Pico time)
    k_l_chosen: float = math.nan  # the selector's answer to this hop's estimate
    complete: bool = False


class SensorLog:
    """A sample sink that keeps the sensor log (``t, touch, leg_compression_m`` first, the columns
    ``hasta estimate`` reads; docs/firmware-bridge.md)."""

    def __init__(self):
        self.rows: list[SensorSample] = []

    def update(self, sample: SensorSample) -> None:
        self.rows.append(sample)

    def frame(self):
        import pandas as pd

        return pd.DataFrame(
            [asdict(r) for r in self.rows], columns=list(SensorSample.__dataclass_fields__)
        )


@dataclass
class _NodeWatch:
    last_t: float = math.nan  # controller time of the last valid frame
    counter: int | None = None
    seen: bool = False


class HoppingController:
    """The controller on ``backend`` with the compression LUT ``lut``
    (a :class:`~firmware_bridge.compression.CompressionMap`).

    ``sinks`` get every sample; ``estimator`` (a
    :class:`~firmware_bridge.hooks.GroundEstimator`) gets them too and is asked for a summary
    after each stance; ``selector`` (a :class:`~firmware_bridge.hooks.StiffnessSelector`)
    chooses the stiffness from that summary. ``log`` is the frame log (:class:`FrameLog`, or
    :class:`~firmware_bridge.canlog.ProcessFrameLog` in real time).
    """

    #: The longest the final stop waits for the motor to report stopped [s].
    FINAL_STOP_S = 0.2
    #: How long the start waits for its marker's echo [s].
    START_MARKER_WAIT_S = 0.5
    #: Real time: the interpreter's thread switch interval during a run [s] (the default
    #: 5 ms would let a worker thread hold the loop for a whole moteus reply timeout).
    SWITCH_INTERVAL_S = 2e-4

    def __init__(
        self,
        backend,
        lut,
        config: ControllerConfig | None = None,
        *,
        log: FrameLog | None = None,
        sinks=(),
        estimator=None,
        selector=None,
        protocol: Protocol | None = None,
    ):
        self.backend = backend
        self.clock = backend.clock
        self.lut = lut
        self.config = cfg = config or ControllerConfig()
        self.log = log
        self.protocol = protocol or Protocol()
        self.protocol.message("PICO_SAMPLE")  # load the DBC now, not in the first period
        self.sensor_log = SensorLog()
        self.sinks = [self.sensor_log, *sinks]
        self.estimator = estimator
        self._estimator_poll = getattr(estimator, "poll", None)
        self.selector = selector
        self.estimates: list[dict] = []  # every stance summary, with the selector's answer
        self.motor = TendonMotor(
            backend.moteus_transport,
            self.clock,
            moteus_id=cfg.moteus_id,
            max_torque_nm=cfg.max_torque_nm,
            watchdog_timeout_s=cfg.watchdog_timeout_s,
            reply_timeout_s=cfg.reply_timeout_s,
        )
        lo, hi = lut.k_l_range
        if not lo <= cfg.k_l <= hi:
            raise ValueError(
                f"k_l = {cfg.k_l:g} N/m is outside the compression table [{lo:g}, {hi:g}] N/m"
            )
        self._theta_cache: tuple[float, float] | None = None
        self.theta_hold(cfg.k_l)  # E_in reachable at the starting leg, or a clear error now
        self.latch = SafetyLatch()
        self.phase = Phase.STARTUP
        self.k_l_cmd = float(cfg.k_l)
        self.k_l_actual = math.nan
        self.arduino_moving = False
        self.motor_state: MotorState | None = None
        self.theta_cmd: float | None = None
        self.hop = 0
        self.hops: list[HopRecord] = []
        self.hops_complete = 0  # how many of them are complete (counted in _close_hop)
        self.events: list[dict] = []
        self.timing: list[tuple] = []
        self._watch = {n: _NodeWatch() for n in ("pico", "arduino", "esp32")}
        self._pico_offset = math.inf  # controller time - Pico time, smallest seen
        self._last_touch = 0
        self._touch_t = math.nan
        self._touch_pico_t = math.nan
        self._stance_end_pico_t = math.nan
        self._hb_counter = 0
        self._sp_counter = 0
        self._seq = 0
        self._next_heartbeat = 0.0
        self._next_setpoint = 0.0
        self._setpoint_dirty = True
        self._energy_last = math.nan
        self._energy_hop = 0.0
        self._stop_requested: str | None = None
        self._shutdown = False
        self._prev_wake = math.nan
        self._run_queue = None  # real time: the loop thread's RunQueueWait, while it runs
        self._queued_total = math.nan
        self._hop_period_max = 0.0
        self._hop_lateness_max = 0.0
        self._hop_torque_max = 0.0
        self._hop_comp_max = -math.inf
        self.frames_seen = 0
        self.missed_periods = 0
        self._last_motor_command = None
        self._next_motor = 0.0
        self._motor_task: asyncio.Future | None = None
        self._carry: list = []  # frames after the start marker, for the first period
        self._startup_late = 0  # moteus replies late during start-up (not a fault there)
        self._exchange_seq = 0
        self._motor_state_seq = -1
        self._shutdown_seq: int | None = None
        self.start_marker_seen = False
        # real time: the tendon switches reported (PI_TENDON) and when they took effect
        self._tendon = TendonTracker(lag=cfg.tendon_lag_samples)
        self._tendon_state: str | None = None  # "release" or "retract": the last reported
        self._td_counter = 0

    # ------------------------------------------------------------------ public API
    def theta_hold(self, k_l: float) -> float:
        """``f_p^-1(sqrt(2 E_in / k_l), k_l)`` [rev] (recomputed only when ``k_l`` changes)."""
        cached = self._theta_cache
        if cached is not None and cached[0] == k_l:
            return cached[1]
        theta = self.lut.precompression_theta(self.config.E_in, k_l)
        self._theta_cache = (k_l, theta)
        return theta

    def theta_release(self, k_l: float) -> float:
        return self.lut.theta_range(k_l)[0] - self.config.release_margin_rev

    def request_stop(self, why: str = "stop requested") -> None:
        """Ask the loop to make a safe stop and end (what Ctrl-C and SIGTERM do)."""
        if self._stop_requested is None:
            self._stop_requested = why

    @property
    def stop_reason(self) -> str | None:
        """Why the run ended: ``done``, ``SIGINT``, ``SIGTERM``, ``safe state: <reason>``
        (``end_after_safe_s``) or a request's text (None while it runs)."""
        return self._stop_requested

    def reset(self) -> bool:
        """Clear the safe-state latch (an explicit operator action). Refused (False) while a
        node is still silent; afterwards the controller starts again from ``startup``."""
        now = self.clock.now()
        if self._stale(now):
            return False
        state = self.latch.reset()
        if state is not None:
            self._event(now, "reset", f"cleared {state.reason.label}")
            self.phase = Phase.STARTUP
            self._startup_t0 = now
        return True

    @property
    def safe(self):
        return self.latch.state

    # ------------------------------------------------------------------- events
    def _event(self, t: float, kind: str, detail: str = "") -> None:
        self.events.append({"t_s": t, "kind": kind, "detail": detail})

    def _trip(self, reason: SafeReason, detail: str) -> None:
        now = self.clock.now()
        if self.latch.trip(reason, now, detail):
            self._event(now, "safe", f"{reason.label}: {detail}")
            self.phase = Phase.SAFE
            self._setpoint_dirty = True
            self._next_heartbeat = now  # tell the nodes at once

    # ----------------------------------------------------------------- frames in
    def _log_frame(self, msg) -> None:
        """Every frame the bus delivers: counted and written to the log, before anything else."""
        self.frames_seen += 1
        if self.log is not None:
            self.log.write(msg)

    def _process_frames(self) -> None:
        now = self.clock.now()
        frames = self.backend.drain()
        if self._carry:
            frames, self._carry = self._carry + frames, []
        for msg in frames:
            self._log_frame(msg)
            kind = classify(msg, (self.config.moteus_id,))
            if kind == "error":
                aid = msg.arbitration_id
                what = "bus-off" if aid & 0x40 else f"error frame 0x{aid:X}"
                self._trip(SafeReason.BUS_ERROR, what)
                continue
            if kind in ("moteus_command", "moteus_reply"):
                # the moteus transport handles its own traffic; here only a reported tendon
                # switch's reply, which says when the switch took effect
                switch = self._tendon.moteus(kind)
                if switch is not None:
                    self._on_tendon(switch)
                continue
            if kind == "unknown":
                self._trip(
                    SafeReason.UNKNOWN_FRAME,
                    f"frame id 0x{msg.arbitration_id:X} belongs to no node",
                )
                continue
            try:
                dec = self.protocol.decode(msg)
            except UnknownFrame as exc:
                self._trip(SafeReason.UNKNOWN_FRAME, str(exc))
                continue
            except (MalformedFrame, ProtocolError) as exc:
                self._trip(SafeReason.MALFORMED_FRAME, str(exc))
                continue
            t_rx = self.clock.frame_time(msg)
            if dec.name == "PICO_SAMPLE":
                self._tendon.pico(dec["counter"])
                self._on_pico(dec, t_rx, now)
            elif dec.name == "ARDUINO_STATUS":
                self._on_node("arduino", dec, now)
                self.k_l_actual = float(dec["k_l_actual"])
                self.arduino_moving = bool(dec["moving"])
                if dec["fault"]:
                    self._trip(SafeReason.ARDUINO_FAULT, f"Arduino fault {int(dec['fault'])}")
            elif dec.name == "ESP32_POWER":
                self._on_node("esp32", dec, now)
                self._on_power(dec)
            elif dec.name == "PI_TENDON":  # our own report, in its place on the bus
                self._tendon.tendon(dec["retract"])
            # PI_HEARTBEAT and ARDUINO_SETPOINT are our own frames, seen again on the bus.

    def _on_node(self, node: str, dec, now: float) -> None:
        w = self._watch[node]
        counter = int(dec["counter"])
        if w.seen and dec["boot"]:
            self._trip(SafeReason.NODE_REBOOT, f"{node} restarted")
        elif w.counter is not None and counter != (0 if w.counter >= 14 else w.counter + 1):
            self._trip(SafeReason.COUNTER_GAP, f"{node} alive counter {w.counter} -> {counter}")
        w.counter = counter
        w.last_t = now
        w.seen = True

    def _on_power(self, dec) -> None:
        v = float(dec["bus_voltage"])
        lo, hi = self.config.safety.bus_voltage_v
        if not lo <= v <= hi:
            self._trip(SafeReason.POWER, f"bus voltage {v:.2f} V outside [{lo:g}, {hi:g}] V")
        e = float(dec["energy"])
        if math.isfinite(self._energy_last):  # signed difference modulo the 6553.6 J wrap
            self._energy_hop += (e - self._energy_last + 3276.8) % 6553.6 - 3276.8
        self._energy_last = e

    def _on_pico(self, dec, t_rx: float, now: float) -> None:
        w = self._watch["pico"]
        lim = self.config.safety
        counter = int(dec["counter"])
        if w.seen and dec["boot"]:
            self._trip(SafeReason.NODE_REBOOT, "pico restarted")
        elif w.counter is not None:
            gap = counter - w.counter - 1
            if gap < 0 or gap > lim.pico_max_gap:
                self._trip(SafeReason.PICO_GAP, f"sample counter {w.counter} -> {counter}")
        w.counter = counter
        w.last_t = now
        w.seen = True
        t_pico = counter / 1000.0
        self._pico_offset = min(self._pico_offset, t_rx - t_pico)
        age = now - (t_pico + self._pico_offset)
        if age > lim.pico_max_age_s and self.phase != Phase.STARTUP:  # start-up drains backlog
            self._trip(SafeReason.PICO_LATE, f"sample {counter} is {age * 1e3:.1f} ms old")
        sample = sample_from(dec, self.k_l_actual)
        for sink in self.sinks:
            sink.update(sample)
        if self.estimator is not None:
            est = self.estimator.update(sample)
            if est is not None:
                self._on_estimate(est)
        self._hop_comp_max = max(self._hop_comp_max, sample.leg_compression_m)
        rising = sample.touch and not self._last_touch
        falling = self._last_touch and not sample.touch
        self._last_touch = sample.touch
        if rising and self.phase == Phase.FLIGHT:
            self._touchdown(sample, t_pico + self._pico_offset)
        elif falling and self.phase in (Phase.STANCE, Phase.FLIGHT) and self.hops:
            self._stance_end(sample)

    def _on_tendon(self, switch) -> None:
        """A reported tendon switch took effect (``canlog.TendonSwitch``): into the hop's record
        and to the estimator (if it takes switches: ``tendon``, hooks.py)."""
        if self.hops:
            setattr(self.hops[-1], f"t_{switch.kind}_pico_s", switch.t)
        tell = getattr(self.estimator, "tendon", None) if self.estimator is not None else None
        if tell is not None:
            tell(switch)

    # ------------------------------------------------------------------ the hop
    def _touchdown(self, sample: SensorSample, t_sample: float) -> None:
        now = self.clock.now()
        if self.hops:
            prev = self.hops[-1]
            prev.flight_s = sample.t - self._stance_end_pico_t
            self._close_hop(prev)
        self.hop += 1
        k_act = self.k_l_actual if math.isfinite(self.k_l_actual) else self.k_l_cmd
        theta = self.theta_cmd if self.theta_cmd is not None else math.nan
        p = self.lut.p(theta, k_act) if math.isfinite(theta) else math.nan
        rec = HopRecord(
            hop=self.hop,
            t_s=t_sample,
            t_pico_s=sample.t,
            k_l_cmd=self.k_l_cmd,
            k_l_actual=k_act,
            theta_hold_rev=theta,
            p_cmd_m=p,
            E_in_cmd_j=0.5 * k_act * p * p,
        )
        rec.release_latency_s = now - t_sample
        self.hops.append(rec)
        self._touch_t = t_sample
        self._touch_pico_t = sample.t
        self._hop_comp_max = sample.leg_compression_m
        self.phase = Phase.STANCE
        self.theta_cmd = self.theta_release(k_act)
        self._event(now, "release", f"hop {self.hop} touch at {sample.t:.3f} s (Pico)")

    def _stance_end(self, sample: SensorSample) -> None:
        rec = self.hops[-1]
        if not math.isnan(rec.stance_s):
            return
        rec.stance_s = sample.t - self._touch_pico_t
        self._stance_end_pico_t = sample.t

    def _hop_of(self, est: GroundEstimate) -> HopRecord | None:
        """The hop whose stance ``est`` summarizes: the one that began at its touch sample
        (else the last one that began before the estimate came out)."""
        for rec in reversed(self.hops):
            if rec.t_pico_s == est.t_touch_s:
                return rec
        for rec in reversed(self.hops):
            if rec.t_pico_s <= est.t_s:
                return rec
        return None

    def _take_estimates(self, fetch, now: float) -> None:
        """The summaries ``fetch()`` (the estimator's ``poll`` or ``close``) hands out, each to
        :meth:`_on_estimate`. If it raises ``RuntimeError`` (an estimator of its own process
        failed), that is recorded as an ``estimator`` event and the run goes on without it, at
        the stiffness it has (no further choice is made)."""
        try:
            ests = fetch() or ()
        except RuntimeError as exc:
            self._event(now, "estimator", f"{exc}; the stiffness stays at {self.k_l_cmd:g} N/m")
            self.estimator = None
            self._estimator_poll = None
            return
        for est in ests:
            self._on_estimate(est)

    def _on_estimate(self, est: GroundEstimate) -> None:
        """A stance summary: into its hop's record; if usable, to the selector, whose answer
        becomes the setpoint now (not while the safe state holds the bellows)."""
        now = self.clock.now()
        rec = self._hop_of(est)
        if rec is not None:
            rec.est_status, rec.t_est_s = est.status, est.t_s
            if est.status == "ok":
                rec.k_g_est, rec.d_g_est = est.k_g, est.d_g
                rec.k_g_sd, rec.d_g_sd = est.k_g_sd, est.d_g_sd
        k_new, applied = math.nan, False
        if self.selector is not None and est.status == "ok":
            k_new = float(self.selector.choose(est, k_l_current=self.k_l_cmd))
            if rec is not None:
                rec.k_l_chosen = k_new
            lo, hi = self.lut.k_l_range
            if not (math.isfinite(k_new) and lo <= k_new <= hi):
                self._event(
                    now, "selector", f"refused k_l = {k_new!r} outside [{lo:g}, {hi:g}] N/m"
                )
            elif k_new != self.k_l_cmd:
                if self.latch.latched or self._shutdown:
                    self._event(now, "selector", f"{k_new:g} N/m not applied: the bellows are held")
                else:
                    self._event(now, "stiffness", f"{self.k_l_cmd:g} -> {k_new:g} N/m")
                    self.k_l_cmd = k_new
                    self._setpoint_dirty = True
                    applied = True
        row = {"hop": rec.hop if rec is not None else 0, **est.row(k_new)}
        row["t_applied_s"] = now if applied else math.nan
        self.estimates.append(row)

    def _close_hop(self, rec: HopRecord) -> None:
        rec.max_compression_m = self._hop_comp_max
        rec.energy_j = self._energy_hop
        rec.max_motor_torque_nm = self._hop_torque_max
        rec.period_max_s = self._hop_period_max
        rec.lateness_max_s = self._hop_lateness_max
        if not rec.complete:
            self.hops_complete += 1
        rec.complete = True
        self._energy_hop = 0.0
        self._hop_torque_max = 0.0
        self._hop_period_max = 0.0
        self._hop_lateness_max = 0.0

    def _run_hop(self, now: float) -> None:
        if self.phase == Phase.STANCE and now >= self._touch_t + self.config.liftoff_delay_s - 1e-9:
            self.phase = Phase.FLIGHT
            self._event(now, "retract", f"hop {self.hop}")
        if self.phase == Phase.FLIGHT:
            k_act = self.k_l_actual if math.isfinite(self.k_l_actual) else self.k_l_cmd
            self.theta_cmd = self.theta_hold(k_act)

    # ------------------------------------------------------------------ checks
    def _stale(self, now: float) -> str | None:
        lim = self.config.safety
        for node, limit in (
            ("pico", lim.pico_timeout_s),
            ("arduino", lim.arduino_timeout_s),
            ("esp32", lim.esp32_timeout_s),
        ):
            w = self._watch[node]
            if not w.seen or now - w.last_t > limit + 1e-9:
                return node
        return None

    def _check_timeouts(self, now: float) -> None:
        lim = self.config.safety
        reasons = {
            "pico": SafeReason.PICO_SILENT,
            "arduino": SafeReason.ARDUINO_SILENT,
            "esp32": SafeReason.ESP32_SILENT,
        }
        for node, limit in (
            ("pico", lim.pico_timeout_s),
            ("arduino", lim.arduino_timeout_s),
            ("esp32", lim.esp32_timeout_s),
        ):
            w = self._watch[node]
            if w.seen and now - w.last_t > limit + 1e-9:
                self._trip(reasons[node], f"no {node} frame for {(now - w.last_t) * 1e3:.1f} ms")

    def _check_motor(self, st: MotorState, phase: Phase) -> None:
        """Trip on a moteus fault or timeout, or on a mode the command did not ask for:
        ``phase`` is the controller's phase when the command went out (in real time a stop
        sent in the start-up may be answered after the run began: stopped is right then)."""
        if st.mode == MODE_FAULT:
            self._trip(SafeReason.MOTEUS_FAULT, f"moteus fault {st.fault}")
        elif st.mode == MODE_TIMEOUT:
            self._trip(SafeReason.MOTEUS_FAULT, "moteus watchdog timeout (mode 11)")
        elif phase in (Phase.FLIGHT, Phase.STANCE) and st.mode not in (
            MODE_POSITION,
            *PREPARING_MODES,
        ):
            self._trip(SafeReason.MOTEUS_FAULT, f"moteus in {st.mode_name} mode")

    # ---------------------------------------------------------------- frames out
    def _send(self, name: str, signals: dict) -> None:
        try:
            self.backend.send(self.protocol.encode(name, signals, timestamp=self.clock.now()))
        except BusError as exc:
            self._trip(SafeReason.BUS_ERROR, str(exc))

    def _send_periodic(self, now: float) -> None:
        cfg = self.config
        if now >= self._next_heartbeat - 1e-9:
            if self._shutdown:
                mode = PI_MODES["shutdown"]
            elif self.latch.latched:
                mode = PI_MODES["safe"]
            elif self.phase == Phase.STARTUP:
                mode = PI_MODES["init"]
            else:
                mode = PI_MODES["run"]
            reason = self.latch.state.reason if self.latch.latched else SafeReason.NONE
            self._send(
                "PI_HEARTBEAT",
                {
                    "counter": self._hb_counter,
                    "boot": 0,
                    "mode": mode,
                    "safe_reason": int(reason),
                    "hop": self.hop % 65536,
                },
            )
            self._hb_counter = 0 if self._hb_counter >= 14 else self._hb_counter + 1
            self._next_heartbeat = now + cfg.heartbeat_period_s
        if self._setpoint_dirty or now >= self._next_setpoint - 1e-9:
            hold = self.latch.latched or self._shutdown
            if self._setpoint_dirty:
                self._seq = (self._seq + 1) % 256
            self._send(
                "ARDUINO_SETPOINT",
                {
                    "counter": self._sp_counter,
                    "boot": 0,
                    "hold": int(hold),
                    "k_l_setpoint": self.k_l_cmd,
                    "seq": self._seq,
                },
            )
            self._sp_counter = 0 if self._sp_counter >= 14 else self._sp_counter + 1
            self._next_setpoint = now + cfg.setpoint_period_s
            self._setpoint_dirty = False

    def _report_tendon(self, command) -> None:
        """Real time: a ``PI_TENDON`` frame just before the moteus command that switches the
        tendon (a stance command after a flight one: release; a flight one after a stance one:
        retract), so that the estimator learns when the switch took effect
        (:class:`~firmware_bridge.canlog.TendonTracker`) and a replay of the log too."""
        if command == ("stop",):
            return
        stance = bool(command[0])
        if stance == (self._tendon_state == "release"):
            return
        if not stance and self._tendon_state is None:
            return  # the first flight hold: nothing was released
        self._tendon_state = "release" if stance else "retract"
        self._send(
            "PI_TENDON",
            {"counter": self._td_counter, "boot": 0, "retract": 0 if stance else 1,
             "hop": self.hop % 65536},
        )  # fmt: skip
        self._td_counter = 0 if self._td_counter >= 14 else self._td_counter + 1

    def _motor_command_key(self):
        """What the motor is to do now; a change is sent at once, not at the next period."""
        if self.latch.latched or self._shutdown or self.theta_cmd is None:
            return ("stop",)
        return (self.phase == Phase.STANCE, self.theta_cmd)

    async def _motor_exchange(self, now: float) -> float:
        """One moteus exchange; returns its round trip (wall seconds)."""
        w0 = time.perf_counter()
        phase = self.phase  # the reply is judged against the command it answers
        self._exchange_seq += 1
        seq = self._exchange_seq
        if self._shutdown and self._shutdown_seq is None:
            self._shutdown_seq = seq  # the first exchange of the safe stop
        try:
            if self.latch.latched or self._shutdown or self.theta_cmd is None:
                st = await self.motor.stop()
            elif self.phase == Phase.STANCE:
                st = await self.motor.hold(
                    self.theta_cmd,
                    velocity_limit=self.config.release_velocity_rev_s,
                    accel_limit=self.config.release_accel_rev_s2,
                )
            else:
                st = await self.motor.hold(
                    self.theta_cmd,
                    velocity_limit=self.config.retract_velocity_rev_s,
                    accel_limit=self.config.retract_accel_rev_s2,
                )
        except MotorReplyTimeout as exc:
            if self.phase == Phase.STARTUP and not self.latch.latched:
                # nothing moves yet (the motor is commanded stopped): ask again next period;
                # the start-up timeout bounds it
                self._startup_late += 1
                return time.perf_counter() - w0
            self._trip(SafeReason.MOTEUS_NO_REPLY, str(exc))
            return time.perf_counter() - w0
        except MotorReplyError as exc:
            self._trip(SafeReason.MOTEUS_NO_REPLY, str(exc))
            return time.perf_counter() - w0
        except (BusError, OSError, can.CanError) as exc:
            self._trip(SafeReason.BUS_ERROR, f"moteus frame not sent: {exc}")
            return time.perf_counter() - w0
        self.motor_state = st
        self._motor_state_seq = seq  # the exchange this state answers
        self._hop_torque_max = max(self._hop_torque_max, abs(st.torque_nm))
        if not self.latch.latched:
            self._check_motor(st, phase)
        return time.perf_counter() - w0

    # -------------------------------------------------------------------- the loop
    async def _startup_step(self, now: float) -> None:
        if now - self._startup_t0 > self.config.startup_timeout_s:
            missing = self._stale(now)
            limit = f"{self.config.startup_timeout_s:g} s"
            if missing:
                self._trip(
                    SafeReason[f"{missing.upper()}_SILENT"],
                    f"{missing} did not appear within {limit}",
                )
            elif self.motor_state is None:
                self._trip(SafeReason.MOTEUS_NO_REPLY, f"moteus did not answer within {limit}")
            else:
                self._trip(SafeReason.MOTEUS_FAULT, "moteus did not reach position mode")
            return
        if (
            self._stale(now) is None
            and self.motor_state is not None
            and self.motor_state.mode == MODE_STOPPED
        ):
            self.phase = Phase.FLIGHT
            self.theta_cmd = self.theta_hold(
                self.k_l_actual if math.isfinite(self.k_l_actual) else self.k_l_cmd
            )
            late = f" ({self._startup_late} late moteus replies at start-up)"
            self._event(
                now,
                "run",
                f"holding {self.theta_cmd:.4f} rev" + (late if self._startup_late else ""),
            )

    async def step(self, t_sched: float) -> None:
        """One control period scheduled at ``t_sched`` (the clock is already there)."""
        w0, c0 = time.perf_counter(), time.thread_time()
        queued_total = self._run_queue.total_s() if self._run_queue is not None else math.nan
        queued, self._queued_total = queued_total - self._queued_total, queued_total
        now = self.clock.now()
        period = now - self._prev_wake if math.isfinite(self._prev_wake) else math.nan
        self._prev_wake = now
        lateness = now - t_sched
        self._process_frames()
        if self._estimator_poll is not None:
            self._take_estimates(self._estimator_poll, now)
        if self.phase != Phase.STARTUP and not self.latch.latched:
            self._check_timeouts(now)
        if self._stop_requested is not None and not self._shutdown:
            self._shutdown = True
            self._event(now, "shutdown", self._stop_requested)
            if not self.latch.latched:
                self.latch.trip(SafeReason.SHUTDOWN, now, self._stop_requested)
            self.phase = Phase.SAFE
            self._next_heartbeat = now
            self._setpoint_dirty = True
        if self.phase == Phase.STARTUP and not self.latch.latched:
            await self._startup_step(now)
        elif not self.latch.latched:
            self._run_hop(now)
        self._send_periodic(now)
        rtt = math.nan
        command = self._motor_command_key()
        due = command != self._last_motor_command or now >= self._next_motor - 1e-9
        if self.clock.lockstep:  # the reply comes at the same simulated time: wait for it
            if due:
                rtt = await self._motor_exchange(now)
        else:  # real time: the exchange runs beside the loop, one at a time
            task = self._motor_task
            if task is not None and task.done():
                self._motor_task = None
                rtt = task.result()
            if self._motor_task is not None:
                due = False  # still waiting (the reply timeout bounds it)
            elif due:
                self._report_tendon(command)
                self._motor_task = asyncio.ensure_future(self._motor_exchange(now))
        if due:
            self._last_motor_command = command
            self._next_motor = now + self.config.motor_period_s
        compute = time.perf_counter() - w0
        compute_cpu = time.thread_time() - c0  # the loop's own work (compute: wall time)
        if math.isfinite(period):
            self._hop_period_max = max(self._hop_period_max, period)
        self._hop_lateness_max = max(self._hop_lateness_max, lateness)
        self.timing.append(
            (t_sched, now, lateness, period, compute, rtt, self.phase, compute_cpu, queued)
        )

    async def run(
        self,
        *,
        hops: int | None = None,
        duration_s: float | None = None,
        handle_signals: bool = False,
        end_after_safe_s: float | None = None,
    ) -> None:
        """Run until ``hops`` hops are complete, ``duration_s`` has passed, or a stop request;
        then a safe stop (motor stopped, bellows held, heartbeat ``shutdown``) and a final
        drain so that the log holds every frame up to the stop. With ``handle_signals``,
        SIGINT and SIGTERM request the stop. ``end_after_safe_s``: end that long after the
        safe state latched (an unattended run; without it the latch holds until
        :meth:`reset` or the end)."""
        cfg = self.config
        loop = asyncio.get_running_loop()
        installed = []
        frozen = not self.clock.lockstep
        switch_interval = sys.getswitchinterval()
        if frozen:
            # real time: no collector pauses while the loop runs (what exists now, imports and
            # tables, ~100k objects, out of its reach; clock.collector_paused). And a worker
            # thread holds the interpreter for at most 0.2 ms when the loop wants it, not the
            # default 5 ms (a whole moteus timeout).
            paused = collector_paused().__enter__()
            sys.setswitchinterval(min(switch_interval, self.SWITCH_INTERVAL_S))
            self._run_queue = RunQueueWait()  # this thread's: the loop's
        if handle_signals:
            import signal

            for sig in (signal.SIGINT, signal.SIGTERM):
                installed.append((sig, signal.getsignal(sig)))
                loop.add_signal_handler(sig, self.request_stop, signal.Signals(sig).name)
        try:
            await self._start_marker()
            t0 = self.clock.now()
            self._startup_t0 = t0
            self._next_heartbeat = t0
            self._next_setpoint = t0
            self._event(t0, "start", f"E_in = {cfg.E_in:g} J, k_l = {cfg.k_l:g} N/m")
            k = 0
            while True:
                t_sched = t0 + k * cfg.period_s
                await self.clock.sleep_until(t_sched)
                await self.step(t_sched)
                k += 1
                now = self.clock.now()
                behind = int((now - t0) / cfg.period_s + 1e-9) - k + 1
                if behind > 0:  # a late period: skip the ones already missed, never catch up
                    self.missed_periods += behind
                    k += behind
                done_hops = hops is not None and self.hops_complete >= hops
                done_time = duration_s is not None and now - t0 >= duration_s - 1e-9
                if self._shutdown:
                    break
                if (done_hops or done_time) and self._stop_requested is None:
                    self.request_stop("done")
                st = self.latch.state
                if (
                    end_after_safe_s is not None
                    and st is not None
                    and now - st.t >= end_after_safe_s - 1e-9
                    and self._stop_requested is None
                ):
                    self.request_stop(f"safe state: {st.reason.label}")
            await self._final_stop(t0 + k * cfg.period_s)
        finally:
            import signal

            for sig, old in installed:
                loop.remove_signal_handler(sig)
                signal.signal(sig, old if old is not None else signal.SIG_DFL)
            if frozen:
                paused.__exit__(None, None, None)
                sys.setswitchinterval(switch_interval)
                self._run_queue.close()
                self._run_queue = None

    async def _start_marker(self) -> None:
        """Mark where the run starts: a ``PI_HEARTBEAT`` with ``boot = 1`` (mode init). Every
        frame the bus delivered before its echo is stale: logged, not acted on. The frames after
        it are the run's (the first period takes them), which is how a replay of the log finds
        the samples the controller saw (``firmware_bridge.replay``). What the bus holds already
        is taken (logged) first: a full receive buffer would drop the echo (the robot's bus
        hub drops what a client's socket cannot take)."""
        for msg in self.backend.drain():  # stale: before the marker
            self._log_frame(msg)
        self._send(
            "PI_HEARTBEAT",
            {
                "counter": self._hb_counter,
                "boot": 1,
                "mode": PI_MODES["init"],
                "safe_reason": 0,
                "hop": 0,
            },
        )
        self._hb_counter = 0 if self._hb_counter >= 14 else self._hb_counter + 1
        # the echo comes after everything the bus delivered since it was opened (real time:
        # a second or two of the robot's frames while the estimator, the log and the loop
        # started), so the wait is generous; nothing runs meanwhile
        deadline = self.clock.now() + self.START_MARKER_WAIT_S
        while True:
            frames = self.backend.drain()
            for i, msg in enumerate(frames):
                self._log_frame(msg)
                if is_start_marker(msg, self.protocol):
                    self.start_marker_seen = True
                    self._carry = frames[i + 1 :]
                    return
            if self.clock.now() >= deadline:
                self._event(self.clock.now(), "start", "the start marker's echo was not seen")
                return
            await self.clock.sleep_until(self.clock.now() + 0.0005)

    async def _final_stop(self, t_next: float) -> None:
        """Repeat the stop until the motor reports stopped (a few periods; at most
        ``FINAL_STOP_S`` when replies are late or missing), then drain the bus once more so
        that the last frames are logged."""
        cfg = self.config
        n = max(10, int(self.FINAL_STOP_S / cfg.period_s))
        for k in range(n):
            await self.clock.sleep_until(t_next + k * cfg.period_s)
            await self.step(t_next + k * cfg.period_s)
            if (
                self.motor_state is not None
                and self.motor_state.mode == MODE_STOPPED
                and self._shutdown_seq is not None
                and self._motor_state_seq >= self._shutdown_seq
            ):  # a reply to the safe stop's own exchange, not a state from before it
                break
        if self._motor_task is not None:  # the last exchange (bounded by the reply timeout)
            await self._motor_task
            self._motor_task = None
        await self.clock.sleep_until(self.clock.now() + cfg.period_s)
        self._process_frames()
        close = getattr(self.estimator, "close", None)
        if close is not None:  # summaries still in the works: recorded, not applied
            self._take_estimates(close, self.clock.now())
        self.phase = Phase.DONE
        self._event(
            self.clock.now(), "stopped", self.latch.state.reason.label if self.latch.state else ""
        )

    # ------------------------------------------------------------------ tables
    def hops_frame(self):
        import pandas as pd

        return pd.DataFrame(
            [asdict(h) for h in self.hops], columns=list(HopRecord.__dataclass_fields__)
        )

    def timing_frame(self):
        import pandas as pd

        return pd.DataFrame(self.timing, columns=list(TIMING_COLUMNS))

    def summary(self) -> dict:
        import numpy as np

        tf = self.timing_frame()
        run = tf[tf["phase"].isin([Phase.FLIGHT, Phase.STANCE])]
        per = run["period_s"].to_numpy(dtype=float)
        per = per[np.isfinite(per)]
        jitter = np.abs(per - self.config.period_s)
        lat = [h.release_latency_s for h in self.hops]

        def q(a, p):
            a = np.asarray(a, dtype=float)
            a = a[np.isfinite(a)]
            return float(np.quantile(a, p)) if len(a) else math.nan

        return {
            "clock": "lockstep" if self.clock.lockstep else "realtime",
            "steps": len(tf),
            "missed_periods": self.missed_periods,
            "hops_complete": int(sum(h.complete for h in self.hops)),
            "frames": self.frames_seen,
            "safe_state": None
            if self.latch.state is None
            else {
                "reason": self.latch.state.reason.label,
                "t_s": self.latch.state.t,
                "detail": self.latch.state.detail,
            },
            "period_jitter_p50_s": q(jitter, 0.5),
            "period_jitter_p99_s": q(jitter, 0.99),
            "period_jitter_max_s": float(jitter.max()) if len(jitter) else math.nan,
            "lateness_p99_s": q(run["lateness_s"].to_numpy(dtype=float), 0.99),
            "compute_p99_s": q(run["compute_s"].to_numpy(dtype=float), 0.99),
            "moteus_rtt_p99_s": q(run["moteus_rtt_s"].to_numpy(dtype=float), 0.99),
            "release_latency_max_s": max(lat) if lat else math.nan,
        }

    def write_tables(self, out_dir: str | Path) -> None:
        """``hops.csv``, ``timing.csv``, ``samples.csv``, ``events.csv``, ``summary.json``."""
        import pandas as pd

        from hasta_ctrl.atomic import atomic_path

        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        tables = {
            "hops.csv": self.hops_frame(),
            "timing.csv": self.timing_frame(),
            "samples.csv": self.sensor_log.frame(),
            "events.csv": pd.DataFrame(self.events, columns=["t_s", "kind", "detail"]),
        }
        for name, df in tables.items():
            with atomic_path(out / name) as tmp:
                df.to_csv(tmp, index=False)
        with atomic_path(out / "summary.json") as tmp:
            tmp.write_text(json.dumps(self.summary(), indent=1, default=float) + "\n")
