"""The robot's own boards, emulated: the Pico (touch sensor, bellows pressures), the Arduino
(bellows motors that set the leg stiffness) and the ESP32 (power monitor).

Each node encodes its frames with the DBC (``firmware_bridge.protocol``), checks the frames it
receives as its firmware would (CRC, counter, ranges: a bad frame is ignored) and keeps the
periods of ``hasta.dbc``. The numbers that are not in the paper are plausible choices, written
here and in ``docs/firmware-bridge.md``:

- Pico: ``touch`` = contact; touch-sensor voltage 2.8 V pressed / 0.2 V released (20 mV noise);
  ``leg_compression`` = the physics' ``l - (x_b - x_t)`` plus 0.3 mm (1 sigma) noise, as
  expected of the calibrated bellows pressure; bellows pressures
  ``p_i = g_i (p_0(k_l) + beta c)`` with ``p_0`` from 100 kPa (3351 N/m) to 140 kPa (5341 N/m),
  ``beta = 2000 kPa/m``, gains ``g = (1.0, 0.97, 1.03)``, 0.05 kPa noise.
- Arduino: the bellows follow the setpoint with a first-order lag, ``k' = (k_set - k) / tau``
  with ``tau = 1.5 s`` (exact per tick: ``k += (k_set - k)(1 - exp(-dt / tau))``); ``moving``
  while ``|k_set - k| > 0.2 %`` of ``k_set``: the project's one bellows,
  :class:`hasta_ctrl.bellows.Bellows` (the lag of ``hasta adapt``), stepped while not holding;
  setpoints outside the hardware range 3351..5341 N/m
  are refused (fault 3, hold); without a Pi heartbeat for 100 ms it holds (fault 4) until the
  heartbeat returns and a setpoint without ``hold`` arrives.
- ESP32: 14.0 V supply behind 0.15 ohm; current = 0.35 A idle + 0.8 A while the bellows motors
  run + the tendon motor's electrical power (mechanical power plus ``1.5 R I_q^2`` with
  ``R = 0.2 ohm``) / voltage; energy integrated every tick, wrapping at 6553.6 J.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np

from hasta_ctrl.bellows import BELLOWS_MOVING_TOLERANCE, BELLOWS_TAU_S, Bellows

__all__ = ["ArduinoConfig", "SimArduino", "SimEsp32", "SimPico"]

K_L_HARDWARE = (3351.0, 5341.0)


class _Normals:
    """The standard normal draws of ``rng``, handed out one at a time from blocks of
    ``block`` (one numpy call a block): the same numbers in the same order as a call per
    draw. Every draw from ``rng`` must come through here."""

    def __init__(self, rng: np.random.Generator, block: int = 256):
        self.rng, self.block = rng, block
        self._buf: list[float] = []
        self._i = 0

    def take(self, k: int) -> list[float]:
        """The next ``k`` draws."""
        i, buf = self._i, self._buf
        if i + k > len(buf):
            buf = self._buf = buf[i:] + self.rng.standard_normal(max(self.block, k)).tolist()
            i = 0
        self._i = i + k
        return buf[i : i + k]


def _next_counter(c: int) -> int:
    return 0 if c >= 14 else c + 1


class _Node:
    name = "node"

    def __init__(self, protocol, period_s: float, t0: float):
        self.protocol = protocol
        self.period_s = period_s
        self.next_due = t0
        self.counter = 0
        self.boot = True
        self.alive = True

    def due(self, t: float) -> bool:
        return self.alive and t >= self.next_due - 1e-9

    def _schedule(self, t: float) -> None:
        while self.next_due <= t + 1e-9:
            self.next_due += self.period_s

    def reboot(self, t: float) -> None:
        """Restart now: counters and boot flag reset (the caller keeps it silent meanwhile)."""
        self.counter = 0
        self.boot = True
        self.next_due = t


def pico_signals(counter, contact, boot, touch_v, pressures, comp) -> dict:
    """The ``PICO_SAMPLE`` signals of one sample (the touch voltage held to 0..3.3 V)."""
    return {
        "counter": counter,
        "touch": int(contact),
        "boot": int(boot),
        "touch_v": min(3.3, max(0.0, touch_v)),
        "pressure_1": pressures[0],
        "pressure_2": pressures[1],
        "pressure_3": pressures[2],
        "leg_compression": comp,
    }


class SimPico(_Node):
    """The Pico at ``rate_hz`` (1 kHz); reads the physics' state at each sample time."""

    name = "pico"
    GAINS = (1.0, 0.97, 1.03)

    def __init__(
        self,
        protocol,
        rng: np.random.Generator,
        *,
        compression_rng: np.random.Generator | None = None,
        t0: float = 0.0,
        rate_hz: float = 1000.0,
        compression_noise_m: float = 3e-4,
    ):
        super().__init__(protocol, 1.0 / rate_hz, t0)
        self.rate_hz = rate_hz
        self.rng = rng
        self.compression_rng = compression_rng if compression_rng is not None else rng
        self.compression_noise_m = compression_noise_m
        # the generators' draws in blocks (_Normals): the same numbers, a numpy call per 256
        self._noise = _Normals(rng)
        self._compression_noise = (
            self._noise if self.compression_rng is rng else _Normals(self.compression_rng)
        )
        self._t_boot = t0

    def reboot(self, t: float) -> None:
        super().reboot(t)
        self._t_boot = t

    def skip_compression_draw(self) -> None:
        """Draw the compression noise's next number and drop it (the drop's own tick)."""
        self._compression_noise.take(1)

    def sample(self, t: float, state, k_l: float, *, running: bool = True):
        """The ``PICO_SAMPLE`` frame for time ``t`` from the physics ``state``; the compression
        noise is the next draw of ``compression_rng`` while the physics is ``running``."""
        counter = int(round((t - self._t_boot) * self.rate_hz))
        # the draws in this order: the compression's, then the touch voltage's and the three
        # pressures' from rng; normal(0, sd) is sd * standard_normal() (numpy's definition),
        # so they come from the generators' blocks of standard normals (the same numbers)
        if running and self._compression_noise is not self._noise:
            (z_c,) = self._compression_noise.take(1)
            z_touch, z_p1, z_p2, z_p3 = self._noise.take(4)
        else:
            z_c, z_touch, z_p1, z_p2, z_p3 = self._noise.take(5)
        noise_c = self.compression_noise_m * z_c
        comp = state.leg_compression_m + noise_c
        comp = min(0.2, max(-0.05, comp))
        touch_v = (2.8 if state.contact else 0.2) + 0.02 * z_touch
        frac = (min(max(k_l, K_L_HARDWARE[0]), K_L_HARDWARE[1]) - K_L_HARDWARE[0]) / (
            K_L_HARDWARE[1] - K_L_HARDWARE[0]
        )
        p_leg = 100.0 + 40.0 * frac + 2000.0 * state.leg_compression_m
        pressures = [
            min(400.0, max(0.0, g * p_leg + 0.05 * z))
            for g, z in zip(self.GAINS, (z_p1, z_p2, z_p3), strict=True)
        ]
        msg = self.protocol.encode(
            "PICO_SAMPLE",
            pico_signals(counter, state.contact, self.boot, touch_v, pressures, comp),
            timestamp=t,
        )
        self.boot = False
        self._schedule(t)
        return msg


