"""``hasta_ipc``: an in-machine CAN bus between processes, over a Unix socket (no network).

The simulated robot can run in its own process (``python -m firmware_bridge.sim.serve``), as the
real boards are not on the Pi: :class:`IpcHub` listens on a Unix ``SOCK_SEQPACKET`` socket and
passes every frame a client sends to every client (marked as an echo for the sender, which
drops it unless ``receive_own_messages``); :class:`IpcBus` is a python-can bus on it (the
channel is the socket's path), with a file descriptor, so ``can.Notifier`` serves it from the
asyncio event loop. Frames keep their CAN-FD, bit-rate-switch and error flags.

Filtering in the hub (as a CAN controller filters in hardware): a bus tells the hub, in a
control packet when it connects and whenever its filters change, whether it wants its own
frames back and its python-can filters (``can_id``, ``can_mask``, optional ``extended``); the
hub then sends it only the frames it would keep. The bus still applies the filters itself (so
the hub's filtering changes no result, only the work: the simulated robot no longer wakes for
the echo of each of its ~1400 frames a second, the moteus transport's bus only for moteus
replies). A client that sends no control packet gets everything, echoes marked.

The relay: by default a thread of the hub's own. Where the optional C extension
``firmware_bridge/sim/_hubrelay.c`` is built (``setup.py``, next to ``hasta_ctrl/sim/_march.c``),
that thread runs the relay loop in C, called through ctypes, which releases the interpreter lock:
the relay then never waits for the other Python threads of its process (the simulated robot's
loop) and they never wait for it. Without the extension, or with ``native=False`` or the
environment variable ``HASTA_PYTHON_HUB=1``, the thread relays in Python (the same rules,
``_serve``/``_relay``; the reference the C relay is tested against). With ``thread=False`` the
owner relays by calling :meth:`IpcHub.pump`.

Registered with python-can as ``hasta_ipc`` (entry point ``can.interface``).
"""

from __future__ import annotations

import ctypes
import os
import select
import socket
import struct
import threading
import time
from functools import cache

from can import BusABC, CanOperationError, Message

__all__ = ["IpcBus", "IpcHub"]

_HEAD = struct.Struct("<dIBB")  # timestamp, arbitration id, flags, echo
_EXT, _FD, _BRS, _ERR, _RTR, _ESI = 1, 2, 4, 8, 16, 32
_CONTROL = 2  # the echo byte of a control packet (client -> hub): own-frames flag, filters
_FILTER = struct.Struct("<IIb")  # can_id, can_mask, extended (-1: either)
_MAX_FILTERS = 100  # more than this: the hub passes everything (the bus still filters)
_PACKET_MAX = 16 + _MAX_FILTERS * _FILTER.size


def _pack(msg: Message) -> bytes:
    flags = (
        (_EXT if msg.is_extended_id else 0)
        | (_FD if msg.is_fd else 0)
        | (_BRS if msg.bitrate_switch else 0)
        | (_ERR if msg.is_error_frame else 0)
        | (_RTR if msg.is_remote_frame else 0)
        | (_ESI if msg.error_state_indicator else 0)
    )
    return _HEAD.pack(msg.timestamp, msg.arbitration_id, flags, 0) + bytes(msg.data)


def _control_packet(receive_own: bool, filters) -> bytes:
    """What a client wants from the hub: its own frames back or not, and its filters."""
    rows = []
    if filters and len(filters) <= _MAX_FILTERS:
        for f in filters:
            ext = f.get("extended")
            rows.append(
                _FILTER.pack(
                    int(f["can_id"]) & 0xFFFFFFFF,
                    int(f["can_mask"]) & 0xFFFFFFFF,
                    -1 if ext is None else int(bool(ext)),
                )
            )
    head = _HEAD.pack(0.0, len(rows), int(bool(receive_own)), _CONTROL)
    return head + b"".join(rows)


def _parse_control(packet: bytes):
    """``(receive_own, filters)``: filters ``(can_id, can_mask, extended or -1)`` or None;
    None for a packet shorter than its rows (ignored)."""
    _, n, own, _ = _HEAD.unpack_from(packet)
    if n > _MAX_FILTERS or len(packet) < _HEAD.size + n * _FILTER.size:
        return None
    rows = [_FILTER.unpack_from(packet, _HEAD.size + i * _FILTER.size) for i in range(n)]
    return bool(own), (tuple(rows) or None)


def _wants(filters, aid: int, flags: int) -> bool:
    """python-can's filter rule (``BusABC._matches_filters``) on a packet's id and flags."""
    if filters is None:
        return True
    ext = flags & _EXT
    for can_id, can_mask, want_ext in filters:
        if want_ext >= 0 and bool(want_ext) != bool(ext):
            continue
        if (can_id ^ aid) & can_mask == 0:
            return True
    return False


class _HubStats(ctypes.Structure):
    """What the C relay counts (``HubStats`` in _hubrelay.c)."""

    _fields_ = [(name, ctypes.c_long) for name in ("packets", "dropped", "accepted", "clients")]


