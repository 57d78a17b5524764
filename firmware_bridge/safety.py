"""Safety: what counts as a fault, and the latch.

The controller checks every frame it drains and, every control period, how old the newest frame
of each node is. Any of these is a fault and puts it in the safe state (the tendon motor stopped
with a moteus stop command, the bellows held by an Arduino setpoint with ``hold = 1``, the Pi's
heartbeat in mode ``safe`` with the reason), latched until :meth:`SafetyLatch.reset`:

==============================  ==================================================  ======
reason                          when                                                code
==============================  ==================================================  ======
``pico_silent``                 no Pico sample for ``pico_timeout_s`` (20 ms)       1
``pico_late``                   a sample older than ``pico_max_age_s`` (20 ms)      2
``pico_gap``                    sample counter skips more than ``pico_max_gap``     3
``arduino_silent``              no Arduino status for ``arduino_timeout_s`` (60 ms) 4
``esp32_silent``                no power frame for ``esp32_timeout_s`` (30 ms)      5
``malformed_frame``             wrong type, length, CRC or a value out of range     6
``unknown_frame``               an id that is neither a robot node nor moteus       7
``counter_gap``                 an Arduino/ESP32 alive counter skipped              8
``node_reboot``                 a node's boot flag after it was running             9
``moteus_no_reply``             a moteus reply missing or later than the timeout   10
``moteus_fault``                moteus in FAULT, TIMEOUT or an unexpected mode     11
``bus_error``                   an error frame, bus-off, or a frame not sent       12
``arduino_fault``               the Arduino reports a fault                        13
``power``                       bus voltage outside ``bus_voltage_v``              14
``shutdown``                    Ctrl-C, SIGTERM or a stop request                  15
==============================  ==================================================  ======

With the default limits every fault is seen within 60 ms of its first effect plus one control
period; the moteus watchdog (50 ms by default) stops the motor by itself if the Pi stops
sending.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

__all__ = ["SafeReason", "SafetyLatch", "SafetyLimits", "SafeState"]


class SafeReason(enum.IntEnum):
    """Why the controller is in the safe state (the heartbeat's ``safe_reason``)."""

    NONE = 0
    PICO_SILENT = 1
    PICO_LATE = 2
    PICO_GAP = 3
    ARDUINO_SILENT = 4
    ESP32_SILENT = 5
    MALFORMED_FRAME = 6
    UNKNOWN_FRAME = 7
    COUNTER_GAP = 8
    NODE_REBOOT = 9
    MOTEUS_NO_REPLY = 10
    MOTEUS_FAULT = 11
    BUS_ERROR = 12
    ARDUINO_FAULT = 13
    POWER = 14
    SHUTDOWN = 15

    @property
    def label(self) -> str:
        return self.name.lower()


@dataclass(frozen=True)
class SafetyLimits:
    """The fault thresholds (seconds, samples, volts)."""

    pico_timeout_s: float = 0.020
    pico_max_age_s: float = 0.020
    pico_max_gap: int = 0
    arduino_timeout_s: float = 0.060
    esp32_timeout_s: float = 0.030
    bus_voltage_v: tuple[float, float] = (11.0, 16.0)

    def __post_init__(self):
        for name in ("pico_timeout_s", "pico_max_age_s", "arduino_timeout_s", "esp32_timeout_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if self.pico_max_gap < 0:
            raise ValueError("pico_max_gap must be >= 0")
        lo, hi = self.bus_voltage_v
        if not lo < hi:
            raise ValueError("bus_voltage_v must be (low, high) with low < high")


@dataclass(frozen=True)
class SafeState:
    """The latched fault: ``reason``, controller time ``t`` [s] it was detected, ``detail``."""

    reason: SafeReason
    t: float
    detail: str


class SafetyLatch:
    """Holds the first fault until :meth:`reset`. :attr:`history` keeps every fault that
    latched and, while latched, the first occurrence of each other reason; :attr:`counts`
    counts them all."""

    def __init__(self):
        self.state: SafeState | None = None
        self.history: list[SafeState] = []
        self.counts: dict[SafeReason, int] = {}
        self._seen: set[SafeReason] = set()

    @property
    def latched(self) -> bool:
        return self.state is not None

    def trip(self, reason: SafeReason, t: float, detail: str) -> bool:
        """Record a fault; True when it latched now (the first one)."""
        s = SafeState(SafeReason(reason), t, detail)
        self.counts[s.reason] = self.counts.get(s.reason, 0) + 1
        if self.state is None:
            self.state = s
            self.history.append(s)
            self._seen = {s.reason}
            return True
        if s.reason not in self._seen:
            self._seen.add(s.reason)
            self.history.append(s)
        return False

    def reset(self) -> SafeState | None:
        """Clear the latch (an explicit operator action); returns what was latched."""
        s, self.state = self.state, None
        return s