@dataclass(frozen=True)
class ArduinoConfig:
    """Bellows lag ``tau_s``, hardware range, status period, Pi-heartbeat timeout, the
    ``moving`` tolerance (fraction of the setpoint)."""

    tau_s: float = BELLOWS_TAU_S
    k_l_min: float = K_L_HARDWARE[0]
    k_l_max: float = K_L_HARDWARE[1]
    period_s: float = 0.020
    heartbeat_timeout_s: float = 0.100
    moving_tolerance: float = BELLOWS_MOVING_TOLERANCE


class SimArduino(_Node):
    """The bellows controller; ``k_l`` starts at ``k_l0``."""

    name = "arduino"

    def __init__(
        self, protocol, *, k_l0: float, t0: float = 0.0, config: ArduinoConfig | None = None
    ):
        self.config = config or ArduinoConfig()
        super().__init__(protocol, self.config.period_s, t0)
        self.bellows = Bellows(
            k_l0, tau_s=self.config.tau_s, moving_tolerance=self.config.moving_tolerance
        )
        self.holding = False
        self.fault = 0
        self.ack_seq = 0
        self.last_heartbeat_t = -math.inf
        self._rx_counter: dict[str, int] = {}
        self._t = t0

    def reboot(self, t: float) -> None:
        super().reboot(t)
        self.target = self.k_l  # the bellows stay where they are; the setpoint is forgotten
        self.holding = False
        self.fault = 0
        self._rx_counter.clear()

    @property
    def k_l(self) -> float:
        """The bellows' stiffness now [N/m]."""
        return self.bellows.k_l

    @property
    def target(self) -> float:
        """The setpoint the bellows follow [N/m]."""
        return self.bellows.target

    @target.setter
    def target(self, k_l: float) -> None:
        self.bellows.set_target(k_l)

    @property
    def moving(self) -> bool:
        return (not self.holding) and self.bellows.moving

    def on_frame(self, decoded, t: float) -> None:
        if decoded.name == "PI_HEARTBEAT":
            self.last_heartbeat_t = t
            if self.fault == 4:
                self.fault = 0  # heartbeat back; still holding until a setpoint says otherwise
        elif decoded.name == "ARDUINO_SETPOINT":
            s = decoded.signals
            self.ack_seq = int(s["seq"])
            if s["hold"]:
                self.holding = True
                return
            k = float(s["k_l_setpoint"])
            if not (self.config.k_l_min <= k <= self.config.k_l_max):
                self.fault = 3
                self.holding = True
                return
            if self.fault in (3, 4):
                self.fault = 0
            self.holding = False
            self.target = k

    def advance_to(self, t: float) -> None:
        dt = t - self._t
        self._t = t
        if (
            t - self.last_heartbeat_t > self.config.heartbeat_timeout_s
            and self.last_heartbeat_t > -math.inf
        ):
            self.holding = True
            self.fault = 4
        if not self.holding:
            self.bellows.step(dt)

    def forecast(self, times) -> list[float]:
        """The bellows' stiffness [N/m] that :meth:`advance_to` would give at each of the
        increasing ``times`` [s] if no frame arrived meanwhile (the same steps, so the same
        numbers); the node does not change."""
        bellows = copy.copy(self.bellows)
        out, t_prev = [], self._t
        for t in times:
            if not self.holding:
                bellows.step(t - t_prev)
            t_prev = t
            out.append(bellows.k_l)
        return out

    def status(self, t: float):
        msg = self.protocol.encode(
            "ARDUINO_STATUS",
            {
                "counter": self.counter,
                "boot": int(self.boot),
                "moving": int(self.moving),
                "holding": int(self.holding),
                "k_l_actual": min(8000.0, max(2000.0, self.k_l)),
                "k_l_target": min(8000.0, max(2000.0, self.target)),
                "fault": self.fault,
                "ack_seq": self.ack_seq,
            },
            timestamp=t,
        )
        self.counter = _next_counter(self.counter)
        self.boot = False
        self._schedule(t)
        return msg


