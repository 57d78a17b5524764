"""The ``hasta_ipc`` hub's C relay (``firmware_bridge/sim/_hubrelay.c``) against its Python
relay (the reference): the same packets to the same clients in the same order, with the same
echo marks and filters; disconnects, drops, a prompt close; and that the C relay runs while
another thread holds the interpreter lock (what it is for)."""

from __future__ import annotations

import ctypes
import select
import socket
import sys

import can
import pytest

from firmware_bridge.sim.ipcbus import _HEAD, IpcHub, _pack, native_relay

needs_native = pytest.mark.skipif(
    native_relay() is None, reason="_hubrelay.c not built, or HASTA_PYTHON_HUB set"
)
MOTEUS_REPLY = 0x0100  # (moteus 1 << 8) | source 0, extended


def _frame(aid: int, i: int, *, ext: bool = False, fd: bool = False, n: int = 8) -> can.Message:
    return can.Message(
        timestamp=1000.0 + i,  # fixed (the buses preserve timestamps): runs compare bytewise
        arbitration_id=aid,
        is_extended_id=ext,
        is_fd=fd,
        bitrate_switch=fd,
        data=bytes((i + k) & 0xFF for k in range(n)),
        check=False,
    )


def _drain(sock: socket.socket, timeout_s: float = 0.2) -> list[bytes]:
    """Every packet waiting on ``sock`` (raw, as the hub sent them)."""
    out = []
    while select.select([sock], [], [], timeout_s)[0]:
        p = sock.recv(4096)
        if not p:
            break
        out.append(p)
        timeout_s = 0.05
    return out


class _Session:
    """Clients of one hub; ``probe`` is a raw client that sends no control packet (it gets
    every frame), read after each send so that the hub has relayed it before the next."""

    def __init__(self, hub: IpcHub):
        self.hub = hub
        self.probe = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self.probe.connect(hub.path)
        self.probe.settimeout(2.0)
        self.seen: list[bytes] = []

    def bus(self, **kw) -> can.BusABC:
        return can.Bus(interface="hasta_ipc", channel=self.hub.path, preserve_timestamps=True, **kw)

    def send(self, bus, msg: can.Message) -> None:
        """``msg`` from ``bus``; returns once the probe has it (the hub relayed it)."""
        bus.send(msg)
        want = _pack(msg)
        while True:
            p = self.probe.recv(4096)
            self.seen.append(p)
            if p[:12] == want[:12] and p[14:] == want[14:]:
                return

    def sync(self, bus, i: int) -> None:
        """A frame from ``bus`` relayed: what it sent before (a control packet) is applied."""
        self.send(bus, _frame(0x7F, i))

    def wait_clients(self, n: int) -> None:
        import time

        end = time.monotonic() + 5.0
        while self.hub.clients != n:
            assert time.monotonic() < end, f"{self.hub.clients} clients, expected {n}"
            time.sleep(0.001)


def _scenario(hub: IpcHub) -> dict:
    """Filters, echoes, a filter change, a disconnect, a late client, a client that does not
    read (drops); what every client's socket got, raw, and the hub's drop count."""
    s = _Session(hub)
    kinds = (
        {"receive_own_messages": True},
        {"can_filters": [{"can_id": MOTEUS_REPLY, "can_mask": 0x1FFFFFFF, "extended": True}]},
        {"can_filters": [{"can_id": 0x20, "can_mask": 0x7F0}, {"can_id": 0x7F, "can_mask": 0x7FF}]},
        {"can_filters": [{"can_id": 0x30, "can_mask": 0x7FF, "extended": False}]},
    )
    buses = []
    for i, kw in enumerate(kinds):  # one at a time: each accepted, its filters applied
        buses.append(s.bus(**kw))
        s.sync(buses[-1], i)
    a, b, c, d = buses
    i = 10
    for bus in (a, b, c, d):
        for aid, ext, fd in (
            (0x20, False, False),
            (0x2F, False, False),
            (0x30, False, True),
            (0x30, True, False),
            (MOTEUS_REPLY, True, True),
            (MOTEUS_REPLY, False, False),
            (0x8001, True, True),
        ):
            s.send(bus, _frame(aid, i, ext=ext, fd=fd, n=24 if fd else 8))
            i += 1
    b.set_filters(None)  # a change of filters reaches the hub
    s.sync(b, i)
    s.send(a, _frame(0x21, i + 1))
    s.send(b, can.Message(arbitration_id=0x40, is_error_frame=True, timestamp=5.0))
    d.shutdown()  # a client leaves ...
    s.wait_clients(4)
    s.send(a, _frame(0x30, i + 2))
    late = s.bus(receive_own_messages=True)  # ... and one joins
    s.sync(late, i + 3)
    s.send(late, _frame(0x22, i + 4))
    got = {name: _drain(bus._sock) for name, bus in (("a", a), ("b", b), ("c", c), ("late", late))}
    for bus in (a, b, c, late):
        bus.shutdown()
    # a flood from a client that keeps none of it, to one that reads nothing until the end
    flood = s.bus(can_filters=[{"can_id": 0x7F, "can_mask": 0x7FF}])
    s.sync(flood, i + 5)
    mute = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    mute.connect(hub.path)
    s.wait_clients(3)
    n_flood = 400
    for k in range(n_flood):
        s.send(flood, _frame(0x23, k))
    got["flood"] = _drain(flood._sock)
    got["mute"] = _drain(mute)
    got["probe"] = s.seen + _drain(s.probe)
    dropped = hub.dropped
    flood.shutdown()
    mute.close()
    s.probe.close()
    return {"got": got, "dropped": dropped, "n_flood": n_flood}


