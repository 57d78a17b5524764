"""The robot's own CAN protocol (``hasta.dbc``): encoding and decoding through cantools only.

Every message carries an end-to-end check in the style of AUTOSAR E2E profile 1:

- byte 0, signal ``crc``: CRC-8/SAE-J1850 (polynomial 0x1D, initial value 0xFF, final XOR 0xFF,
  not reflected) over the frame id as two little-endian bytes followed by bytes ``1..n-1`` of
  the payload;
- ``counter``: an alive counter 0..14 (wrapping to 0; 15 is invalid), except ``PICO_SAMPLE``,
  whose 32-bit ``counter`` is the sample index at the Pico's 1 kHz clock;
- ``boot``: 1 in the first frame a node sends after it (re)started.

:meth:`Protocol.decode` refuses anything the DBC does not allow: an unknown id in the robot's
id band, the wrong frame type (standard/extended, classic/FD), the wrong length, a CRC mismatch,
or any signal outside its DBC range. moteus traffic is not described here; the moteus library
encodes and parses it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

__all__ = [
    "DBC_PATH",
    "Decoded",
    "MalformedFrame",
    "Protocol",
    "ProtocolError",
    "UnknownFrame",
    "crc8_sae_j1850",
    "e2e_crc",
    "is_robot_node_id",
]

DBC_PATH = Path(__file__).with_name("hasta.dbc")

#: Standard ids 0x020..0x07F are the robot's own nodes (docs/can-protocol.md). Their low seven
#: bits (a moteus controller's destination field) are >= 0x20, so a moteus controller with an
#: id below 0x20 never takes them for a command addressed to it.
ROBOT_ID_MIN = 0x020
ROBOT_ID_MAX = 0x07F


def is_robot_node_id(arbitration_id: int, is_extended_id: bool) -> bool:
    """True for an id in the band reserved for the robot's own nodes (standard 0x020..0x07F)."""
    return (not is_extended_id) and ROBOT_ID_MIN <= arbitration_id <= ROBOT_ID_MAX


def _crc8_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8 = _crc8_table()


def crc8_sae_j1850(data: bytes) -> int:
    """CRC-8/SAE-J1850: poly 0x1D, init 0xFF, xorout 0xFF, no reflection
    (check value: ``crc8_sae_j1850(b"123456789") == 0x4B``); table driven."""
    return _crc_register(0xFF, data) ^ 0xFF


def _crc_register(crc: int, data) -> int:
    """The CRC-8/SAE-J1850 register after ``data`` from ``crc`` (the final XOR not applied)."""
    table = _CRC8
    for byte in data:
        crc = table[crc ^ byte]
    return crc


def e2e_crc(frame_id: int, payload: bytes) -> int:
    """The ``crc`` signal of a frame: CRC-8/SAE-J1850 over ``frame_id`` (2 bytes, little
    endian) and ``payload[1:]`` (byte 0 holds the CRC itself)."""
    return _crc_on(_crc_of_id(frame_id), payload)


def _crc_of_id(frame_id: int) -> int:
    """The CRC register after the frame id's two bytes (the start of :func:`e2e_crc`)."""
    return _crc_register(0xFF, frame_id.to_bytes(2, "little"))


def _crc_on(crc: int, payload) -> int:
    """:func:`e2e_crc` from the register after the id (:func:`_crc_of_id`), over
    ``payload[1:]``."""
    return _crc_register(crc, memoryview(payload)[1:]) ^ 0xFF


def _out_of_range(ranges, values) -> tuple | None:
    """The first signal of ``ranges`` (:attr:`Protocol._ranges`) whose value in ``values`` is
    not a finite number within its bounds (cantools' tolerance included): ``(name, value,
    minimum, maximum)``; None when all are."""
    for sig, lo, hi, lowest, highest in ranges:
        v = values[sig]
        if isinstance(v, str) or not (math.isfinite(v) and lowest <= v <= highest):
            return sig, v, lo, hi
    return None


class ProtocolError(ValueError):
    """A frame that does not follow ``hasta.dbc``."""


class UnknownFrame(ProtocolError):
    """An id in the robot's id band that the DBC does not define."""


class MalformedFrame(ProtocolError):
    """A frame of a known message whose type, length, CRC or signal values are wrong."""

    def __init__(self, name: str, reason: str):
        super().__init__(f"{name}: {reason}")
        self.name = name
        self.reason = reason


@dataclass(frozen=True)
class Decoded:
    """One decoded robot frame: message ``name``, ``signals`` in the DBC's units (SI except
    pressures in kPa), and the receive ``timestamp`` [s]."""

    name: str
    frame_id: int
    signals: Mapping[str, float]
    timestamp: float = 0.0
    raw: bytes = field(default=b"", repr=False)

    def __getitem__(self, key: str) -> float:
        return self.signals[key]