@cache
def native_relay():
    """The C relay loop (``hasta_hub_relay_run`` of ``_hubrelay.c``) as a ctypes function, or
    None when the extension is not built or ``HASTA_PYTHON_HUB`` is set."""
    from hasta_ctrl.sim._compiled import load_extension

    lib = load_extension("firmware_bridge.sim._hubrelay", "HASTA_PYTHON_HUB")
    if lib is None:
        return None
    try:
        fn = lib.hasta_hub_relay_run
    except AttributeError:
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.POINTER(_HubStats)]
    fn.restype = ctypes.c_int
    return fn


class IpcHub:
    """The bus itself: relays every packet to every client (see the module docstring).

    By default a thread of its own relays: in C where the extension is built (``native=None``;
    ``True`` requires it, ``False`` is the Python relay), ``rt_priority`` > 0 putting the C
    relay's thread at ``SCHED_FIFO`` with that priority where permitted. With ``thread=False``
    the owner relays by calling :meth:`pump` (in Python). :attr:`native` says whether the C
    relay runs; :attr:`error` is an ``OSError`` if it stopped on one."""

    def __init__(
        self, path: str, *, thread: bool = True, native: bool | None = None, rt_priority: int = 0
    ):
        if native and not thread:
            raise ValueError("native=True needs thread=True (the C relay runs in a thread)")
        relay = native_relay() if thread and native is not False else None
        if native and relay is None:
            raise RuntimeError(
                "the native hub relay is not built (firmware_bridge/sim/_hubrelay.c)"
            )
        self.path = path
        if os.path.exists(path):
            os.unlink(path)
        self._server = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self._server.bind(path)
        self._server.listen(16)
        self._clients: list[socket.socket] = []
        self._wants: dict[socket.socket, tuple] = {}  # (receive_own, filters) per client
        self._stop = False
        self._closed = False
        self._dropped = 0
        self._wake_r, self._wake_w = os.pipe()
        self._thread = None
        self.native = relay is not None
        self.error: OSError | None = None
        self._stats = _HubStats()
        if relay is not None:
            args = (relay, int(rt_priority))
            self._thread = threading.Thread(
                target=self._run_native, args=args, name="ipc-hub-native", daemon=True
            )
            self._thread.start()
        elif thread:
            self._thread = threading.Thread(target=self._run, name="ipc-hub", daemon=True)
            self._thread.start()

    @property
    def dropped(self) -> int:
        """Frames a client did not take (its socket's buffer full: an rx overflow)."""
        return self._dropped + self._stats.dropped

    @property
    def clients(self) -> int:
        """The clients connected now (as far as the relay has seen)."""
        return self._stats.clients if self.native else len(self._clients)

    def _run_native(self, relay, rt_priority: int) -> None:
        # the interpreter lock is released for the whole call (ctypes.CDLL)
        rc = relay(self._server.fileno(), self._wake_r, rt_priority, ctypes.byref(self._stats))
        if rc < 0:
            self.error = OSError(-rc, f"hasta_ipc hub relay: {os.strerror(-rc)}")

    def _run(self) -> None:
        while not self._stop:
            ready, _, _ = select.select([self._server, self._wake_r, *self._clients], [], [])
            if self._wake_r in ready:
                return
            self._serve(ready)

    def pump(self, timeout_s: float = 0.0, *, wake=()) -> int:
        """Relay what the clients have sent, waiting at most ``timeout_s`` for the first
        packet (``thread=False``), or until one of the file descriptors ``wake`` is readable;
        the number of packets taken."""
        if self._thread is not None:
            raise RuntimeError("this hub relays in its own thread; pump is for thread=False")
        if self._stop:
            return 0
        ready, _, _ = select.select([self._server, *self._clients, *wake], [], [], timeout_s)
        ready = [s for s in ready if s is self._server or s in self._clients]
        return self._serve(ready) if ready else 0

    def _serve(self, ready) -> int:
        n = 0
        for s in ready:
            if s is self._server:
                conn, _ = self._server.accept()
                self._clients.append(conn)
                continue
            while True:  # every packet waiting on s
                try:
                    packet = s.recv(_PACKET_MAX, socket.MSG_DONTWAIT)
                except BlockingIOError:
                    break
                except OSError:
                    packet = b""
                if not packet:
                    self._clients.remove(s)
                    self._wants.pop(s, None)
                    s.close()
                    break
                n += 1
                self._relay(s, packet)
        return n

    def _relay(self, s, packet: bytes) -> None:
        if len(packet) < 14:  # shorter than a head: ignored
            return
        if packet[13] == _CONTROL:
            wants = _parse_control(packet)
            if wants is not None:
                self._wants[s] = wants
            return
        _, aid, flags, _ = _HEAD.unpack_from(packet)
        for c in self._clients:
            own, filters = self._wants.get(c, (True, None))
            if (c is s and not own) or not _wants(filters, aid, flags):
                continue
            data = packet if c is not s else packet[:13] + b"\x01" + packet[14:]
            try:  # a client that does not read loses frames (an rx overflow)
                c.send(data, socket.MSG_DONTWAIT)
            except OSError:
                self._dropped += 1

    def close(self) -> None:
        """Stop relaying (the thread joined), disconnect the clients, remove the socket; once."""
        if self._closed:
            return
        self._closed = True
        self._stop = True
        os.write(self._wake_w, b"x")
        if self._thread is not None:
            self._thread.join(2.0)
            if self.native and self._thread.is_alive():  # never: its fds stay open for it
                return
        for c in self._clients:
            c.close()
        self._clients = []
        self._server.close()
        os.close(self._wake_r)
        os.close(self._wake_w)
        if os.path.exists(self.path):
            os.unlink(self.path)


