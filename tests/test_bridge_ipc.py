"""The ``hasta_ipc`` hub's per-client filtering and in-thread relay, and the one-pass CRC of
:meth:`Protocol.encode` (what keeps the simulated robot's process cheap in real time)."""

from __future__ import annotations

import contextlib
import threading

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_bridge.protocol import Protocol
from firmware_bridge.sim.ipcbus import IpcHub

PROTO = Protocol()


def _frame(aid: int, ext: bool = False, fd: bool = False, n: int = 8) -> can.Message:
    return can.Message(
        arbitration_id=aid, is_extended_id=ext, is_fd=fd, data=bytes(range(n)), check=False
    )


def _raw_next(bus, timeout_s: float = 2.0):
    """The next packet the hub put on ``bus``'s socket (before any filtering by the bus)."""
    msg, filtered = bus._recv_internal(timeout_s)
    assert filtered is False  # the bus still applies its own filters
    return msg


@pytest.fixture(params=[True, False], ids=["hub-thread", "pumped"])
def hub(request, tmp_path):
    """A hub relaying from its own thread, or one the test pumps (``thread=False``)."""
    h = IpcHub(str(tmp_path / "bus.sock"), thread=request.param)
    if request.param:
        yield h
    else:
        with _pumped(h):  # stands in for the robot's loop
            yield h
    h.close()


@contextlib.contextmanager
def _pumped(h):
    """``h`` (a hub with ``thread=False``) pumped by a thread of the test's while inside."""
    stop = threading.Event()

    def pump():
        while not stop.is_set():
            h.pump(0.01)

    pumper = threading.Thread(target=pump, daemon=True)
    pumper.start()
    try:
        yield h
    finally:
        stop.set()
        pumper.join(2.0)


def test_hub_sends_a_client_only_the_frames_its_filters_keep(hub):
    moteus_reply = 0x0100  # (moteus 1 << 8) | source 0, extended
    a = can.Bus(interface="hasta_ipc", channel=hub.path, receive_own_messages=True)
    b = can.Bus(
        interface="hasta_ipc",
        channel=hub.path,
        can_filters=[{"can_id": moteus_reply, "can_mask": 0x1FFFFFFF, "extended": True}],
    )
    try:
        b.send(_frame(0x30))  # once a has it, the hub has b's filters (sent before it)
        assert _raw_next(a).arbitration_id == 0x30
        a.send(_frame(0x20))  # a Pico sample: not for b
        a.send(_frame(moteus_reply, ext=False))  # right id, wrong kind: not for b
        a.send(_frame(moteus_reply, ext=True, fd=True, n=12))
        got = _raw_next(b)
        assert (got.arbitration_id, got.is_extended_id, got.is_fd, bytes(got.data)) == (
            moteus_reply,
            True,
            True,
            bytes(range(12)),
        )
        for aid, ext in ((0x20, False), (moteus_reply, False), (moteus_reply, True)):
            echo = _raw_next(a)  # a has no filters and wants its own frames: all three
            assert (echo.arbitration_id, echo.is_extended_id, echo.is_rx) == (aid, ext, False)
        b.set_filters(None)  # a change of filters reaches the hub
        b.send(_frame(0x31))  # a frame from b, so that a has seen b's control packet
        assert _raw_next(a).arbitration_id == 0x31
        a.send(_frame(0x21))
        assert _raw_next(b).arbitration_id == 0x21
    finally:
        a.shutdown()
        b.shutdown()


def test_hub_sends_no_echo_to_a_client_that_does_not_want_its_own_frames(hub):
    a = can.Bus(interface="hasta_ipc", channel=hub.path)
    b = can.Bus(interface="hasta_ipc", channel=hub.path)
    try:
        b.send(_frame(0x22))
        assert _raw_next(a).arbitration_id == 0x22
        a.send(_frame(0x23))
        # the first packet on b's socket is a's frame: b's own 0x22 never came back
        got = _raw_next(b)
        assert (got.arbitration_id, got.is_rx) == (0x23, True)
        assert b.recv(0.05) is None
    finally:
        a.shutdown()
        b.shutdown()


def test_a_client_without_a_control_packet_gets_everything_with_echoes(hub):
    """The hub's default for a client that never said what it wants (an older bus)."""
    import socket

    from firmware_bridge.sim.ipcbus import _HEAD, _pack

    raw = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    raw.connect(hub.path)
    a = can.Bus(interface="hasta_ipc", channel=hub.path)
    try:
        raw.settimeout(2.0)
        raw.send(_pack(_frame(0x24)))
        _, aid, _, echo = _HEAD.unpack_from(raw.recv(256))
        assert (aid, echo) == (0x24, 1)  # its own frame, marked as an echo
        a.send(_frame(0x25))
        _, aid, _, echo = _HEAD.unpack_from(raw.recv(256))
        assert (aid, echo) == (0x25, 0)
    finally:
        raw.close()
        a.shutdown()


def _signal_values(name: str):
    msg = PROTO.message(name)
    fields = {}
    for s in msg.signals:
        if s.name == "crc":
            continue
        lo = round((s.minimum - s.offset) / s.scale)
        hi = round((s.maximum - s.offset) / s.scale)
        fields[s.name] = st.integers(lo, hi).map(lambda r, s=s: r * s.scale + s.offset)
    return st.fixed_dictionaries(fields)


@pytest.mark.parametrize("name", PROTO.names)
@settings(max_examples=40, derandomize=True, deadline=None)
@given(data=st.data())
def test_one_pass_crc_gives_the_bytes_of_a_second_cantools_pass(name, data):
    """``encode`` writes the CRC into byte 0 (every message of ``hasta.dbc`` has it there);
    ``encode_unchecked`` still encodes twice with cantools: the same frames."""
    assert PROTO._crc_in_byte0[name]
    values = data.draw(_signal_values(name))
    fast = PROTO.encode(name, values)
    two_pass = PROTO.encode_unchecked(name, values)
    assert bytes(fast.data) == bytes(two_pass.data)
    assert PROTO.decode(fast).signals == PROTO.decode(two_pass).signals


def test_a_send_the_hub_does_not_take_honours_python_can_s_timeout(tmp_path):
    """A hub that does not read (its owner not pumping: a robot's process stopped) takes what
    the client's socket buffer holds, then the socket is full: ``send(msg, timeout)`` raises
    ``CanOperationError`` after ``timeout`` instead of holding the caller (the controller
    sends with 2 ms), ``timeout=0`` at once; nothing is lost of what it took."""

    h = IpcHub(str(tmp_path / "bus.sock"), thread=False)
    a = can.Bus(interface="hasta_ipc", channel=h.path)
    b = can.Bus(interface="hasta_ipc", channel=h.path)
    try:
        h.pump(0.2)  # the two connect
        taken = 0
        with pytest.raises(can.CanOperationError, match="did not take the frame within 0.01 s"):
            for k in range(100_000):
                a.send(_frame(0x100 + k % 0x600), timeout=0.01)
                taken += 1
        assert 10 <= taken < 100_000
        with pytest.raises(can.CanOperationError, match="within 0 s"):
            a.send(_frame(0x7F0), timeout=0)
        with _pumped(h):
            a.send(_frame(0x7F1), timeout=1.0)  # the hub reads again: it goes
            got = [b.recv(2.0) for _ in range(taken + 1)]
        want = [0x100 + k % 0x600 for k in range(taken)] + [0x7F1]
        assert [m.arbitration_id for m in got] == want
    finally:
        a.shutdown()
        b.shutdown()
        h.close()
