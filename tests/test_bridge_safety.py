"""Every injected fault reaches the safe state within 100 ms, none is missed, the log is whole.

Lockstep runs on the simulated robot with the real physics (the exact plant, robot physics:
the tendon moves when the emulated moteus takes the commands); each fault starts at 150 ms, in
the first stance, with the tendon released and the motor engaged.
"""

from __future__ import annotations

from pathlib import Path

import can
import pytest

from firmware_bridge.canlog import decode_log
from firmware_bridge.compression import CompressionMap
from firmware_bridge.controller import ControllerConfig, Phase
from firmware_bridge.safety import SafeReason
from firmware_bridge.sim.faults import FaultSpec
from firmware_bridge.sim.harness import run_controller
from firmware_bridge.sim.plant_physics import PlantPhysics
from hasta_ctrl.params import HopParams

ROOT = Path(__file__).resolve().parents[1]
HP = HopParams.from_values(k_l=4279, d_l=35, k_g=4420, d_g=35.2, E_in=0.97, h0=0.05)
T_FAULT = 0.15
R = SafeReason

CASES = [
    # (id, fault, the reasons it may latch)
    ("pico-drop", FaultSpec("drop", "pico", T_FAULT, rate=0.2), {R.PICO_GAP}),
    ("pico-delay", FaultSpec("delay", "pico", T_FAULT, delay_s=0.03), {R.PICO_SILENT, R.PICO_LATE}),
    ("pico-corrupt", FaultSpec("corrupt", "pico", T_FAULT, rate=0.5), {R.MALFORMED_FRAME}),
    ("pico-truncate", FaultSpec("truncate", "pico", T_FAULT), {R.MALFORMED_FRAME}),
    ("pico-out-of-range", FaultSpec("out_of_range", "pico", T_FAULT), {R.MALFORMED_FRAME}),
    ("pico-silence", FaultSpec("silence", "pico", T_FAULT), {R.PICO_SILENT}),
    (
        "pico-reboot",
        FaultSpec("reboot", "pico", T_FAULT, reboot_s=0.01),
        {R.NODE_REBOOT, R.PICO_GAP},
    ),
    ("arduino-silence", FaultSpec("silence", "arduino", T_FAULT), {R.ARDUINO_SILENT}),
    ("arduino-reboot", FaultSpec("reboot", "arduino", T_FAULT, reboot_s=0.03), {R.NODE_REBOOT}),
    ("arduino-corrupt", FaultSpec("corrupt", "arduino", T_FAULT), {R.MALFORMED_FRAME}),
    ("arduino-out-of-range", FaultSpec("out_of_range", "arduino", T_FAULT), {R.MALFORMED_FRAME}),
    ("arduino-delay", FaultSpec("delay", "arduino", T_FAULT, delay_s=0.07), {R.ARDUINO_SILENT}),
    ("esp32-drop", FaultSpec("drop", "esp32", T_FAULT, rate=0.5), {R.COUNTER_GAP}),
    ("esp32-silence", FaultSpec("silence", "esp32", T_FAULT), {R.ESP32_SILENT}),
    ("esp32-out-of-range", FaultSpec("out_of_range", "esp32", T_FAULT), {R.MALFORMED_FRAME}),
    ("moteus-drop", FaultSpec("drop", "moteus", T_FAULT), {R.MOTEUS_NO_REPLY}),
    ("moteus-delay", FaultSpec("delay", "moteus", T_FAULT, delay_s=0.02), {R.MOTEUS_NO_REPLY}),
    ("moteus-silence", FaultSpec("silence", "moteus", T_FAULT), {R.MOTEUS_NO_REPLY}),
    ("moteus-reboot", FaultSpec("reboot", "moteus", T_FAULT, reboot_s=0.05), {R.MOTEUS_NO_REPLY}),
    ("moteus-fault", FaultSpec("moteus_fault", "moteus", T_FAULT, code=33), {R.MOTEUS_FAULT}),
    ("error-frame", FaultSpec("error_frame", "pico", T_FAULT), {R.BUS_ERROR}),
    ("bus-off", FaultSpec("bus_off", "pico", T_FAULT), {R.BUS_ERROR}),
]


@pytest.fixture(scope="module")
def lut():
    return CompressionMap.from_table(ROOT / "data" / "compression" / "table.csv")


def _run(lut, faults, tmp_path, *, duration_s=0.3, seed=3, tap=None, **kw):
    def before(backend):
        if tap is not None:
            tap["bus"] = can.Bus(interface="hasta_virtual", channel=backend.channel)

    return run_controller(
        PlantPhysics(HP),
        lut,
        config=ControllerConfig(**kw),
        faults=faults,
        seed=seed,
        duration_s=duration_s,
        log_path=tmp_path / "run.blf",
        before=before,
    )