class Protocol:
    """The messages of ``hasta.dbc`` (``path``), loaded with cantools on first use."""

    def __init__(self, path: str | Path = DBC_PATH):
        self.path = Path(path)

    @cached_property
    def db(self):
        import cantools

        try:
            return cantools.database.load_file(str(self.path), strict=True)
        except FileNotFoundError as exc:
            raise ProtocolError(f"{self.path}: no such DBC file") from exc
        except Exception as exc:  # cantools raises its own ParseError types
            raise ProtocolError(f"{self.path}: not a valid DBC file ({exc})") from exc

    @cached_property
    def _decoders(self) -> dict[tuple[int, bool], tuple]:
        """Per ``(frame id, extended)``: the message and what :meth:`decode` checks, read
        from it once (``name``, FD, length, the CRC register after the id, the ranges)."""
        return {
            (m.frame_id, m.is_extended_frame): (
                m,
                m.name,
                m.frame_id,
                bool(m.is_fd),
                m.length,
                _crc_of_id(m.frame_id),
                self._ranges[m.name],
            )
            for m in self.db.messages
        }

    @cached_property
    def _encoders(self) -> dict[str, tuple]:
        """Per message name: the message, what :meth:`encode` puts on the frame (id,
        extended, FD, bit-rate switch, CRC in byte 0, the CRC register after the id) and
        cantools' strict checks of it (:meth:`_encode_strictly`), read from it once."""
        return {
            m.name: (
                m,
                m.frame_id,
                m.is_extended_frame,
                m.is_fd,
                self._brs[m.name],
                self._crc_in_byte0[m.name],
                _crc_of_id(m.frame_id),
                self._strict_checks(m),
            )
            for m in self.db.messages
        }

    @cached_property
    def _brs(self) -> dict[str, bool]:
        out = {}
        for m in self.db.messages:
            attr = m.dbc.attributes.get("CANFD_BRS") if m.dbc is not None else None
            out[m.name] = bool(m.is_fd and attr is not None and int(attr.value) == 1)
        return out

    @cached_property
    def _crc_in_byte0(self) -> dict[str, bool]:
        """Messages whose ``crc`` signal is byte 0 as is (bits 0..7, unsigned, scale 1, offset
        0, alone there): cantools puts the raw value there, so the CRC is written into that
        byte instead of encoding the whole frame a second time (the same bytes)."""
        out = {}
        for m in self.db.messages:
            crc = next((s for s in m.signals if s.name == "crc"), None)
            out[m.name] = (
                crc is not None
                and crc.start == 0
                and crc.length == 8
                and crc.byte_order == "little_endian"
                and not crc.is_signed
                and crc.scale == 1
                and crc.offset == 0
                and not m.is_multiplexed()
                and all(
                    s is crc or (s.byte_order == "little_endian" and s.start >= 8)
                    for s in m.signals
                )
            )
        return out

    @cached_property
    def _ranges(self) -> dict[str, list[tuple[str, float, float, float, float]]]:
        """Per message, the ranged signals: ``(name, minimum, maximum, lowest, highest)``
        with cantools' own tolerance, ``lowest = minimum - |scale| 1e-6`` (likewise
        ``highest``), computed once."""
        out = {}
        for m in self.db.messages:
            out[m.name] = [
                (
                    s.name,
                    s.minimum,
                    s.maximum,
                    s.minimum - abs(s.scale) * 1e-6,
                    s.maximum + abs(s.scale) * 1e-6,
                )
                for s in m.signals
                if s.minimum is not None and s.maximum is not None
            ]
        return out

    def _strict_checks(self, m) -> tuple[frozenset, list] | None:
        """cantools' strict encoding checks of message ``m``, made once from the DBC: every
        signal present and none unknown (``assert_all_known``), each value within the
        signal's range with cantools' tolerance (:attr:`_ranges`). None for a message with
        value tables or multiplexing, which ``encode(strict=True)`` checks itself."""
        if m.is_multiplexed() or any(s.choices for s in m.signals):
            return None
        return frozenset(s.name for s in m.signals), self._ranges[m.name]

    def _encode_strictly(self, msg_def, values: dict, checks) -> bytes:
        """``msg_def.encode(values, strict=True)``: the same frames, the same refusals
        (tests/test_can_protocol.py), with ``checks`` (:meth:`_strict_checks`) made here and
        cantools encoding without repeating them (its strict pass costs twice the encoding)."""
        if checks is None:
            return msg_def.encode(values, strict=True)
        names, ranges = checks
        if values.keys() != names:
            missing, unknown = sorted(names - values.keys()), sorted(values.keys() - names)
            what = [f"missing {', '.join(missing)}"] if missing else []
            what += [f"unknown {', '.join(unknown)}"] if unknown else []
            raise ProtocolError(f"{msg_def.name}: cannot encode ({'; '.join(what)})")
        bad = _out_of_range(ranges, values)
        if bad is not None:
            sig, v, lo, hi = bad
            raise ProtocolError(
                f"{msg_def.name}: cannot encode ({sig} = {v!r} outside [{lo:g}, {hi:g}])"
            )
        return msg_def.encode(values, strict=False)

    def message(self, name: str):
        """The cantools ``Message`` called ``name``."""
        try:
            return self.db.get_message_by_name(name)
        except KeyError:
            raise ProtocolError(f"no message {name!r} in {self.path.name}") from None

    @property
    def names(self) -> list[str]:
        return [m.name for m in self.db.messages]

    def frame_id(self, name: str) -> int:
        return self.message(name).frame_id

    def cycle_time_s(self, name: str) -> float | None:
        """The message's period from the DBC (``GenMsgCycleTime``) in seconds, or None."""
        ct = self.message(name).cycle_time
        return None if not ct else ct / 1000.0

    def encode(self, name: str, signals: Mapping[str, float], *, timestamp: float = 0.0):
        """A ``can.Message`` for ``name`` with ``signals`` (every signal but ``crc``).

        cantools encodes with its strict checks (every signal present, none unknown, every
        value within its DBC range; made once per frame, :meth:`_encode_strictly`, else a
        :class:`ProtocolError`);
        the CRC is computed over that encoding and encoded by cantools in a second pass (only
        the ``crc`` signal changes, 0..255 by construction, so that pass skips the checks).
        """
        import can

        plan = self._encoders.get(name)
        if plan is None:
            self.message(name)  # the error for an unknown name
        msg_def, frame_id, extended, fd, brs, crc_in_byte0, crc_id, checks = plan
        values = dict(signals)
        if "crc" in values:
            raise ProtocolError(f"{name}: 'crc' is computed, do not pass it")
        values["crc"] = 0
        try:
            data = self._encode_strictly(msg_def, values, checks)
            values["crc"] = crc = _crc_on(crc_id, data)
            if crc_in_byte0:  # the second pass would change byte 0 only
                data = bytes((crc,)) + data[1:]
            else:
                data = msg_def.encode(values, strict=False)
        except Exception as exc:
            if isinstance(exc, ProtocolError):
                raise
            raise ProtocolError(f"{name}: cannot encode ({exc})") from exc
        return can.Message(
            arbitration_id=frame_id,
            is_extended_id=extended,
            is_fd=fd,
            bitrate_switch=brs,
            data=data,
            timestamp=timestamp,
        )

    def encode_unchecked(self, name: str, signals: Mapping[str, float], *, timestamp: float = 0.0):
        """Like :meth:`encode` but with cantools' range checks off (``strict=False``) and a
        valid CRC: frames that break the DBC only in their values. For fault injection only."""
        import can

        msg_def = self.message(name)
        values = {k: v for k, v in signals.items() if k != "crc"}
        values["crc"] = 0
        data = msg_def.encode(values, strict=False)
        values["crc"] = e2e_crc(msg_def.frame_id, data)
        data = msg_def.encode(values, strict=False)
        return can.Message(
            arbitration_id=msg_def.frame_id,
            is_extended_id=msg_def.is_extended_frame,
            is_fd=msg_def.is_fd,
            bitrate_switch=self._brs[name],
            data=data,
            timestamp=timestamp,
        )

    def lookup(self, msg) -> Any | None:
        """The cantools message for a received frame's id, or None for ids outside the DBC."""
        plan = self._decoders.get((msg.arbitration_id, bool(msg.is_extended_id)))
        return None if plan is None else plan[0]

    def decode(self, msg) -> Decoded:
        """Decode a received ``can.Message`` strictly (see the module docstring).

        Raises :class:`UnknownFrame` for an undefined id in the robot's band, and
        :class:`MalformedFrame` for a wrong frame type, length, CRC or a value out of range.
        Frames outside the robot's band raise :class:`UnknownFrame` too; callers route moteus
        traffic elsewhere before calling this.
        """
        plan = self._decoders.get((msg.arbitration_id, bool(msg.is_extended_id)))
        if plan is None:
            kind = "extended" if msg.is_extended_id else "standard"
            raise UnknownFrame(f"unknown {kind} frame id 0x{msg.arbitration_id:03X}")
        msg_def, name, frame_id, is_fd, length, crc_id, ranges = plan
        if bool(msg.is_fd) != is_fd:
            want = "CAN-FD" if is_fd else "classic CAN"
            raise MalformedFrame(
                name, f"sent as {'CAN-FD' if msg.is_fd else 'classic'}, the DBC says {want}"
            )
        data = bytes(msg.data)
        if len(data) != length:
            raise MalformedFrame(name, f"{len(data)} data bytes, the DBC says {length}")
        crc = _crc_on(crc_id, data)
        if data[0] != crc:
            raise MalformedFrame(name, f"CRC 0x{data[0]:02X}, computed 0x{crc:02X}")
        try:
            values = msg_def.decode(
                data,
                decode_choices=False,
                scaling=True,
                allow_truncated=False,
                allow_excess=False,
            )
        except Exception as exc:
            raise MalformedFrame(name, f"cannot decode ({exc})") from exc
        bad = _out_of_range(ranges, values)
        if bad is not None:
            sig, v, lo, hi = bad
            raise MalformedFrame(name, f"{sig} = {v:g} outside [{lo:g}, {hi:g}]")
        return Decoded(name, frame_id, values, float(msg.timestamp), data)
