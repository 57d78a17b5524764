"""The emulated moteus controller, checked with the moteus library's own client code."""

from __future__ import annotations

import asyncio
import math

import can
import moteus
import pytest
from conftest import moteus_arbitration_id
from moteus import multiplex as mp
from moteus.protocol import Register, parse_message, parse_registers

from firmware_bridge.sim.moteus_emu import (
    CALIBRATING_S,
    ENABLING_S,
    MoteusConfig,
    MoteusEmulator,
)

CTRL = moteus.Controller(id=1, transport=object())  # only builds frames here


def _send(emu: MoteusEmulator, cmd):
    reply = emu.handle(moteus_arbitration_id(cmd), cmd.data)
    if reply is None:
        return None
    msg = can.Message(
        arbitration_id=reply.arbitration_id,
        data=reply.data,
        is_fd=True,
        is_extended_id=reply.arbitration_id > 0x7FF,
    )
    return parse_message(msg)


def _engaged(emu: MoteusEmulator, position: float = 0.0, **kw):
    _send(emu, CTRL.make_stop(query=True))
    _send(emu, CTRL.make_position(position=position, velocity=0.0, query=True, **kw))
    emu.advance_to(emu.t + ENABLING_S + CALIBRATING_S + 1e-4)
    assert emu.mode == 10
    return emu


def test_default_query_reads_like_a_real_controller():
    emu = MoteusEmulator(1, position_rev=0.125)
    emu.velocity, emu.torque = -0.5, 0.25
    res = _send(emu, CTRL.make_query())
    assert res.id == 1
    v = res.values
    assert v[Register.MODE] == 0
    assert v[Register.POSITION] == pytest.approx(0.125)
    assert v[Register.VELOCITY] == pytest.approx(-0.5)
    assert v[Register.TORQUE] == pytest.approx(0.25)
    assert v[Register.VOLTAGE] == 14.0  # int8, 0.5 V per count
    assert v[Register.TEMPERATURE] == 30.0
    assert v[Register.FAULT] == 0


def test_custom_resolutions_and_unknown_registers():
    emu = MoteusEmulator(1, position_rev=1.23456)
    emu.velocity = 0.5
    cmd = CTRL.make_custom_query(
        {
            Register.POSITION: mp.INT16,
            Register.VELOCITY: mp.INT32,
            Register.MILLISECOND_COUNTER: mp.INT32,
            Register.ENCODER_1_POSITION: mp.F32,
        }
    )
    reply = emu.handle(moteus_arbitration_id(cmd), cmd.data)
    regs = parse_registers(reply.data)
    assert regs.response[Register.POSITION] == pytest.approx(1.23456, abs=1e-4)  # 1e-4 rev LSB
    assert regs.response[Register.VELOCITY] == pytest.approx(0.5, abs=1e-5)
    assert Register.MILLISECOND_COUNTER in regs.response
    assert [r for r, _ in regs.errors] == [Register.ENCODER_1_POSITION]


def test_reply_frame_layout():
    emu = MoteusEmulator(3)
    cmd = moteus.Controller(id=3, transport=object(), source_can_id=5, can_prefix=0x11).make_query()
    reply = emu.handle(moteus_arbitration_id(cmd), cmd.data)
    assert reply.arbitration_id == (0x11 << 16) | (3 << 8) | 5
    assert len(reply.data) in (*range(9), 12, 16, 20, 24, 32, 48, 64)  # a valid FD length
    body = parse_registers(reply.data)
    assert set(body.response) == {
        Register.MODE,
        Register.POSITION,
        Register.VELOCITY,
        Register.TORQUE,
        Register.VOLTAGE,
        Register.TEMPERATURE,
        Register.FAULT,
    }
    assert parse_registers(reply.data + b"\x50" * 8).response == body.response  # 0x50 = NOP
    # Frames for other controllers are ignored; a command without the reply bit gets none.
    other = moteus.Controller(id=4, transport=object()).make_query()
    assert emu.handle(moteus_arbitration_id(other), other.data) is None
    quiet = moteus.Controller(id=3, transport=object()).make_stop()
    assert emu.handle(moteus_arbitration_id(quiet), quiet.data) is None


def test_stop_to_position_passes_enabling_and_calibrating():
    emu = MoteusEmulator(1)
    _send(emu, CTRL.make_stop(query=True))
    assert _send(emu, CTRL.make_position(position=0.0, query=True)).values[Register.MODE] == 2
    emu.advance_to(ENABLING_S + 1e-5)
    assert emu.mode == 3
    emu.advance_to(ENABLING_S + CALIBRATING_S - 1e-4)
    assert emu.mode == 3 and emu.torque == 0.0
    emu.advance_to(ENABLING_S + CALIBRATING_S + 1e-4)
    assert emu.mode == 10


def test_pd_hold_against_a_constant_load():
    cfg = MoteusConfig()
    emu = _engaged(
        MoteusEmulator(1, cfg, load_torque=lambda th: 0.4), position=0.3, watchdog_timeout=math.nan
    )
    emu.advance_to(emu.t + 0.5)
    # Steady state of kp (x_c - x) = load: an error of load / kp, at rest.
    assert emu.position == pytest.approx(0.3 - 0.4 / cfg.kp_nm_per_rev, abs=1e-7)
    assert abs(emu.velocity) < 1e-6
    assert emu.torque == pytest.approx(0.4, abs=1e-6)


def test_torque_limit_shows_code_102_without_a_fault():
    emu = _engaged(MoteusEmulator(1), watchdog_timeout=math.nan)
    res = _send(
        emu,
        CTRL.make_position(position=5.0, maximum_torque=0.5, query=True, watchdog_timeout=math.nan),
    )
    emu.advance_to(emu.t + 0.001)
    res = _send(emu, CTRL.make_query())
    assert res.values[Register.MODE] == 10
    assert res.values[Register.FAULT] == 102
    assert res.values[Register.TORQUE] == pytest.approx(0.5)


