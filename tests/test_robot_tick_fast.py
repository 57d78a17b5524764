"""The cheaper simulated-robot tick gives the numbers of the reference code path, to the bit:
the moteus emulation's fast paths (``MoteusEmulator._fast``: the position-mode loop against
``_step`` for every substep, the parse memo, the reply plans) against the plain code, replies
byte for byte, and the spool's one-call load torque against its parts."""

from __future__ import annotations

import math

import moteus
from conftest import moteus_arbitration_id
from hypothesis import given, settings
from hypothesis import strategies as st
from moteus import multiplex as mp
from moteus.protocol import Register

from firmware_bridge.sim.moteus_emu import MoteusEmulator
from firmware_bridge.spool import SpoolModel

CTRL = moteus.Controller(id=1, transport=object())  # only builds frames here
SPOOL = SpoolModel()
FIELDS = (
    "t",
    "position",
    "velocity",
    "torque",
    "mode",
    "fault",
    "_timer",
    "control_position",
    "control_velocity",
    "command_target",
)


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b


def _state(emu):
    return tuple(getattr(emu, f) for f in FIELDS)


finite = st.floats(-3.0, 3.0, allow_nan=False)
maybe = st.one_of(st.none(), st.floats(0.0, 40.0, allow_nan=False))
positions = st.builds(
    lambda p, v, vl, al, wd, mt, kp: CTRL.make_position(
        position=p,
        velocity=v,
        velocity_limit=vl,
        accel_limit=al,
        watchdog_timeout=wd,
        maximum_torque=mt,
        kp_scale=kp,
        query=True,
    ),
    finite,
    st.floats(-1.0, 1.0),
    maybe,
    maybe,
    st.sampled_from([0.003, 0.0105, 0.05, math.nan]),
    st.sampled_from([None, 0.3, 2.0]),
    st.sampled_from([None, 0.5, 1.0]),
)
custom_queries = st.dictionaries(
    st.sampled_from(
        [
            Register.MODE,
            Register.POSITION,
            Register.VELOCITY,
            Register.TORQUE,
            Register.Q_CURRENT,
            Register.POWER,
            Register.FAULT,
            Register.CONTROL_POSITION,
            Register.POSITION_ERROR,
            Register.MILLISECOND_COUNTER,
            Register.ENCODER_1_POSITION,  # not emulated: a READ error
            Register.ABS_POSITION,  # not emulated either
        ]
    ),
    st.sampled_from([mp.INT8, mp.INT16, mp.INT32, mp.F32]),
    min_size=1,
).map(CTRL.make_custom_query)
commands = st.one_of(
    positions,
    positions,
    custom_queries,
    st.just(CTRL.make_query()),
    st.just(CTRL.make_stop(query=True)),
    st.just(CTRL.make_brake(query=True)),
)
steps = st.lists(
    st.tuples(
        st.one_of(st.none(), st.none(), st.none(), commands),
        st.sampled_from([0.001, 0.001, 0.001, 0.00037, 0.0042]),
        st.floats(-0.01, 0.06),  # the leg's compression this tick
    ),
    min_size=1,
    max_size=80,
)


@settings(max_examples=150, derandomize=True, deadline=None)
@given(script=steps)
def test_position_loop_equals_the_substep_reference_to_the_bit(script):
    """Random commands (limits, watchdogs that run out within a tick, torque limits, stops,
    brakes), ticks of uneven length and a tendon load that changes each tick: every field
    of both emulators equal after every tick."""
    emus = []
    for fast in (True, False):
        leg = {"c": 0.0}
        emu = MoteusEmulator(1, load_torque=lambda th, leg=leg: SPOOL.load_torque_nm(th, leg["c"]))
        emu._fast = fast  # the instance's switch (the class default is True)
        for cmd in (CTRL.make_stop(), CTRL.make_position(position=0.5, watchdog_timeout=0.2)):
            emu.handle(moteus_arbitration_id(cmd), cmd.data)
        emu.advance_to(0.01)  # engaged: position mode
        emus.append((emu, leg))
    for cmd, dt, comp in script:
        outs = []
        for emu, leg in emus:
            leg["c"] = comp
            reply = None if cmd is None else emu.handle(moteus_arbitration_id(cmd), cmd.data)
            outs.append(None if reply is None else (reply.arbitration_id, reply.data))
            emu.advance_to(emu.t + dt)
        assert outs[0] == outs[1]
        a, b = (_state(e) for e, _ in emus)
        assert all(_same(x, y) for x, y in zip(a, b, strict=True)), (a, b)


@settings(max_examples=300, derandomize=True, deadline=None)
@given(theta=st.floats(-2.0, 30.0), comp=st.floats(-0.05, 0.2))
def test_spool_load_torque_in_one_call_equals_its_parts(theta, comp):
    parts = SPOOL.radius_m(theta) * SPOOL.tension_n(theta, comp)
    assert SPOOL.load_torque_nm(theta, comp) == parts
