"""Bring-up check of the robot bus (``hasta can-check``): is every node there and sane?

It opens the bus like the controller does (:class:`~firmware_bridge.backend.CanBackend`), sends
the tendon motor a stop (never a motion) and queries it, sends the Pi heartbeat in mode
``init`` (so the Arduino does not hold for a lost Pi), and listens for ``seconds``: for each of
the robot's messages it counts the frames, measures their rate against the DBC period and keeps
the last decoded values; frames that fail the DBC checks are counted per reason.
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass, field

from firmware_bridge.backend import BusConfig, CanBackend
from firmware_bridge.canlog import classify
from firmware_bridge.protocol import Protocol, ProtocolError
from firmware_bridge.tendon import MotorReplyError, MotorReplyTimeout, TendonMotor

__all__ = ["BusReport", "check_bus"]

NODE_MESSAGES = {"PICO_SAMPLE": "Pico", "ARDUINO_STATUS": "Arduino", "ESP32_POWER": "ESP32"}


@dataclass
class BusReport:
    """What :func:`check_bus` saw."""

    bus: str
    seconds: float
    moteus: object = None  # the last MotorState, or None
    moteus_error: str = ""
    counts: dict = field(default_factory=dict)
    last: dict = field(default_factory=dict)
    errors: dict = field(default_factory=dict)
    expected_hz: dict = field(default_factory=dict)

    @property
    def missing(self) -> list[str]:
        out = [node for name, node in NODE_MESSAGES.items() if not self.counts.get(name)]
        if self.moteus is None:
            out.insert(0, "moteus")
        return out

    @property
    def ok(self) -> bool:
        return not self.missing and not self.errors

    @property
    def problem(self) -> str:
        parts = []
        if self.missing:
            parts.append(f"no answer from {', '.join(self.missing)} on {self.bus}")
        if self.errors:
            n = sum(self.errors.values())
            parts.append(f"{n} frame(s) failed the DBC checks ({next(iter(self.errors))})")
        return "; ".join(parts)

    def text(self) -> str:
        lines = [f"bus {self.bus}, listened {self.seconds:g} s"]
        if self.moteus is not None:
            m = self.moteus
            lines.append(
                f"  moteus: {m.mode_name}, position {m.position_rev:.4f} rev, "
                f"{m.voltage_v:.1f} V, {m.temperature_c:.0f} C, fault {m.fault}"
            )
        else:
            lines.append(f"  moteus: no reply ({self.moteus_error})")
        for name, node in NODE_MESSAGES.items():
            n = self.counts.get(name, 0)
            if not n:
                lines.append(f"  {node}: nothing")
                continue
            rate = n / self.seconds
            want = self.expected_hz.get(name)
            vals = ", ".join(f"{k} {v:g}" for k, v in self.last[name].items() if k not in ("crc",))
            lines.append(f"  {node}: {n} frames, {rate:.0f} Hz (DBC {want:.0f} Hz); last: {vals}")
        for reason, n in self.errors.items():
            lines.append(f"  bad frames: {n} x {reason}")
        return "\n".join(lines)


def check_bus(
    config: BusConfig, *, seconds: float = 1.0, moteus_id: int = 1, protocol: Protocol | None = None
) -> BusReport:
    """Run the check (see the module docstring); raises ``BusUnavailable`` without a bus."""
    return asyncio.run(_check(config, seconds, moteus_id, protocol or Protocol()))


async def _check(config, seconds, moteus_id, proto) -> BusReport:
    backend = CanBackend(config, moteus_id=moteus_id).open()
    clock = backend.clock
    report = BusReport(
        bus=f"{backend.resolved.get('interface')}:{backend.resolved.get('channel')}",
        seconds=seconds,
    )
    for name in NODE_MESSAGES:
        ct = proto.cycle_time_s(name)
        report.expected_hz[name] = 1.0 / ct if ct else math.nan
    motor = TendonMotor(backend.moteus_transport, clock, moteus_id=moteus_id, reply_timeout_s=0.1)
    try:
        t0 = clock.now()
        counter = 0
        next_query = t0
        while clock.now() - t0 < seconds:
            now = clock.now()
            backend.send(
                proto.encode(
                    "PI_HEARTBEAT",
                    {"counter": counter, "boot": 0, "mode": 0, "safe_reason": 0, "hop": 0},
                )
            )
            counter = 0 if counter >= 14 else counter + 1
            if now >= next_query:
                try:
                    report.moteus = await motor.stop()
                except (MotorReplyTimeout, MotorReplyError) as exc:
                    report.moteus_error = str(exc)
                next_query = now + 0.1
            for msg in backend.drain():
                if classify(msg, (moteus_id,)) != "robot":
                    continue
                try:
                    dec = proto.decode(msg)
                except ProtocolError as exc:
                    key = str(exc).split(":")[0] + ": " + str(exc).split(": ", 1)[-1][:40]
                    report.errors[key] = report.errors.get(key, 0) + 1
                    continue
                if dec.name in NODE_MESSAGES:
                    report.counts[dec.name] = report.counts.get(dec.name, 0) + 1
                    report.last[dec.name] = dict(dec.signals)
            await clock.sleep_until(now + 0.01)
        report.seconds = clock.now() - t0
    finally:
        backend.close()
        if hasattr(clock, "close"):
            clock.close()
    return report
