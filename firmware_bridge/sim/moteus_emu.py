"""An emulated moteus controller driving the tendon motor, built on the moteus library's own
protocol code: commands are decoded with ``moteus.protocol.parse_registers`` and replies are
encoded with ``moteus.multiplex.WriteCombiner`` and the scaled writers of
``moteus.protocol.Writer`` (the same code the client uses), so the real ``moteus.Controller``
reads them as it reads a real controller.

Behaviour follows the moteus firmware (``fw/bldc_servo_control.h``) and its reference:

- Modes: a command frame must write ``MODE`` first. ``STOPPED`` (0) disengages the driver and
  clears a fault. ``POSITION`` (10) from ``STOPPED`` first passes ``ENABLING`` (2, 1 ms) and
  ``CALIBRATING`` (3, 256 control cycles at 30 kHz) with no torque, then controls. In ``FAULT``
  (1) and in ``TIMEOUT`` (11) every command but a stop is ignored (the latch). ``ZERO_VELOCITY``
  (12) and ``BRAKE`` (15) can be commanded; other modes are answered with a write error.
- Position control (per control cycle)::

      control_position = command position (NaN: the position at the command), advancing at
                         the command velocity (velocity limit honoured when finite)
      torque = kp kp_scale (control_position - position) + kd kd_scale (control_velocity -
               velocity) + feedforward,   limited to +-maximum_torque (NaN: the configured one)

  ``kd_scale`` is limited to ``kp_scale``; while the torque saturates the fault register shows
  102 (the firmware's "limited by the commanded maximum torque" code, not a fault). With a
  finite ``velocity_limit`` and/or ``accel_limit`` the control position follows a trapezoidal
  profile to the command position (:meth:`MoteusEmulator._trajectory`), continuing from the
  current control position as the firmware's planner does. ``stop_position`` is not emulated.
- Watchdog: every command sets the timer to its ``watchdog_timeout`` register (0 or absent: the
  configured ``default_timeout_s``; NaN: no timeout); queries without a mode write do not. When
  the timer runs out in ``POSITION`` mode the controller latches ``TIMEOUT`` (11) and acts as
  ``timeout_mode`` says (0 stopped, 12 zero-velocity damping up to ``timeout_max_torque_nm``,
  15 brake), until a stop command.
- Replies: a frame with the reply bit (0x8000) gets one reply, ``(prefix << 16) | (id << 8) |
  source``, with a RESPONSE subframe for every queried register at the resolution asked (READ
  error subframes for registers this emulator does not have), CAN-FD with bit-rate switching,
  padded with 0x50 (NOP) to a valid FD length.

The motor and spool: ``J_rev w' = torque - load(theta) - b w`` (``J_rev = 2 pi J`` in N m s^2 per
revolution), integrated with semi-implicit Euler in ``substep_s`` steps (100 us; skipped
while nothing moves), where the load is the tendon's pull on the spool
(``firmware_bridge.spool``) given by the robot. While the controller is in position mode the
substeps run in one loop over local variables (:meth:`MoteusEmulator._run_position`), with the
same floating-point operations in the same order as ``_step`` (the results are identical to the
last bit, tested); the mode changes (the watchdog running out, enabling) take ``_step``.
"""

from __future__ import annotations

import io
import math
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["MoteusConfig", "MoteusEmulator", "MoteusReply"]

# moteus.Mode values, spelled out so that importing this module does not import moteus.
STOPPED, FAULT, ENABLING, CALIBRATING, CALIBRATION_COMPLETE = 0, 1, 2, 3, 4
POSITION, TIMEOUT, ZERO_VELOCITY, BRAKE = 10, 11, 12, 15
LIMIT_MAX_TORQUE = 102  # moteus errc::kLimitMaxTorque
ENABLING_S = 0.001
CALIBRATING_S = 256 / 30000.0  # kCalibrateCount cycles at the default 30 kHz


