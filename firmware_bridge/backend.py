"""The controller's one view of the robot bus, and its hardware implementation.

A :class:`Backend` gives the hopping controller exactly four things:

- ``clock``: a :class:`~firmware_bridge.clock.RealtimeClock` or a
  :class:`~firmware_bridge.clock.LockstepClock`;
- ``moteus_transport``: the transport for ``moteus.Controller`` (``moteus.PythonCan``);
- ``send(msg)``: put one of the robot's own frames on the bus (raises :class:`BusError`);
- ``drain()``: every frame seen on the bus since the last call, in bus order, the controller's
  own frames and the moteus traffic included (the log records them all), error frames too.

:class:`CanBackend` is the robot: python-can with the user's configuration, resolved the way
python-can resolves it: explicit options first (``--interface``, ``--channel``, ``--bitrate``,
``--data-bitrate``, ``--fd``), then the environment (``CAN_INTERFACE``, ``CAN_CHANNEL``,
``CAN_BITRATE``, ``CAN_CONFIG``), then the config files (``~/.canrc``, ``~/.can``,
``/etc/can.conf``). Nothing is tied to one adapter; CAN-FD is on unless the configuration says
``fd = False`` (moteus needs it). The bus is opened twice, once by the moteus transport
(receiving only replies addressed to this node, by a filter) and once for the robot's nodes and
the log (receiving everything, its own frames included), which socketcan and python-can's
virtual interfaces allow. Without a bus, :meth:`CanBackend.open` raises :class:`BusUnavailable`
with one line saying which bus and why.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

__all__ = [
    "Backend",
    "BusConfig",
    "BusError",
    "BusUnavailable",
    "CanBackend",
    "moteus_reply_filter",
]


class BusUnavailable(ValueError):
    """The CAN bus cannot be opened (no interface configured, no such device, no driver)."""


class BusError(OSError):
    """A frame could not be sent (bus-off, buffer full, interface gone)."""


class Backend(Protocol):
    clock: Any

    @property
    def moteus_transport(self) -> Any: ...

    def send(self, msg) -> None: ...

    def drain(self) -> list: ...

    def close(self) -> None: ...


@dataclass(frozen=True)
class BusConfig:
    """The user's bus options (None: not given, let python-can's configuration decide)."""

    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None
    data_bitrate: int | None = None
    fd: bool | None = None
    extra: dict = field(default_factory=dict)

    def resolve(self) -> dict:
        """The python-can configuration: these options, then the environment, then the config
        files. ``can.rc`` is left out: the moteus library writes its own defaults into it
        (socketcan, can0), which would hide the user's environment and files."""
        import can
        import can.util

        given = {
            k: v
            for k, v in (
                ("interface", self.interface),
                ("channel", self.channel),
                ("bitrate", self.bitrate),
                ("data_bitrate", self.data_bitrate),
                ("fd", self.fd),
            )
            if v is not None
        }
        given.update(self.extra)
        saved = can.rc
        can.rc = {}
        try:
            cfg = dict(can.util.load_config(config=given))
        except can.CanInterfaceNotImplementedError as exc:
            if 'type "None"' in str(exc):
                raise BusUnavailable(_NO_INTERFACE) from None
            raise BusUnavailable(f"unknown CAN interface: {exc}") from None
        except (ValueError, OSError) as exc:
            raise BusUnavailable(f"bad CAN configuration: {exc}") from None
        finally:
            can.rc = saved
        if not cfg.get("interface"):
            raise BusUnavailable(_NO_INTERFACE)
        cfg.setdefault("fd", True)
        return cfg


_NO_INTERFACE = (
    "no CAN interface configured: pass --interface and --channel, set CAN_INTERFACE and "
    "CAN_CHANNEL, or write ~/.canrc"
)


def describe(cfg: dict) -> str:
    return f"{cfg.get('interface')}:{cfg.get('channel')}"


def moteus_reply_filter(moteus_id: int, source_id: int = 0, can_prefix: int = 0) -> list[dict]:
    """python-can filters that pass only moteus replies from ``moteus_id`` to ``source_id``."""
    reply_id = (can_prefix << 16) | (moteus_id << 8) | source_id
    return [{"can_id": reply_id, "can_mask": 0x1FFFFFFF}]


class CanBackend:
    """The robot bus through python-can (see the module docstring)."""

    def __init__(
        self, config: BusConfig | None = None, *, clock=None, moteus_id: int = 1, source_id: int = 0
    ):
        from firmware_bridge.clock import RealtimeClock

        self.config = config or BusConfig()
        self.clock = clock or RealtimeClock()
        self.moteus_id = moteus_id
        self.source_id = source_id
        self._bus = None
        self._transport = None
        self.resolved: dict = {}

    def open(self) -> CanBackend:
        import can

        cfg = self.config.resolve()
        self.resolved = cfg
        where = describe(cfg)
        try:
            self._bus = can.Bus(**cfg, receive_own_messages=True)
        except Exception as exc:  # python-can raises many kinds, per interface
            raise BusUnavailable(f"cannot open CAN bus {where}: {_one_line(exc)}") from None
        try:
            import moteus

            self._transport = moteus.PythonCan(
                **cfg, can_filters=moteus_reply_filter(self.moteus_id, self.source_id)
            )
        except Exception as exc:
            self._bus.shutdown()
            self._bus = None
            raise BusUnavailable(
                f"cannot open CAN bus {where} for moteus: {_one_line(exc)}"
            ) from None
        return self

    @property
    def moteus_transport(self):
        if self._transport is None:
            raise RuntimeError("the backend is not open")
        return self._transport

    def send(self, msg) -> None:
        try:
            self._bus.send(msg, timeout=0.002)
        except Exception as exc:
            raise BusError(f"cannot send 0x{msg.arbitration_id:03X}: {_one_line(exc)}") from None

    def drain(self) -> list:
        out = []
        bus = self._bus
        while True:
            msg = bus.recv(0)
            if msg is None:
                return out
            out.append(msg)

    def close(self) -> None:
        if self._transport is not None:
            try:
                self._transport.close()
            except Exception:  # noqa: BLE001 - closing is best effort
                pass
            self._transport = None
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return " ".join(text.split())
