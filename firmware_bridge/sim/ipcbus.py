"""``hasta_ipc``: an in-machine CAN bus between processes, over a Unix socket (no network).

The simulated robot can run in its own process (``python -m firmware_bridge.sim.serve``), as the
real boards are not on the Pi: :class:`IpcHub` listens on a Unix ``SOCK_SEQPACKET`` socket and
passes every frame a client sends to every client (marked as an echo for the sender, which
drops it unless ``receive_own_messages``); :class:`IpcBus` is a python-can bus on it (the
channel is the socket's path), with a file descriptor, so ``can.Notifier`` serves it from the
asyncio event loop. Frames keep their CAN-FD, bit-rate-switch and error flags.

Registered with python-can as ``hasta_ipc`` (entry point ``can.interface``).
"""

from __future__ import annotations

import os
import select
import socket
import struct
import threading
import time

from can import BusABC, CanOperationError, Message

__all__ = ["IpcBus", "IpcHub"]

_HEAD = struct.Struct("<dIBB")  # timestamp, arbitration id, flags, echo
_EXT, _FD, _BRS, _ERR, _RTR, _ESI = 1, 2, 4, 8, 16, 32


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


class IpcHub:
    """The bus itself: relays every packet to every client (see the module docstring)."""

    def __init__(self, path: str):
        self.path = path
        if os.path.exists(path):
            os.unlink(path)
        self._server = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self._server.bind(path)
        self._server.listen(16)
        self._clients: list[socket.socket] = []
        self._stop = False
        self.dropped = 0
        self._wake_r, self._wake_w = os.pipe()
        self._thread = threading.Thread(target=self._run, name="ipc-hub", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop:
            ready, _, _ = select.select([self._server, self._wake_r, *self._clients], [], [])
            for s in ready:
                if s is self._server:
                    conn, _ = self._server.accept()
                    self._clients.append(conn)
                elif s == self._wake_r:
                    return
                else:
                    try:
                        packet = s.recv(128)
                    except OSError:
                        packet = b""
                    if not packet:
                        self._clients.remove(s)
                        s.close()
                        continue
                    for c in list(self._clients):
                        data = packet if c is not s else packet[:13] + b"\x01" + packet[14:]
                        try:  # a client that does not read loses frames (an rx overflow)
                            c.send(data, socket.MSG_DONTWAIT)
                        except OSError:
                            self.dropped += 1

    def close(self) -> None:
        self._stop = True
        os.write(self._wake_w, b"x")
        self._thread.join(2.0)
        for c in self._clients:
            c.close()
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
        super().__init__(channel=channel, **kwargs)
        self.channel_info = f"hasta_ipc {channel}"
        self.receive_own_messages = receive_own_messages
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
        try:
            self._sock.send(_pack(msg))
        except OSError as exc:
            raise CanOperationError(f"hasta_ipc send failed: {exc}") from None

    def _recv_internal(self, timeout):
        end = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if end is None else max(0.0, end - time.monotonic())
            if self._hub_gone:
                return None, False
            ready, _, _ = select.select([self._sock], [], [], left)
            if not ready:
                return None, False
            if self._hub_gone:
                return None, False
            packet = self._sock.recv(128)
            if not packet:
                self._hub_gone = True
                raise CanOperationError("the hasta_ipc hub closed")
            ts, aid, flags, echo = _HEAD.unpack_from(packet)
            if echo and not self.receive_own_messages:
                if end is not None and time.monotonic() >= end:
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