def test_watchdog_latches_timeout_until_a_stop():
    emu = _engaged(MoteusEmulator(1), watchdog_timeout=0.02)
    t_cmd = emu.t
    _send(emu, CTRL.make_position(position=0.0, watchdog_timeout=0.02, query=True))
    for _ in range(3):  # queries do not feed the watchdog
        emu.advance_to(emu.t + 0.005)
        _send(emu, CTRL.make_query())
    emu.advance_to(t_cmd + 0.02 - 1e-4)
    assert emu.mode == 10
    emu.advance_to(t_cmd + 0.02 + 1e-4)
    assert emu.mode == 11
    res = _send(emu, CTRL.make_position(position=0.0, watchdog_timeout=0.02, query=True))
    assert res.values[Register.MODE] == 11  # latched: position commands are ignored
    emu.advance_to(emu.t + 0.05)
    assert emu.mode == 11
    assert _send(emu, CTRL.make_stop(query=True)).values[Register.MODE] == 0
    _send(emu, CTRL.make_position(position=0.0, watchdog_timeout=0.02, query=True))
    assert emu.mode == 2


def test_default_and_infinite_watchdog():
    cfg = MoteusConfig(default_timeout_s=0.03)
    emu = _engaged(MoteusEmulator(1, cfg))  # no watchdog register: the default
    t0 = emu.t
    _send(emu, CTRL.make_position(position=0.0, query=True))
    emu.advance_to(t0 + 0.03 + 1e-4)
    assert emu.mode == 11
    emu = _engaged(MoteusEmulator(1, cfg), watchdog_timeout=math.nan)
    emu.advance_to(emu.t + 1.0)
    assert emu.mode == 10


def test_timeout_mode_zero_velocity_damps():
    emu = _engaged(MoteusEmulator(1, MoteusConfig(timeout_mode=12)), watchdog_timeout=0.01)
    emu.velocity = 3.0
    emu.advance_to(emu.t + 0.2)
    assert emu.mode == 11 and abs(emu.velocity) < 0.05


def test_injected_fault_ignores_commands_until_a_stop():
    emu = _engaged(MoteusEmulator(1), watchdog_timeout=math.nan)
    emu.inject_fault(33)
    res = _send(emu, CTRL.make_position(position=0.2, query=True))
    assert (res.values[Register.MODE], res.values[Register.FAULT]) == (1, 33)
    emu.advance_to(emu.t + 0.01)
    assert emu.torque == 0.0 and emu.mode == 1
    res = _send(emu, CTRL.make_stop(query=True))
    assert (res.values[Register.MODE], res.values[Register.FAULT]) == (0, 0)


def test_velocity_and_acceleration_limits_make_a_trapezoid():
    emu = _engaged(MoteusEmulator(1), watchdog_timeout=math.nan)
    _send(
        emu,
        CTRL.make_position(
            position=1.0,
            velocity=0.0,
            velocity_limit=2.0,
            accel_limit=20.0,
            watchdog_timeout=math.nan,
            query=True,
        ),
    )
    t0 = emu.t
    emu.advance_to(t0 + 0.05)  # accelerating: v = a t
    assert emu.control_velocity == pytest.approx(1.0, rel=1e-2)
    emu.advance_to(t0 + 0.3)  # cruising at the limit: x = v^2 / 2a + v (t - v/a)
    assert emu.control_velocity == pytest.approx(2.0)
    assert emu.control_position == pytest.approx(0.1 + 2.0 * (0.3 - 0.1), abs=2e-3)
    emu.advance_to(t0 + 1.0)
    assert emu.control_position == 1.0 and emu.control_velocity == 0.0
    assert emu.position == pytest.approx(1.0, abs=1e-3)


def test_the_real_client_over_the_bus():
    """moteus.Controller with moteus.PythonCan on a bus shared with the emulator."""
    from firmware_bridge.clock import LockstepClock
    from firmware_bridge.sim.vbus import SelectableVirtualBus  # noqa: F401 (registered)
    from firmware_bridge.tendon import TendonMotor

    channel = "moteus-emu-test"

    class World:
        def __init__(self):
            self.bus = can.Bus(interface="hasta_virtual", channel=channel)
            self.emu = MoteusEmulator(1)

        def service(self):
            n = 0
            while (msg := self.bus.recv(0)) is not None:
                n += 1
                r = self.emu.handle(msg.arbitration_id, bytes(msg.data))
                if r is not None:
                    self.bus.send(
                        can.Message(
                            arbitration_id=r.arbitration_id,
                            data=r.data,
                            is_fd=True,
                            bitrate_switch=True,
                            is_extended_id=r.arbitration_id > 0x7FF,
                        )
                    )
            return n

        def before_tick(self):
            pass

        def tick(self, t):
            self.emu.advance_to(t)

    async def main():
        clock = LockstepClock()
        world = World()
        clock.attach(world)
        transport = moteus.PythonCan(interface="hasta_virtual", channel=channel, fd=True)
        motor = TendonMotor(transport, clock, watchdog_timeout_s=0.05)
        states = [await motor.stop()]
        for _ in range(15):
            states.append(await motor.hold(0.1))
            await clock.sleep_until(clock.now() + 0.001)
        states.append(await motor.query())
        transport.close()
        world.bus.shutdown()
        return states, world.emu

    states, emu = asyncio.run(main())
    assert [s.mode for s in states[:3]] == [0, 2, 3]  # 1 ms enabling, then calibrating
    assert states[-1].mode == 10
    assert states[-1].position_rev == pytest.approx(emu.position, abs=1e-6)