@dataclass(frozen=True)
class MoteusConfig:
    """The emulated controller's configuration (moteus ``servo.*`` names in brackets) and the
    motor: gains ``kp`` [N m/rev] and ``kd`` [N m s/rev] (``servo.pid_position``), the torque
    limit [N m] (from ``servo.max_current_A``), ``default_timeout_s``, ``timeout_mode`` and
    ``timeout_max_torque_nm``, rotor plus spool inertia [kg m^2], viscous friction
    [N m s/rev], brake damping [N m s/rev], bus voltage [V] and board temperature [C].
    Defaults: a T-Motor U8 KV100 (torque constant 0.0827 N m/A) on a moteus r4."""

    kp_nm_per_rev: float = 100.0
    kd_nm_s_per_rev: float = 1.0
    max_torque_nm: float = 2.0
    default_timeout_s: float = 0.1
    timeout_mode: int = ZERO_VELOCITY
    timeout_max_torque_nm: float = 5.0
    inertia_kg_m2: float = 1.0e-4
    viscous_nm_s_per_rev: float = 0.002
    brake_nm_s_per_rev: float = 0.5
    torque_constant_nm_per_a: float = 0.0827
    bus_voltage_v: float = 14.0
    temperature_c: float = 30.0
    substep_s: float = 1e-4

    def __post_init__(self):
        if self.timeout_mode not in (STOPPED, ZERO_VELOCITY, BRAKE):
            raise ValueError(f"timeout_mode must be 0, 12 or 15, got {self.timeout_mode!r}")


@dataclass(frozen=True)
class MoteusReply:
    """A reply the emulator wants to send: ``arbitration_id`` and padded ``data``."""

    arbitration_id: int
    data: bytes


def _round_up_dlc(n: int) -> int:
    for size in (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64):
        if n <= size:
            return size
    raise ValueError(f"a CAN-FD frame holds at most 64 bytes, got {n}")