@pytest.mark.parametrize("fault, reasons", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_fault_reaches_the_safe_state_within_100_ms(lut, tmp_path, fault, reasons):
    tap = {}
    run = _run(lut, [fault], tmp_path, tap=tap)
    ctl = run.controller
    effects = run.faults.effects
    assert effects, "the fault never took effect"
    t_effect = effects[0].t
    safe = ctl.latch.history[0]
    assert safe.reason in reasons, f"latched {safe.reason.label}: {safe.detail}"
    assert 0.0 <= safe.t - t_effect <= 0.100, (safe.t, t_effect, safe.detail)
    # The safe state acted on the robot: the motor stopped, the bellows held, and the
    # heartbeat told the nodes why, all within 100 ms of the fault.
    dec = decode_log(run.log_path)
    hb = dec.heartbeat
    first_safe = hb[hb["mode"] == 2]["t_rx"].min()
    assert first_safe - t_effect <= 0.100
    assert int(hb[hb["mode"] == 2]["safe_reason"].iloc[0]) == int(safe.reason)
    motor = dec.motor
    stops = motor[
        (motor["kind"] == "moteus_command") & (motor["mode"] == 0) & (motor["t_rx"] > T_FAULT)
    ]
    assert stops["t_rx"].min() - t_effect <= 0.100
    sp = dec.setpoints
    assert sp[sp["hold"] == 1]["t_rx"].min() - t_effect <= 0.100
    assert ctl.phase == Phase.DONE and ctl.latch.latched  # still latched at the end
    # The robot (the plant) was in its first stance, tendon released, and never retracted
    # after the fault: the stopped motor leaves the tendon slack.
    phys = run.robot.physics
    assert phys.running and len(phys.touchdowns) == 1
    assert not [t for t, k in phys.events if k == "retract" and t >= t_effect]
    # Every frame on the bus up to the stop is in the log.
    tapped = []
    while (m := tap["bus"].recv(0)) is not None:
        tapped.append((m.arbitration_id, bytes(m.data)))
    tap["bus"].shutdown()
    logged = [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(run.log_path))]
    assert logged == tapped


def test_no_fault_no_trip(lut, tmp_path):
    run = _run(lut, [], tmp_path)
    assert [s.reason for s in run.controller.latch.history] == [R.SHUTDOWN]
    assert not run.faults.effects


def test_safe_state_is_latched_until_reset(lut, tmp_path):
    # 40 ms of Pico silence, then it comes back: the controller stays safe until reset.
    fault = FaultSpec("silence", "pico", 0.12, duration_s=0.04)
    run = run_controller(
        PlantPhysics(HP), lut, config=ControllerConfig(), faults=[fault], duration_s=0.3
    )
    ctl = run.controller
    assert ctl.latch.history[0].reason == R.PICO_SILENT
    assert [e["kind"] for e in ctl.events].count("safe") == 1
    assert "reset" not in [e["kind"] for e in ctl.events]
    steps = ctl.timing_frame()
    after = steps[steps["t_wake_s"] > 0.17]
    assert set(after["phase"]) <= {Phase.SAFE}  # the Pico came back; the latch held


def test_reset_is_refused_while_a_node_is_silent_then_hopping_resumes(lut):
    import asyncio

    from firmware_bridge.clock import LockstepClock
    from firmware_bridge.controller import HoppingController
    from firmware_bridge.sim.backend import SimBackend
    from firmware_bridge.sim.faults import FaultInjector
    from firmware_bridge.sim.robot import SimRobot

    injector = FaultInjector((FaultSpec("silence", "esp32", 0.05, duration_s=0.1),))
    backend = SimBackend(
        lambda ch: SimRobot(PlantPhysics(HP), ch, faults=injector), clock=LockstepClock()
    ).open()
    ctl = HoppingController(backend, lut, ControllerConfig())
    answers = {}

    async def main():
        task = asyncio.ensure_future(ctl.run(duration_s=0.45))
        while backend.clock.now() < 0.12:
            await asyncio.sleep(0)
        answers["silent"] = ctl.reset()
        while backend.clock.now() < 0.20:
            await asyncio.sleep(0)
        answers["back"] = ctl.reset()
        await task

    try:
        asyncio.run(main())
    finally:
        backend.close()
    assert answers == {"silent": False, "back": True}
    kinds = [e["kind"] for e in ctl.events]
    assert kinds.index("safe") < kinds.index("reset") < len(kinds) - 1
    assert kinds.count("run") == 2  # started again after the reset
    assert any(e["kind"] == "release" and e["t_s"] > 0.2 for e in ctl.events)


def test_a_node_that_never_appears_is_a_fault_at_startup(lut, tmp_path):
    run = _run(
        lut,
        [FaultSpec("silence", "esp32", 0.0)],
        tmp_path,
        duration_s=0.2,
        startup_timeout_s=0.1,
    )
    s = run.controller.latch.history[0]
    assert s.reason == R.ESP32_SILENT and s.t == pytest.approx(0.1, abs=0.002)
    assert "did not appear" in s.detail
