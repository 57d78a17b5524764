"""The wall clock's timers (firmware_bridge.clock.RealtimeClock): every timer wakes at or after
its deadline, never before; a deadline already past returns at once; one waiter at a time; a
cancelled sleep leaves the clock usable; the clock works across event loops; bad settings are
refused. (Behaviour only: how late a wake-up is belongs to benchmarks/can_loop.py.)"""

import asyncio
import sys

import pytest

from firmware_bridge.clock import RealtimeClock

TIMERS = ["thread", "asyncio"] + (["timerfd"] if sys.platform.startswith("linux") else [])


@pytest.mark.parametrize("timer", TIMERS)
def test_wakes_never_before_the_deadline(timer):
    clock = RealtimeClock(timer=timer)
    assert clock.timer == timer

    async def run():
        t0 = clock.now()
        early = 0
        for k in range(1, 101):
            deadline = t0 + k * 1e-3
            await clock.sleep_until(deadline)
            early += clock.now() < deadline
        return early

    try:
        assert asyncio.run(run()) == 0
    finally:
        clock.close()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="timerfd is Linux's")
def test_timerfd_is_the_default_on_linux_and_survives_cancellation_and_new_loops():
    clock = RealtimeClock()
    assert clock.timer == "timerfd"

    async def cancelled_then_next():
        task = asyncio.ensure_future(clock.sleep_until(clock.now() + 10.0))
        await asyncio.sleep(0.01)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        past = clock.now() - 1.0
        await clock.sleep_until(past)  # already past: at once
        deadline = clock.now() + 0.005
        await clock.sleep_until(deadline)
        return clock.now() >= deadline

    async def two_waiters():
        first = asyncio.ensure_future(clock.sleep_until(clock.now() + 0.05))
        await asyncio.sleep(0)
        with pytest.raises(RuntimeError, match="one waiter at a time"):
            await clock.sleep_until(clock.now() + 0.05)
        await first

    try:
        assert asyncio.run(cancelled_then_next())
        assert asyncio.run(cancelled_then_next())  # a second event loop: watched again
        asyncio.run(two_waiters())
    finally:
        clock.close()
        clock.close()  # twice is harmless
    with pytest.raises(RuntimeError, match="closed"):
        asyncio.run(clock.sleep_until(clock.now() + 0.01))


def test_bad_timer_is_refused():
    with pytest.raises(ValueError, match="timer must be"):
        RealtimeClock(timer="spin")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="timerfd is Linux's")
def test_timerfd_repeats_on_a_periodic_loop_and_is_armed_again_off_its_grid():
    """A 1 kHz loop arms the timer alone until three deadlines in a row are a period apart,
    then once with the period, and never again while its deadlines stay on the grid, skipped
    periods included; a deadline off the grid or after a long gap is armed by itself. Never a
    wake before the deadline."""
    clock = RealtimeClock()
    arms = []
    arm = clock._tfd.arm
    clock._tfd.arm = lambda deadline, interval_ns=0: (
        arms.append(interval_ns),
        arm(deadline, interval_ns),
    )

    async def run():
        early = 0
        t0 = clock.now() + 0.002
        deadlines = [t0 + k * 1e-3 for k in range(200)]
        deadlines += [t0 + k * 1e-3 for k in range(203, 240, 3)]  # late periods skipped
        for d in deadlines:
            await clock.sleep_until(d)
            early += clock.now() < d
        n_grid = len(arms)
        off = clock.now() + 0.0013  # off the grid
        await clock.sleep_until(off)
        early += clock.now() < off
        later = clock.now() + 0.3  # a long gap: armed alone
        await clock.sleep_until(later)
        early += clock.now() < later
        return early, n_grid

    try:
        early, n_grid = asyncio.run(run())
    finally:
        clock.close()
    assert early == 0
    # armed alone until three deadlines in a row were a period apart (more than twice only if
    # a busy machine made the loop skip one at the start), then once with the period for all
    # the rest of the grid
    assert arms[n_grid - 1] == 1_000_000 and set(arms[: n_grid - 1]) == {0}
    assert 2 <= n_grid <= 8
    assert arms[n_grid:] and set(arms[n_grid:]) == {0}  # off the grid, after a long gap
