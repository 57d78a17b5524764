"""Fault injection in the simulated robot.

A :class:`FaultSpec` says what goes wrong, on which node and when; the simulated robot applies
it to the frames that node sends (or to the node itself) and records every effect in
:attr:`FaultInjector.effects`, so a test can check that each one reached the controller's safe
state in time. Kinds:

=================  ====================================================================
``drop``           each frame of ``node`` in the window is lost with probability ``rate``
``delay``          each frame of ``node`` in the window is sent ``delay_s`` late
``corrupt``        one random payload bit flipped (the CRC no longer matches), prob. ``rate``
``truncate``       the last payload byte cut off (wrong length)
``out_of_range``   one signal re-encoded outside its DBC range with a *valid* CRC
``silence``        ``node`` sends nothing in the window
``reboot``         ``node`` goes silent for ``reboot_s`` and restarts (counter 0, boot flag;
                   a moteus controller comes back stopped)
``moteus_fault``   the moteus controller enters FAULT with ``code`` at ``t_s``
``error_frame``    an error frame (protocol violation, socketcan ``CAN_ERR_PROT``) at ``t_s``
``bus_off``        an error frame reporting bus-off (``CAN_ERR_BUSOFF``) at ``t_s``
=================  ====================================================================

``node`` is ``pico``, ``arduino``, ``esp32`` or ``moteus`` (moteus: drop, delay, silence,
reboot and moteus_fault; its frames carry no end-to-end check to corrupt).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["FaultEffect", "FaultInjector", "FaultSpec", "KINDS", "NODES"]

KINDS = (
    "drop",
    "delay",
    "corrupt",
    "truncate",
    "out_of_range",
    "silence",
    "reboot",
    "moteus_fault",
    "error_frame",
    "bus_off",
)
NODES = ("pico", "arduino", "esp32", "moteus")
WINDOWED = ("drop", "delay", "corrupt", "truncate", "out_of_range", "silence")
CAN_ERR_PROT = 0x08
CAN_ERR_BUSOFF = 0x40

#: The signal ``out_of_range`` pushes out of its DBC range, per message.
_OUT_OF_RANGE = {
    "PICO_SAMPLE": ("leg_compression", 0.3),
    "ARDUINO_STATUS": ("fault", 9),
    "ESP32_POWER": ("bus_voltage", 40.0),
}


@dataclass(frozen=True)
class FaultSpec:
    """One injected fault (see the module docstring)."""

    kind: str
    node: str = "pico"
    t_s: float = 0.0
    duration_s: float = math.inf
    rate: float = 1.0
    delay_s: float = 0.0
    code: int = 33
    reboot_s: float = 0.3

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"unknown fault kind {self.kind!r}; known: {', '.join(KINDS)}")
        if self.node not in NODES:
            raise ValueError(f"unknown node {self.node!r}; known: {', '.join(NODES)}")
        if self.node == "moteus" and self.kind in ("corrupt", "truncate", "out_of_range"):
            raise ValueError(f"{self.kind} does not apply to moteus frames (no E2E check)")
        if self.kind == "moteus_fault" and self.node != "moteus":
            raise ValueError("moteus_fault needs node='moteus'")
        for name in ("t_s", "delay_s", "reboot_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a non-negative number, got {v!r}")
        if not (self.duration_s > 0):
            raise ValueError(f"duration_s must be positive, got {self.duration_s!r}")
        if not (0.0 < self.rate <= 1.0):
            raise ValueError(f"rate must be in (0, 1], got {self.rate!r}")

    @property
    def t_end(self) -> float:
        if self.kind == "reboot":
            return self.t_s + self.reboot_s
        return self.t_s + self.duration_s

    def active(self, t: float) -> bool:
        return self.t_s - 1e-12 <= t < self.t_end - 1e-12


@dataclass(frozen=True)
class FaultEffect:
    """A fault that took effect: at ``t`` [s] (simulated), on ``node``, ``kind``, ``detail``."""

    t: float
    kind: str
    node: str
    detail: str = ""


@dataclass
class FaultInjector:
    """Applies ``specs`` with a seeded random generator (deterministic for a seed)."""

    specs: tuple[FaultSpec, ...] = ()
    seed: int = 0
    effects: list[FaultEffect] = field(default_factory=list)

    def __post_init__(self):
        self.specs = tuple(self.specs)
        self.rng = np.random.default_rng(self.seed)
        self._fired: set[int] = set()

    def silenced(self, node: str, t: float) -> bool:
        """True while ``node`` is silent (``silence`` window or rebooting)."""
        for i, s in enumerate(self.specs):
            if s.node == node and s.kind in ("silence", "reboot") and s.active(t):
                self._note(i, s, t, "silent")
                return True
        return False

    def _note(self, i: int, spec: FaultSpec, t: float, detail: str, every: bool = False):
        if every or i not in self._fired:
            self._fired.add(i)
            self.effects.append(FaultEffect(t, spec.kind, spec.node, detail))

    def outgoing(self, node: str, msg, t: float, protocol=None) -> list[tuple[float, object]]:
        """What becomes of ``msg`` that ``node`` sends at ``t``: a list of ``(t_send, msg)``."""
        import can

        out = [(t, msg)]
        for i, s in enumerate(self.specs):
            if s.node != node or s.kind not in WINDOWED or not s.active(t):
                continue
            if s.kind == "silence":
                self._note(i, s, t, "silent")
                return []
            if s.kind == "drop":
                if self.rng.random() < s.rate:
                    self._note(i, s, t, f"dropped 0x{msg.arbitration_id:03X}", every=True)
                    return []
            elif s.kind == "delay":
                self._note(i, s, t, f"delayed by {s.delay_s * 1e3:g} ms")
                out = [(ts + s.delay_s, m) for ts, m in out]
            elif s.kind == "corrupt":
                if self.rng.random() < s.rate:
                    ts, m = out[0]
                    data = bytearray(m.data)
                    bit = int(self.rng.integers(0, len(data) * 8))
                    data[bit // 8] ^= 1 << (bit % 8)
                    out = [(ts, _copy(m, bytes(data), can))]
                    self._note(i, s, t, f"bit {bit} of 0x{msg.arbitration_id:03X}", every=True)
            elif s.kind == "truncate":
                ts, m = out[0]
                out = [(ts, _copy(m, bytes(m.data[:-1]), can))]
                self._note(i, s, t, "truncated", every=True)
            elif s.kind == "out_of_range":
                if protocol is None:
                    raise ValueError("out_of_range needs the protocol")
                ts, m = out[0]
                dec = protocol.decode(m)
                sig, value = _OUT_OF_RANGE[dec.name]
                values = {k: v for k, v in dec.signals.items() if k != "crc"}
                values[sig] = value
                bad = protocol.encode_unchecked(dec.name, values, timestamp=m.timestamp)
                out = [(ts, bad)]
                self._note(i, s, t, f"{dec.name}.{sig} = {value}", every=True)
        return out

    def scheduled(self, t_prev: float, t: float) -> list[tuple[int, FaultSpec, str]]:
        """One-shot actions due in ``(t_prev, t]``: ``(index, spec, "start" | "end")``."""
        due = []
        for i, s in enumerate(self.specs):
            if s.kind in ("moteus_fault", "error_frame", "bus_off", "reboot"):
                if t_prev < s.t_s <= t or (t_prev == 0.0 == s.t_s and t == 0.0):
                    due.append((i, s, "start"))
                if s.kind == "reboot" and t_prev < s.t_end <= t:
                    due.append((i, s, "end"))
        return due

    def note_action(self, i: int, t: float, detail: str) -> None:
        self._note(i, self.specs[i], t, detail)


def _copy(msg, data: bytes, can):
    return can.Message(
        arbitration_id=msg.arbitration_id,
        is_extended_id=msg.is_extended_id,
        is_fd=msg.is_fd,
        bitrate_switch=msg.bitrate_switch,
        data=data,
        timestamp=msg.timestamp,
    )