class SimEsp32(_Node):
    """The power monitor (every 10 ms; integrates the energy every tick)."""

    name = "esp32"
    V_SUPPLY = 14.0
    R_SUPPLY = 0.15
    I_IDLE = 0.35
    I_BELLOWS = 0.8
    R_MOTOR = 0.2

    def __init__(self, protocol, *, t0: float = 0.0, period_s: float = 0.010):
        super().__init__(protocol, period_s, t0)
        self.voltage = self.V_SUPPLY
        self.current = self.I_IDLE
        self.energy_j = 0.0
        self._t = t0

    def reboot(self, t: float) -> None:
        super().reboot(t)
        self.energy_j = 0.0

    def advance_to(
        self,
        t: float,
        *,
        motor_torque_nm: float,
        motor_velocity_rev_s: float,
        torque_constant: float,
        bellows_moving: bool,
    ) -> None:
        dt = t - self._t
        self._t = t
        i_q = motor_torque_nm / torque_constant
        p_motor = (
            motor_torque_nm * motor_velocity_rev_s * 2.0 * math.pi + 1.5 * self.R_MOTOR * i_q * i_q
        )
        current = self.I_IDLE + (self.I_BELLOWS if bellows_moving else 0.0)
        current += max(-2.0, p_motor / self.V_SUPPLY)
        self.current = current
        self.voltage = self.V_SUPPLY - self.R_SUPPLY * current
        if dt > 0:
            self.energy_j = (self.energy_j + self.voltage * current * dt) % 6553.6

    def power(self, t: float):
        msg = self.protocol.encode(
            "ESP32_POWER",
            {
                "counter": self.counter,
                "boot": int(self.boot),
                "bus_voltage": min(30.0, max(0.0, self.voltage)),
                "current": min(30.0, max(-10.0, self.current)),
                "energy": min(6553.5, self.energy_j),
            },
            timestamp=t,
        )
        self.counter = _next_counter(self.counter)
        self.boot = False
        self._schedule(t)
        return msg
