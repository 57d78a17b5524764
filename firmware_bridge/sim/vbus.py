"""``hasta_virtual``: python-can's in-process ``virtual`` bus with a file descriptor.

python-can's ``can.Notifier`` watches a bus from the asyncio event loop (``loop.add_reader``)
when the bus has a file descriptor, and otherwise starts a receive thread. The ``virtual`` bus
has none, so the moteus transport on it would deliver every reply through a thread, whose timing
a lockstep simulation cannot control. This bus is the same in-process bus (it joins the same
``virtual`` channels; frames pass between the two kinds unchanged) whose receive queue also
counts its frames in an ``eventfd`` (a pipe where there is no eventfd), so the event loop sees
a frame the moment it is queued, in the thread that queued it.

Registered with python-can as the interface ``hasta_virtual`` (entry point ``can.interface`` in
``pyproject.toml``): ``can.Bus(interface="hasta_virtual", channel="name")``.
"""

from __future__ import annotations

import os
import queue
import time

from can.interfaces.virtual import VirtualBus, channels_lock

__all__ = ["SelectableVirtualBus"]


class _CountingQueue(queue.Queue):
    """A queue that adds one to a counter file descriptor for every item put."""

    def __init__(self, signal, maxsize: int = 0):
        super().__init__(maxsize)
        self._signal = signal
        self.closed = False

    def _put(self, item) -> None:  # called with self.mutex held
        super()._put(item)
        if not self.closed:
            self._signal()

    def close(self) -> None:
        with self.mutex:
            self.closed = True


class SelectableVirtualBus(VirtualBus):
    """A ``virtual`` bus with :meth:`fileno` (see the module docstring)."""

    def __init__(
        self,
        channel="channel-0",
        receive_own_messages: bool = False,
        rx_queue_size: int = 0,
        preserve_timestamps: bool = False,
        **kwargs,
    ):
        super().__init__(
            channel=channel,
            receive_own_messages=receive_own_messages,
            rx_queue_size=rx_queue_size,
            preserve_timestamps=preserve_timestamps,
            **kwargs,
        )
        if hasattr(os, "eventfd"):
            self._rfd = self._wfd = os.eventfd(0, os.EFD_SEMAPHORE | os.EFD_NONBLOCK)
            self._signal = lambda: os.eventfd_write(self._wfd, 1)
            self._consume = lambda: os.eventfd_read(self._rfd)
        else:  # pragma: no cover - non-Linux
            self._rfd, self._wfd = os.pipe()
            os.set_blocking(self._rfd, False)
            self._signal = lambda: os.write(self._wfd, b"\0")
            self._consume = lambda: os.read(self._rfd, 1)
        counting = _CountingQueue(self._signal, rx_queue_size)
        with channels_lock:
            index = next(i for i, q in enumerate(self.channel) if q is self.queue)
            self.channel[index] = counting
            self.queue = counting

    def send(self, msg, timeout=None) -> None:
        """As ``VirtualBus.send``, copying the frame field by field instead of ``deepcopy``."""
        from can import CanOperationError, Message

        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        all_sent = True
        data = bytes(msg.data)
        for bus_queue in self.channel:
            if bus_queue is self.queue and not self.receive_own_messages:
                continue
            copy = Message(
                timestamp=timestamp,
                arbitration_id=msg.arbitration_id,
                is_extended_id=msg.is_extended_id,
                is_remote_frame=msg.is_remote_frame,
                is_error_frame=msg.is_error_frame,
                channel=self.channel_id,
                dlc=msg.dlc,
                data=bytearray(data),
                is_fd=msg.is_fd,
                is_rx=bus_queue is not self.queue,
                bitrate_switch=msg.bitrate_switch,
                error_state_indicator=msg.error_state_indicator,
                check=False,
            )
            try:
                bus_queue.put(copy, block=True, timeout=timeout)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise CanOperationError("Could not send message to one or more recipients")

    def fileno(self) -> int:
        return self._rfd

    def _recv_internal(self, timeout):
        self._check_if_open()
        if timeout == 0 and not self.queue.qsize():
            return None, False
        try:
            if timeout == 0:
                msg = self.queue.get_nowait()
            else:
                msg = self.queue.get(block=True, timeout=timeout)
        except queue.Empty:
            return None, False
        try:
            self._consume()
        except BlockingIOError:  # pragma: no cover - the count trails the queue briefly
            pass
        return msg, False

    def shutdown(self) -> None:
        was_open = self._open
        super().shutdown()
        if was_open:
            self.queue.close()
            for fd in {self._rfd, self._wfd}:
                try:
                    os.close(fd)
                except OSError:  # pragma: no cover
                    pass