@pytest.fixture
def hub_of(tmp_path):
    made = []

    def make(native: bool) -> IpcHub:
        h = IpcHub(str(tmp_path / f"bus{len(made)}.sock"), native=native)
        made.append(h)
        assert h.native is native
        return h

    yield make
    for h in made:
        h.close()


def _heads(packets):
    return [_HEAD.unpack_from(p) for p in packets]


@needs_native
def test_native_relay_delivers_what_the_python_relay_delivers(hub_of):
    ref = _scenario(hub_of(False))
    nat = _scenario(hub_of(True))
    assert nat["got"] == ref["got"]  # every client: the same packets, bytes and order
    assert nat["dropped"] == ref["dropped"]
    got = nat["got"]
    # and what those are (the rules of the module docstring), checked on their own:
    heads = {name: _heads(packets) for name, packets in got.items()}
    b_ids = [(aid, flags & 1, echo) for _, aid, flags, echo in heads["b"]]
    # b's filter (the replies a, c and d sent; not its own), then none (a's 0x21 the first)
    assert b_ids[:4] == [(MOTEUS_REPLY, 1, 0)] * 3 + [(0x21, 0, 0)]
    assert all(echo == 0 for *_, echo in heads["b"])  # b never gets its own frames
    a_echoes = [aid for _, aid, _, echo in heads["a"] if echo == 1]
    own = [0x7F, 0x20, 0x2F, 0x30, 0x30, MOTEUS_REPLY, MOTEUS_REPLY, 0x8001, 0x21, 0x30]
    assert a_echoes == own
    c_ids = [(aid, flags & 1) for _, aid, flags, _ in heads["c"]]  # 0x20/0x7F0, 0x7F/0x7FF
    assert set(c_ids) == {(0x20, 0), (0x2F, 0), (0x7F, 0), (0x21, 0), (0x22, 0)}
    assert [aid for _, aid, _, _ in heads["late"]] == [0x7F, 0x22]  # joined after the rest
    assert got["flood"] == []  # its filter keeps none of it, nor its own frames
    assert [p for p in got["probe"] if _HEAD.unpack_from(p)[1] == 0x23] == [
        _pack(_frame(0x23, k)) for k in range(nat["n_flood"])
    ]
    mute = [aid for _, aid, _, _ in heads["mute"]]
    assert set(mute) == {0x23} and 0 < len(mute) < nat["n_flood"]  # its buffer filled ...
    assert nat["dropped"] == nat["n_flood"] - len(mute)  # ... and the rest was dropped


@needs_native
@pytest.mark.parametrize("native", [True, False], ids=["native", "python"])
def test_close_ends_the_relay_and_disconnects_its_clients(hub_of, native):
    hub = hub_of(native)
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    raw.connect(hub.path)
    raw.settimeout(2.0)
    raw.send(_pack(_frame(0x24, 0)))
    assert _HEAD.unpack_from(raw.recv(256))[1:] == (0x24, 0, 1)  # its echo: relayed
    hub.close()
    assert not hub._thread.is_alive()  # joined (close waits at most 2 s)
    assert hub.error is None
    assert raw.recv(256) == b""  # the hub closed the client's connection
    raw.close()


@needs_native
def test_pump_is_for_a_hub_without_a_thread(hub_of, tmp_path):
    with pytest.raises(RuntimeError, match="own thread"):
        hub_of(True).pump(0.0)
    with pytest.raises(ValueError, match="needs thread=True"):
        IpcHub(str(tmp_path / "x.sock"), thread=False, native=True)


@needs_native
@pytest.mark.parametrize("native", [True, False], ids=["native", "python"])
def test_only_the_native_relay_relays_while_another_thread_holds_the_interpreter(hub_of, native):
    """``send`` and ``poll`` from libc through ``ctypes.PyDLL`` keep the interpreter lock: a
    packet sent then reaches the receiver within the poll only if the relay needs no lock."""
    hub = hub_of(native)
    a, b = (socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET) for _ in range(2))
    for s in (a, b):
        s.connect(hub.path)
    a.send(_pack(_frame(0x25, 0)))  # both connected and served once
    b.settimeout(2.0)
    assert _HEAD.unpack_from(b.recv(256))[1] == 0x25
    libc = ctypes.PyDLL(None)
    libc.poll.argtypes = [ctypes.c_void_p, ctypes.c_ulong, ctypes.c_int]
    libc.send.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_size_t, ctypes.c_int]

    class PollFd(ctypes.Structure):
        _fields_ = [("fd", ctypes.c_int), ("events", ctypes.c_short), ("revents", ctypes.c_short)]

    pfd = PollFd(b.fileno(), select.POLLIN, 0)
    packet = _pack(_frame(0x26, 1))
    old = sys.getswitchinterval()
    sys.setswitchinterval(10.0)  # no forced switch between the two calls
    try:
        sent = libc.send(a.fileno(), packet, len(packet), 0)
        ready = libc.poll(ctypes.byref(pfd), 1, 1000 if native else 200)
    finally:
        sys.setswitchinterval(old)
    assert sent == len(packet)
    assert ready == (1 if native else 0)
    assert _HEAD.unpack_from(b.recv(256))[1] == 0x26  # the Python relay relays it afterwards
    a.close()
    b.close()
