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


def _reference_pico_frame(pico, t, state, k_l, running):
    """The Pico's sample as it was written first: one ``normal(0, sd)`` draw per noise."""
    import numpy as np

    from firmware_bridge.sim.nodes import K_L_HARDWARE, pico_signals

    rng = pico.rng
    counter = int(round((t - pico._t_boot) * pico.rate_hz))
    noise_rng = pico.compression_rng if running else rng
    comp = state.leg_compression_m + noise_rng.normal(0.0, pico.compression_noise_m)
    comp = min(0.2, max(-0.05, comp))
    touch_v = (2.8 if state.contact else 0.2) + rng.normal(0.0, 0.02)
    lo, hi = K_L_HARDWARE
    p0 = 100.0 + 40.0 * (min(max(k_l, lo), hi) - lo) / (hi - lo)
    pressures = [
        min(400.0, max(0.0, g * (p0 + 2000.0 * state.leg_compression_m) + rng.normal(0.0, 0.05)))
        for g in pico.GAINS
    ]
    assert isinstance(rng, np.random.Generator)
    signals = pico_signals(counter, state.contact, pico.boot, touch_v, pressures, comp)
    return pico.protocol.encode("PICO_SAMPLE", signals, timestamp=t).data


@given(
    comp=st.floats(-0.06, 0.21, allow_nan=False),
    contact=st.booleans(),
    k_l=st.floats(2000.0, 7000.0),
    noise=st.sampled_from([0.0, 3e-4, 2e-3]),
    seed=st.integers(0, 2**32 - 1),
)
@settings(max_examples=60, deadline=None)
def test_pico_sample_draws_its_noise_in_one_call_with_the_same_numbers(
    comp, contact, k_l, noise, seed
):
    """``SimPico.sample`` draws the noises of one generator in one ``standard_normal`` call;
    its frames equal those of one ``normal`` draw per noise, byte for byte, with the
    compression's own generator or the shared one, running or not."""
    import numpy as np

    from firmware_bridge.protocol import Protocol
    from firmware_bridge.sim.nodes import SimPico
    from firmware_bridge.sim.physics import PhysicsState

    protocol = Protocol()
    state = PhysicsState(0.0, 0.2, 0.0, 0.1, 0.0, 0.0, contact, comp)
    for separate in (True, False):
        picos = []
        for _ in range(2):
            rng = np.random.default_rng(seed)
            own = np.random.default_rng(seed + 1) if separate else None
            picos.append(SimPico(protocol, rng, compression_rng=own, compression_noise_m=noise))
        new, ref = picos
        for k, running in enumerate((False, True, True, False, True)):
            t = (k + 1) * 1e-3
            want = _reference_pico_frame(ref, t, state, k_l, running)
            ref.boot = False
            ref._schedule(t)
            assert new.sample(t, state, k_l, running=running).data == want


def test_a_stopped_motor_unwound_by_the_tendon_equals_the_substep_reference():
    """Stopped with the tendon loaded (as at a release), the motor turns under the load and
    comes to rest: the stopped-mode loop and ``_step`` for every substep equal after every
    tick, and the loop is what ran."""
    emus, runs = [], []
    for fast in (True, False):
        emu = MoteusEmulator(1, load_torque=lambda th: SPOOL.load_torque_nm(th, 0.0))
        emu._fast = fast
        for cmd in (CTRL.make_stop(), CTRL.make_position(position=6.0, watchdog_timeout=0.5)):
            emu.handle(moteus_arbitration_id(cmd), cmd.data)
        emu.advance_to(0.2)  # wound up: the spool loaded
        stop = CTRL.make_stop(query=True)
        emu.handle(moteus_arbitration_id(stop), stop.data)
        if fast:
            loop = emu._run_stopped
            emu._run_stopped = lambda t_end, loop=loop: runs.append(t_end) or loop(t_end)
        emus.append(emu)
    assert SPOOL.load_torque_nm(emus[0].position, 0.0) > 0.0
    moved = False
    for k in range(1, 400):
        for emu in emus:
            emu.advance_to(0.2 + k * 1e-3)
        a, b = (_state(e) for e in emus)
        assert all(_same(x, y) for x, y in zip(a, b, strict=True)), (k, a, b)
        moved |= emus[0].velocity != 0.0
    assert moved and len(runs) >= 100


def test_pico_noise_blocks_give_the_numbers_of_one_draw_each_over_many_blocks():
    """1200 samples (several of the noise's 256-number blocks, running and not, the
    compression's own generator and a shared one, and the drop's skipped draw): every frame
    equals the one-draw-per-noise reference, byte for byte."""
    import numpy as np

    from firmware_bridge.protocol import Protocol
    from firmware_bridge.sim.nodes import SimPico
    from firmware_bridge.sim.physics import PhysicsState

    protocol = Protocol()
    for separate in (True, False):
        new, ref = (
            SimPico(
                protocol,
                np.random.default_rng(7),
                compression_rng=np.random.default_rng(8) if separate else None,
            )
            for _ in range(2)
        )
        for k in range(1, 1201):
            t = k * 1e-3
            running = k > 40
            if k == 41:  # the drop's own draw
                new.skip_compression_draw()
                ref.compression_rng.standard_normal()
            state = PhysicsState(t, 0.2, 0.0, 0.1, 0.0, 0.0, k % 230 < 90, 0.01 + 1e-5 * k)
            want = _reference_pico_frame(ref, t, state, 4279.0, running)
            ref.boot = False
            ref._schedule(t)
            assert new.sample(t, state, 4279.0, running=running).data == want, (separate, k)