class MoteusEmulator:
    """One moteus controller with CAN id ``can_id`` (see the module docstring).

    ``load_torque(theta_rev, t)`` returns the tendon's torque on the shaft [N m] (positive: it
    unwinds); the robot sets it from the physics. Times are the robot's simulated seconds.
    """

    #: the cheaper paths, which give the same results: position mode's substeps in one loop
    #: (:meth:`_run_position`), the parse of a frame seen before taken from a memo
    #: (:meth:`_parse`), a query's reply layout worked out once (:meth:`_reply_plan`);
    #: False: the plain code (the reference; benchmarks/robot_tick.py times both)
    _fast = True
    _MEMO_MAX = 64  # frames whose parse is kept (the controller repeats two or three)

    def __init__(
        self,
        can_id: int = 1,
        config: MoteusConfig | None = None,
        *,
        load_torque: Callable[[float], float] | None = None,
        position_rev: float = 0.0,
        t: float = 0.0,
    ):
        import moteus  # noqa: F401  (fail early if the library is missing)

        self.can_id = int(can_id)
        self.config = config or MoteusConfig()
        self.load_torque = load_torque or (lambda theta: 0.0)
        self.t = float(t)
        self.position = float(position_rev)
        self.velocity = 0.0
        self.torque = 0.0
        self.mode = STOPPED
        self.fault = 0
        self._timer = math.nan  # watchdog seconds left (NaN: none)
        self._enable_start = math.nan
        self._cmd: dict = {}
        self.control_position = math.nan
        self.control_velocity = 0.0
        self._target = math.nan
        self.command_target = math.nan  # the position of the last position command
        self.commands = 0
        self._ms0 = t
        self._parsed: dict[bytes, object] = {}
        self._plans: dict[tuple, tuple] = {}

    # ------------------------------------------------------------------------- frames
    def handle(self, arbitration_id: int, data: bytes) -> MoteusReply | None:
        """Act on one received frame (at the current time); return the reply, if one is due."""
        from moteus import multiplex as mp
        from moteus.protocol import Register, parse_registers

        dest = arbitration_id & 0x7F
        if dest != self.can_id and dest != 0x7F:
            return None
        source = (arbitration_id >> 8) & 0x7F
        prefix = (arbitration_id >> 16) & 0x1FFF
        reply_required = bool(arbitration_id & 0x8000)
        try:
            parsed = self._parse(bytes(data), parse_registers)
        except Exception:  # a frame moteus itself cannot parse: no action, no reply
            return None
        write_errors = []
        if parsed.command:
            write_errors = self._command(parsed.command, Register)
        if not reply_required:
            return None
        buf = io.BytesIO()
        writer = _writer(buf)
        for reg in write_errors:
            writer.write_int8(mp.WRITE_ERROR)
            writer.write_varuint(int(reg))
            writer.write_varuint(1)
        self._write_response(writer, parsed.query, mp, Register)
        payload = buf.getvalue()
        if len(payload) > 64:
            raise ValueError("a reply longer than 64 bytes was asked for")
        payload += b"\x50" * (_round_up_dlc(len(payload)) - len(payload))
        return MoteusReply((prefix << 16) | (self.can_id << 8) | source, payload)

    def _parse(self, data: bytes, parse_registers):
        """``parse_registers(data)``, from the memo for a frame seen before (the parse is a
        function of the bytes alone, and nothing here changes what it returns)."""
        if not self._fast:
            return parse_registers(data)
        parsed = self._parsed.get(data)
        if parsed is None:
            parsed = parse_registers(data)  # raises for a frame it cannot parse: not kept
            if len(self._parsed) >= self._MEMO_MAX:
                self._parsed.clear()
            self._parsed[data] = parsed
        return parsed

    def _command(self, command: dict, Register) -> list[int]:
        mode = command.get(Register.MODE)
        if mode is None:
            return []  # registers written without a mode are not a command
        mode = int(mode)
        self.commands += 1
        timeout = command.get(Register.COMMAND_TIMEOUT, 0.0)
        if mode == STOPPED:
            self.mode = STOPPED
            self.fault = 0
            self.torque = 0.0
            self._cmd = {}
            self._timer = self._timeout(timeout)
            self.control_position = math.nan
            return []
        if mode not in (POSITION, ZERO_VELOCITY, BRAKE):
            return [int(Register.MODE)]
        if self.mode in (FAULT, TIMEOUT):
            return []  # latched: only a stop leaves these
        self._timer = self._timeout(timeout)
        g = command.get
        nan = math.nan
        self._cmd = {
            "mode": mode,
            "position": g(Register.COMMAND_POSITION, 0.0),
            "velocity": g(Register.COMMAND_VELOCITY, 0.0),
            "feedforward": g(Register.COMMAND_FEEDFORWARD_TORQUE, 0.0),
            "kp_scale": g(Register.COMMAND_KP_SCALE, 1.0),
            "kd_scale": g(Register.COMMAND_KD_SCALE, 1.0),
            "max_torque": g(Register.COMMAND_POSITION_MAX_TORQUE, nan),
            "velocity_limit": g(Register.COMMAND_VELOCITY_LIMIT, nan),
            "accel_limit": g(Register.COMMAND_ACCEL_LIMIT, nan),
        }
        c = self._cmd
        c["limited"] = (math.isfinite(c["velocity_limit"]) and c["velocity_limit"] >= 0) or (
            math.isfinite(c["accel_limit"]) and c["accel_limit"] > 0
        )
        if mode == POSITION:
            pos = c["position"]
            self.command_target = self.position if math.isnan(pos) else pos
            vel = 0.0 if math.isnan(c["velocity"]) else c["velocity"]
            if not c["limited"]:
                self.control_position = self.position if math.isnan(pos) else pos
                self.control_velocity = vel
            else:
                self._target = self.position if math.isnan(pos) else pos
                if math.isnan(self.control_position) or self.mode != POSITION:
                    self.control_position = self.position
                    self.control_velocity = 0.0
        if self.mode == STOPPED:
            self.mode = ENABLING
            self._enable_start = self.t
        elif self.mode not in (ENABLING, CALIBRATING, CALIBRATION_COMPLETE):
            self.mode = mode
        return []

    def _timeout(self, value: float) -> float:
        if value is None or value == 0.0:
            return self.config.default_timeout_s
        return math.nan if math.isnan(value) else float(value)

    def _values(self, Register) -> dict:
        cfg = self.config
        return {
            Register.MODE: self.mode,
            Register.POSITION: self.position,
            Register.VELOCITY: self.velocity,
            Register.TORQUE: self.torque,
            Register.Q_CURRENT: self.torque / cfg.torque_constant_nm_per_a,
            Register.D_CURRENT: 0.0,
            Register.POWER: self.torque * self.velocity * 2.0 * math.pi,
            Register.MOTOR_TEMPERATURE: cfg.temperature_c,
            Register.TRAJECTORY_COMPLETE: 1,
            Register.HOME_STATE: 0,
            Register.VOLTAGE: cfg.bus_voltage_v,
            Register.TEMPERATURE: cfg.temperature_c,
            Register.FAULT: self.fault,
            Register.CONTROL_POSITION: self.control_position,
            Register.CONTROL_VELOCITY: self.control_velocity,
            Register.CONTROL_TORQUE: self.torque,
            Register.POSITION_ERROR: (
                self.position - self.control_position if self.mode == POSITION else 0.0
            ),
            Register.MILLISECOND_COUNTER: int((self.t - self._ms0) * 1000.0) & 0x7FFFFFFF,
        }

    def _reply_plan(self, query, mp, Register) -> tuple:
        """What a reply to ``query`` writes, worked out once per query: the registers this
        emulator lacks, the first register of the run and the resolutions for the
        ``WriteCombiner``, and per register of the run its resolution and writer method."""
        key = tuple(query)
        plan = self._plans.get(key)
        if plan is None:
            have = self._values(Register)
            missing = tuple(int(reg) for reg, _ in query if reg not in have)
            wanted = {int(reg): res for reg, res in query if reg in have}
            lo = min(wanted) if wanted else 0
            rows, resolutions = (), ()
            if wanted:
                hi = max(wanted)
                resolutions = tuple(wanted.get(r, mp.IGNORE) for r in range(lo, hi + 1))
                rows = tuple(
                    (Register(r), wanted[r], f"write_{_KIND.get(Register(r).name) or 'int'}")
                    if r in wanted
                    else (None, mp.IGNORE, None)  # never written (the combiner skips it)
                    for r in range(lo, hi + 1)
                )
            if len(self._plans) >= self._MEMO_MAX:
                self._plans.clear()
            self._plans[key] = plan = (missing, lo, resolutions, rows)
        return plan

    def _write_response(self, writer, query, mp, Register) -> None:
        if not query:
            return
        if self._fast:
            missing, lo, resolutions, rows = self._reply_plan(query, mp, Register)
            for reg in missing:
                writer.write_int8(mp.READ_ERROR)
                writer.write_varuint(reg)
                writer.write_varuint(1)
            if not rows:
                return
            values = self._values(Register)
            combiner = mp.WriteCombiner(writer, 0x20, lo, list(resolutions))
            for reg, res, method in rows:
                if combiner.maybe_write():
                    value = values[reg]
                    getattr(writer, method)(int(value) if method == "write_int" else value, res)
            return
        values = self._values(Register)
        wanted = {}
        for reg, res in query:
            if reg in values:
                wanted[int(reg)] = res
            else:
                writer.write_int8(mp.READ_ERROR)
                writer.write_varuint(int(reg))
                writer.write_varuint(1)
        if not wanted:
            return
        lo, hi = min(wanted), max(wanted)
        combiner = mp.WriteCombiner(
            writer, 0x20, lo, [wanted.get(r, mp.IGNORE) for r in range(lo, hi + 1)]
        )
        for r in range(lo, hi + 1):
            if combiner.maybe_write():
                _write_value(writer, Register(r), values[Register(r)], wanted[r], Register)

    # ------------------------------------------------------------------------- physics
    def inject_fault(self, code: int) -> None:
        """Enter ``FAULT`` with ``code`` (e.g. 33 motor driver fault), as the firmware does."""
        self.mode = FAULT
        self.fault = int(code)
        self.torque = 0.0

    def advance_to(self, t_end: float) -> None:
        """Run the controller and the motor from the current time to ``t_end``."""
        if t_end < self.t:
            raise ValueError(f"cannot go back in time to {t_end!r}")
        h_max = self.config.substep_s
        while self.t < t_end - 1e-12:
            if self._idle():
                self._skip_to(t_end)
                continue
            if self._fast and self.mode == POSITION and self._run_position(t_end):
                continue
            if self._fast and self.mode == STOPPED and self._run_stopped(t_end):
                continue
            self._step(min(h_max, t_end - self.t))
        self.t = t_end

    def _run_position(self, t_end: float) -> bool:
        """``_step`` in position mode, repeated up to ``t_end`` in one loop over locals: the
        same operations in the same order (so the same numbers; ``min(a, b)`` written as
        ``b if b < a else a`` and ``max(a, b)`` as ``b if b > a else a``, which is what the
        builtins return, NaN included). It stops before a substep whose watchdog would run
        out (``_step`` then latches the timeout); whether it took at least one substep."""
        cfg = self.config
        c = self._cmd
        h_max = cfg.substep_s
        t_stop = t_end - 1e-12
        kp_s = c["kp_scale"]
        kd_s = min(c["kd_scale"], kp_s)
        kp = cfg.kp_nm_per_rev * kp_s
        kd = cfg.kd_nm_s_per_rev * kd_s
        ff = c["feedforward"]
        tmax = c["max_torque"]
        tmax = cfg.max_torque_nm if math.isnan(tmax) else min(abs(tmax), cfg.max_torque_nm)
        j_rev = 2.0 * math.pi * cfg.inertia_kg_m2
        visc = cfg.viscous_nm_s_per_rev
        load = self.load_torque
        limited = c["limited"]
        ntmax = -tmax
        vlim = alim = two_a = target = 0.0
        if limited:
            vlim, alim = c["velocity_limit"], c["accel_limit"]
            vlim = vlim if math.isfinite(vlim) and vlim >= 0 else math.inf
            alim = alim if math.isfinite(alim) and alim > 0 else math.inf
            two_a = 2.0 * alim
            target = self._target
        copysign, sqrt = math.copysign, math.sqrt
        t, timer = self.t, self._timer
        pos, vel = self.position, self.velocity
        cp, cv = self.control_position, self.control_velocity
        torque, fault = self.torque, self.fault
        steps = 0
        while t < t_stop:
            h = t_end - t
            if not h < h_max:
                h = h_max
            left = timer
            if left == left and left > 0.0:  # not NaN (no watchdog), not run out
                left -= h
                if not left > 0.0:
                    left = 0.0
            if left == left and left <= 0.0:
                break  # this substep latches the timeout: _step's
            timer = left
            fault = 0
            if not limited:
                cp += cv * h
            else:  # _trajectory
                dist = target - cp
                v = cv
                if not (dist == 0.0 and v == 0.0):
                    speed = sqrt(two_a * abs(dist))
                    v_des = copysign(speed if speed < vlim else vlim, dist)
                    dv_max = alim * h
                    dv = v_des - v
                    if not dv < dv_max:
                        dv = dv_max
                    if not dv > -dv_max:
                        dv = -dv_max
                    v += dv
                    step = v * h
                    if abs(step) >= abs(dist) and step * dist >= 0.0:
                        cp = target
                        cv = 0.0
                    else:
                        cp += step
                        cv = v
            raw = kp * (cp - pos) + kd * (cv - vel) + ff
            torque = raw if raw < tmax else tmax
            if not torque > ntmax:
                torque = ntmax
            if torque != raw:
                fault = LIMIT_MAX_TORQUE
            accel = (torque - load(pos) - visc * vel) / j_rev
            vel += accel * h
            pos += vel * h
            t += h
            steps += 1
        if steps:
            self._store(t, timer, pos, vel, torque, fault)
            self.control_position, self.control_velocity = cp, cv
        return steps > 0

    def _run_stopped(self, t_end: float) -> bool:
        """``_step`` in stopped mode (no torque; the motor turned by the tendon's load and
        slowed by its viscous friction) up to ``t_end`` in one loop over locals, the same
        operations in the same order, the load asked once a substep (``_idle`` and ``_step``
        each asked it; it depends on the position alone within a tick). It stops where the
        motor has come to rest unloaded (``advance_to`` then skips ahead); whether it took at
        least one substep."""
        cfg = self.config
        h_max = cfg.substep_s
        t_stop = t_end - 1e-12
        j_rev = 2.0 * math.pi * cfg.inertia_kg_m2
        visc = cfg.viscous_nm_s_per_rev
        load = self.load_torque
        t, timer = self.t, self._timer
        pos, vel = self.position, self.velocity
        steps = 0
        while t < t_stop:
            lp = load(pos)
            if vel == 0.0 and lp == 0.0:
                break  # idle: nothing moves until the next command
            h = t_end - t
            if not h < h_max:
                h = h_max
            if timer == timer and timer > 0.0:  # not NaN, not run out
                timer -= h
                if not timer > 0.0:
                    timer = 0.0
            accel = (0.0 - lp - visc * vel) / j_rev
            vel += accel * h
            pos += vel * h
            t += h
            steps += 1
        if steps:
            self._store(t, timer, pos, vel, 0.0, 0)
        return steps > 0

    def _store(self, t, timer, pos, vel, torque, fault) -> None:
        """What a loop of substeps (``_run_position``, ``_run_stopped``) leaves."""
        self.t, self._timer = t, timer
        self.position, self.velocity = pos, vel
        self.torque, self.fault = torque, fault

    def _idle(self) -> bool:
        """No torque, at rest, no load: nothing moves until the next mode change."""
        return (
            self.mode in (STOPPED, FAULT, ENABLING, CALIBRATING, CALIBRATION_COMPLETE)
            and self.velocity == 0.0
            and self.load_torque(self.position) == 0.0
        )

    def _skip_to(self, t_end: float) -> None:
        t = t_end
        if self.mode == ENABLING:
            t = min(t, self._enable_start + ENABLING_S)
        elif self.mode == CALIBRATING:
            t = min(t, self._enable_start + ENABLING_S + CALIBRATING_S)
        h = t - self.t
        if not math.isnan(self._timer) and self._timer > 0.0:
            self._timer = max(0.0, self._timer - h)
        self.torque = 0.0
        self.t = t
        self._modes()

    def _modes(self) -> None:
        if self.mode == ENABLING and self.t >= self._enable_start + ENABLING_S - 1e-12:
            self.mode = CALIBRATING
        if (
            self.mode == CALIBRATING
            and self.t >= self._enable_start + ENABLING_S + CALIBRATING_S - 1e-12
        ):
            self.mode = self._cmd.get("mode", STOPPED)
        if self.mode == POSITION and not math.isnan(self._timer) and self._timer <= 0.0:
            self.mode = TIMEOUT

    def _trajectory(self, h: float) -> None:
        """Advance the control position and velocity by ``h``. Without limits they are the
        command (the position advancing at the command velocity); with a finite velocity and/or
        acceleration limit the control position moves to the command position along a
        trapezoidal profile: the speed towards the target is at most the velocity limit and
        ``sqrt(2 a |distance|)`` (so it can stop there), and changes by at most ``a h``."""
        c = self._cmd
        vlim, alim = c["velocity_limit"], c["accel_limit"]
        if not c["limited"]:
            self.control_position += self.control_velocity * h
            return
        vlim = vlim if math.isfinite(vlim) and vlim >= 0 else math.inf
        alim = alim if math.isfinite(alim) and alim > 0 else math.inf
        dist = self._target - self.control_position
        v = self.control_velocity
        if dist == 0.0 and v == 0.0:
            return
        v_des = math.copysign(min(vlim, math.sqrt(2.0 * alim * abs(dist))), dist)
        dv_max = alim * h
        v += max(-dv_max, min(dv_max, v_des - v))
        step = v * h
        if abs(step) >= abs(dist) and step * dist >= 0.0:
            self.control_position = self._target  # arrived
            self.control_velocity = 0.0
        else:
            self.control_position += step
            self.control_velocity = v

    def _step(self, h: float) -> None:
        cfg = self.config
        if not math.isnan(self._timer) and self._timer > 0.0:
            self._timer = max(0.0, self._timer - h)
        self._modes()
        torque = 0.0
        if self.mode != FAULT:
            self.fault = 0
        if self.mode == POSITION:
            c = self._cmd
            self._trajectory(h)
            kp_s = c["kp_scale"]
            kd_s = min(c["kd_scale"], kp_s)
            raw = (
                cfg.kp_nm_per_rev * kp_s * (self.control_position - self.position)
                + cfg.kd_nm_s_per_rev * kd_s * (self.control_velocity - self.velocity)
                + c["feedforward"]
            )
            tmax = c["max_torque"]
            tmax = cfg.max_torque_nm if math.isnan(tmax) else min(abs(tmax), cfg.max_torque_nm)
            torque = max(-tmax, min(tmax, raw))
            if torque != raw:
                self.fault = LIMIT_MAX_TORQUE
        elif self.mode == ZERO_VELOCITY or (
            self.mode == TIMEOUT and cfg.timeout_mode == ZERO_VELOCITY
        ):
            lim = cfg.timeout_max_torque_nm
            torque = max(-lim, min(lim, -cfg.kd_nm_s_per_rev * self.velocity))
        elif self.mode == BRAKE or (self.mode == TIMEOUT and cfg.timeout_mode == BRAKE):
            torque = -cfg.brake_nm_s_per_rev * self.velocity
        self.torque = torque
        j_rev = 2.0 * math.pi * cfg.inertia_kg_m2
        accel = (
            torque - self.load_torque(self.position) - cfg.viscous_nm_s_per_rev * self.velocity
        ) / j_rev
        self.velocity += accel * h
        self.position += self.velocity * h
        self.t += h


def _writer(buf):
    from moteus.protocol import Writer

    return Writer(buf)


def _write_value(writer, reg, value, resolution, Register) -> None:
    """Write one register value with the moteus mapping of its kind (``moteus.protocol``)."""
    kind = _KIND.get(reg.name)
    if kind is None or kind == "int":
        writer.write_int(int(value), resolution)
    else:
        getattr(writer, f"write_{kind}")(value, resolution)


_KIND = {
    "MODE": "int",
    "FAULT": "int",
    "TRAJECTORY_COMPLETE": "int",
    "HOME_STATE": "int",
    "REZERO_STATE": "int",
    "MILLISECOND_COUNTER": "int",
    "POSITION": "position",
    "ABS_POSITION": "position",
    "CONTROL_POSITION": "position",
    "POSITION_ERROR": "position",
    "VELOCITY": "velocity",
    "CONTROL_VELOCITY": "velocity",
    "TORQUE": "torque",
    "CONTROL_TORQUE": "torque",
    "Q_CURRENT": "current",
    "D_CURRENT": "current",
    "POWER": "power",
    "VOLTAGE": "voltage",
    "TEMPERATURE": "temperature",
    "MOTOR_TEMPERATURE": "temperature",
}