class IpcBus(BusABC):
    """A python-can bus on an :class:`IpcHub` at ``channel`` (a socket path)."""

    def __init__(
        self,
        channel: str,
        receive_own_messages: bool = False,
        preserve_timestamps: bool = False,
        **kwargs,
    ):
        self._sock = None
        self._hub_filters = None
        self.receive_own_messages = receive_own_messages
        super().__init__(channel=channel, **kwargs)
        self.channel_info = f"hasta_ipc {channel}"
        self.preserve_timestamps = preserve_timestamps
        self._hub_gone = False
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        deadline = time.monotonic() + 5.0
        while True:
            try:
                self._sock.connect(channel)
                break
            except (FileNotFoundError, ConnectionRefusedError) as exc:
                if time.monotonic() > deadline:
                    self._sock.close()
                    raise CanOperationError(f"no hasta_ipc hub at {channel}: {exc}") from None
                time.sleep(0.01)
        self._tell_hub()

    def _apply_filters(self, filters) -> None:
        self._hub_filters = filters
        if self._sock is not None:
            self._tell_hub()

    def _tell_hub(self) -> None:
        """The control packet (module docstring): own frames or not, the filters."""
        try:
            self._sock.send(_control_packet(self.receive_own_messages, self._hub_filters))
        except OSError as exc:
            raise CanOperationError(f"hasta_ipc send failed: {exc}") from None

    def fileno(self) -> int:
        return self._sock.fileno()

    def send(self, msg: Message, timeout=None) -> None:
        if not self.preserve_timestamps:
            msg = Message(
                timestamp=time.time(),
                arbitration_id=msg.arbitration_id,
                is_extended_id=msg.is_extended_id,
                is_fd=msg.is_fd,
                bitrate_switch=msg.bitrate_switch,
                is_error_frame=msg.is_error_frame,
                is_remote_frame=msg.is_remote_frame,
                error_state_indicator=msg.error_state_indicator,
                dlc=msg.dlc,
                data=msg.data,
                check=False,
            )
        packet = _pack(msg)
        try:
            if timeout is None:  # python-can's None: wait as long as it takes
                self._sock.send(packet)
                return
            # the socket's buffer may be full (the hub not reading): wait up to timeout
            end = time.monotonic() + max(float(timeout), 0.0)
            while True:
                try:
                    self._sock.send(packet, socket.MSG_DONTWAIT)
                    return
                except BlockingIOError:
                    pass
                left = end - time.monotonic()
                if left <= 0:
                    break
                select.select([], [self._sock], [], left)
        except OSError as exc:
            raise CanOperationError(f"hasta_ipc send failed: {exc}") from None
        raise CanOperationError(
            f"hasta_ipc send failed: the bus did not take the frame within {timeout:g} s"
        )

    def _recv_internal(self, timeout):
        poll = timeout == 0  # what is there now: non-blocking reads, no select per frame
        end = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._hub_gone:
                return None, False
            if poll:
                try:
                    packet = self._sock.recv(_PACKET_MAX, socket.MSG_DONTWAIT)
                except BlockingIOError:
                    return None, False
            else:
                left = None if end is None else max(0.0, end - time.monotonic())
                ready, _, _ = select.select([self._sock], [], [], left)
                if not ready:
                    return None, False
                if self._hub_gone:
                    return None, False
                packet = self._sock.recv(_PACKET_MAX)
            if not packet:
                self._hub_gone = True
                raise CanOperationError("the hasta_ipc hub closed")
            ts, aid, flags, echo = _HEAD.unpack_from(packet)
            if echo and not self.receive_own_messages:
                if not poll and end is not None and time.monotonic() >= end:
                    return None, False
                continue
            data = packet[_HEAD.size :]
            return Message(
                timestamp=ts,
                arbitration_id=aid,
                is_extended_id=bool(flags & _EXT),
                is_fd=bool(flags & _FD),
                bitrate_switch=bool(flags & _BRS),
                is_error_frame=bool(flags & _ERR),
                is_remote_frame=bool(flags & _RTR),
                error_state_indicator=bool(flags & _ESI),
                dlc=len(data),
                data=data,
                channel=self.channel_info,
                is_rx=not echo,
                check=False,
            ), False

    def shutdown(self) -> None:
        super().shutdown()
        try:
            self._sock.close()
        except OSError:
            pass
