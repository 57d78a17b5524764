"""Cheaper parameter changes: the plant's constants built ahead as one batch
(``Plant.prepare``), cut from a batch (``RobotBases.row``, ``_Batch.row``), or reused across an
``E_in`` change (``like=``); the simulated robot's forecast of the bellows (``leg_forecast``) and
its hold angles folded into the leg updates. None of it may change a number."""

import math

import numpy as np
import pytest
from conftest import moteus_arbitration_id

from firmware_bridge.sim.moteus_emu import POSITION
from firmware_bridge.sim.plant_physics import PlantPhysics
from firmware_bridge.sim.robot import RobotConfig, SimRobot
from hasta_ctrl.model import robot_theta
from hasta_ctrl.params import HopParams, ParamBatch, ParameterError
from hasta_ctrl.sim import plant as plant_module
from hasta_ctrl.sim import robot as robot_module
from hasta_ctrl.sim.plant import Plant, PlantError, TouchTendon
from hasta_ctrl.sim.robot import RobotBases
from hasta_ctrl.sim.simulate import _Batch

RUNS = [
    dict(k_l=5341.0, d_l=20.0, E_in=0.9),
    dict(k_l=4420.123456, d_l=15.0, E_in=1.1, k_g=2401.7, d_g=53.3),
    dict(k_l=3000.0, d_l=40.0, E_in=0.5),
    dict(k_l=7000.0, d_l=0.0, E_in=0.8, k_g=8000.0, d_g=0.0),
]


def _same(a, b, where="") -> None:
    """Every array of two constants objects equal, bit for bit (the same shapes and dtypes)."""
    if isinstance(a, dict):
        ka = {k for k, v in a.items() if isinstance(v, np.ndarray)}
        kb = {k for k, v in b.items() if isinstance(v, np.ndarray)}
        assert ka == kb, where
        for k in ka:
            _same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, tuple):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _same(x, y, f"{where}[{i}]")
    elif isinstance(a, np.ndarray):
        assert a.shape == b.shape and a.dtype == b.dtype, (where, a.shape, b.shape)
        if a.dtype == object:
            assert (a == b).all(), where
        else:
            np.testing.assert_array_equal(a, b, err_msg=where)
    else:
        va = {k: v for k, v in vars(a).items() if not k.startswith("_")}
        vb = {k: v for k, v in vars(b).items() if not k.startswith("_")}
        assert set(va) == set(vb), where
        for k, v in va.items():
            if isinstance(v, np.ndarray | dict | tuple) or hasattr(v, "__dict__"):
                _same(v, vb[k], f"{where}.{k}")
            else:
                assert v == vb[k], f"{where}.{k}"


def _theta(values) -> np.ndarray:
    return robot_theta(HopParams.from_values(**values), 0.0)


def test_a_run_cut_from_a_batch_equals_the_run_built_alone():
    params = [HopParams.from_values(**v) for v in RUNS]
    robot = RobotBases(np.concatenate([robot_theta(p, 0.0) for p in params]))
    batch = ParamBatch.from_params(params)
    paper = _Batch(batch)
    for i, p in enumerate(params):
        _same(robot.row(i), RobotBases(robot_theta(p, 0.0)), f"robot {i}")
        _same(paper.row(i), _Batch(ParamBatch.from_params(p)), f"paper {i}")
        _same(batch.row(i).values, ParamBatch.from_params(p).values, f"params {i}")


@pytest.mark.parametrize("change", [dict(E_in=1.3), dict(E_in=0.31), dict(k_l=6100.0)])
def test_bases_built_like_others_equal_a_fresh_build(change):
    """``like=``: the eigendecompositions of bases that differ in ``E_in`` only are reused;
    with another stiffness (other matrices) the bases are built afresh: equal either way."""
    for values in RUNS:
        new = {**values, **change}
        old_robot = RobotBases(_theta(values))
        _same(RobotBases(_theta(new), like=old_robot), RobotBases(_theta(new)), str(new))
        old_paper = _Batch(ParamBatch.from_params(HopParams.from_values(**values)))
        fresh = _Batch(ParamBatch.from_params(HopParams.from_values(**new)))
        like = _Batch(ParamBatch.from_params(HopParams.from_values(**new)), like=old_paper)
        _same(like, fresh, str(new))


def _ramp(physics: str, mode: str):
    """A bellows ramp 5341 -> 4279 N/m with a leg update every 10 ms, a new energy with each,
    and one change of the energy alone between updates; ``mode``: ``fresh`` (every change
    builds the plant's constants anew), ``reuse`` (the plant's default), ``prepared`` (sets
    prepared ahead, their energy a little off, so that they are rebased), ``exact`` (sets
    prepared exactly)."""
    hp = HopParams.from_values(k_l=5341.0, d_l=35.0, k_g=4420.0, d_g=35.2, E_in=0.97)
    controller = "external" if physics == "robot" else "builtin"
    plant = Plant(hp, physics=physics, controller=controller)
    if mode == "fresh":
        plant._constants = lambda new: None
    k = [5341.0]

    def step(k_l):
        return k_l + (4279.0 - k_l) * (1.0 - math.exp(-0.01 / 1.5))

    def energy(n):
        return 0.97 + 0.01 * math.sin(0.37 * n)

    states, tendon = [], TouchTendon()
    for n in range(1, 1801):
        t = n * 1e-3
        plant.advance_to(t)
        states.append(plant.z)
        if physics == "robot":
            tendon.step(plant, t)
        if n % 10:
            continue
        if n % 100 == 10 and mode in ("prepared", "exact"):
            ahead, kk = [], k[0]
            for j in range(10):
                kk = step(kk)
                e = energy(n + 10 * j) + (1e-4 if mode == "prepared" else 0.0)
                ahead.append(plant.leg_params(k_l=kk, E_in=e))
            assert plant.prepare(ahead) == 10
        k[0] = step(k[0])
        plant.set_leg(k_l=k[0], E_in=energy(n))
        if n % 20 == 0:
            plant.set_leg(E_in=energy(n) + 0.002)  # the energy alone
    return np.array(states), plant.hops


@pytest.mark.parametrize("physics", ["robot", "paper"])
def test_prepared_and_reused_constants_change_no_number(physics):
    ref_states, ref_hops = _ramp(physics, "fresh")
    assert len(ref_hops) >= 5
    for mode in ("reuse", "prepared", "exact"):
        states, hops = _ramp(physics, mode)
        np.testing.assert_array_equal(states, ref_states, err_msg=mode)
        assert len(hops) == len(ref_hops)
        for a, b in zip(hops, ref_hops, strict=True):
            assert a.values.keys() == b.values.keys()
            for name in a.values:
                np.testing.assert_array_equal(a.values[name], b.values[name], err_msg=name)


def test_prepared_sets_are_used_and_none_is_built_again(monkeypatch):
    """A set prepared is not built again when it comes (counting the plant's builds of one
    run); a change of ``E_in`` alone builds nothing anew either (it rebases)."""
    hp = HopParams.from_values(k_l=5341.0, E_in=0.97)
    plant = Plant(hp, controller="external")
    plant.advance_to(0.05)
    fresh = []
    original = robot_module.RobotBases.__init__

    def counting(self, theta, like=None):
        if like is None and np.atleast_2d(theta).shape[0] == 1:
            fresh.append(float(np.atleast_2d(theta)[0, 4]))
        original(self, theta, like=like)

    monkeypatch.setattr(robot_module.RobotBases, "__init__", counting)
    ks = [5300.0 - 10.0 * i for i in range(6)]
    assert plant.prepare([plant.leg_params(k_l=k) for k in ks]) == 6
    for i, k in enumerate(ks):
        plant.set_leg(k_l=k)
        plant.advance_to(0.05 + 0.01 * (i + 1))
    plant.set_leg(E_in=0.9)
    plant.advance_to(0.2)
    assert fresh == []
    plant.set_leg(k_l=5000.0)  # not prepared
    assert fresh == [5000.0]
    plant.set_leg(k_l=ks[0])  # prepared sets are used once
    assert fresh == [5000.0, ks[0]]


def test_prepare_refuses_what_is_not_a_parameter_set_and_leaves_out_what_cannot_run():
    plant = Plant(HopParams.from_values(k_l=5341.0, E_in=0.97), controller="external")
    with pytest.raises(ParameterError, match="set 1 must be a HopParams"):
        plant.prepare([plant.params, {"k_l": 5000.0}])
    with pytest.raises(ValueError, match="at most 1024"):
        plant.prepare([plant.params] * (plant_module.Plant.PREPARE_LIMIT + 1))
    extreme = plant.leg_params(k_l=1e20)
    assert plant.prepare([plant.leg_params(k_l=5000.0), extreme]) == 1
    with pytest.raises(PlantError, match="flight leg oscillator"):
        plant.set_leg(k_l=1e20)
    assert plant.params.leg.k_l == 5341.0  # nothing changed
    assert plant.prepare([]) == 0


def test_the_arduino_foresees_its_bellows_exactly():
    from firmware_bridge.protocol import Protocol
    from firmware_bridge.sim.nodes import SimArduino

    node = SimArduino(Protocol(), k_l0=5341.0, t0=0.25)
    node.target = 3351.0
    times = [0.25 + k * 1e-3 for k in range(1, 400)]
    foreseen = node.forecast(times)
    assert node.k_l == 5341.0  # unchanged by the forecast
    seen = []
    for t in times:
        node.advance_to(t)
        seen.append(node.k_l)
    assert foreseen == seen
    node.holding = True
    assert node.forecast(times[:3]) == [node.k_l] * 3


def _robot(config: RobotConfig, channel: str):
    physics = PlantPhysics(
        HopParams.from_values(k_l=5341.0, E_in=0.97, k_g=2401.7, d_g=53.3), physics="paper"
    )
    robot = SimRobot(physics, channel, interface="virtual", config=config)
    return robot, physics


def _drive(robot, ticks: int, grid: bool):
    """The real-time loop's ticks (``SimRobot._run``: tick ``k`` at ``t0 + k * tick``, the grid
    recorded) without its clock; the bellows set off at tick 100."""
    robot._set_leg(robot.arduino.k_l, None)
    robot.physics.retract()  # the drop
    t0 = robot.t
    states = []
    for k in range(1, ticks + 1):
        if k == 100:
            robot.arduino.target = 3351.0
        if grid:
            robot._grid = (t0, k)
        robot.tick(t0 + k * robot.config.tick_s)
        states.append(robot._state)
    return states


def test_the_robot_foresees_the_legs_and_the_physics_is_what_it_was():
    """The forecast prepares the bellows' next legs; the physics gets the same legs at the same
    times and its motion is the same as without a forecast."""
    config = RobotConfig(k_l0=5341.0)
    robot, physics = _robot(config, "prepare-a")
    plain, plain_physics = _robot(RobotConfig(k_l0=5341.0, leg_forecast=0), "prepare-b")
    try:
        states = _drive(robot, 900, grid=True)
        plain_states = _drive(plain, 900, grid=True)
    finally:
        robot.bus.shutdown()
        plain.bus.shutdown()
    assert states == plain_states
    assert physics.commands == plain_physics.commands
    assert robot.leg_updates == plain.leg_updates >= 35
    assert plain.leg_forecast_hits == 0
    # one forecast of 12 at the start, then the updates it foresaw, and so on
    assert robot.leg_forecast_hits >= 0.85 * robot.leg_updates


def test_without_the_real_time_grid_nothing_is_foreseen():
    robot, _ = _robot(RobotConfig(k_l0=5341.0), "prepare-c")
    try:
        _drive(robot, 300, grid=False)
    finally:
        robot.bus.shutdown()
    assert robot.leg_updates > 0 and robot.leg_forecast_hits == 0


def test_a_new_hold_angle_waits_for_the_leg_update_only_in_real_time_while_the_bellows_move():
    """The controller's hold angle changes as the stiffness does: in real time, while the
    bellows move, the tendon already retracted, its energy reaches the physics with the next
    leg update (with the stiffness of then); otherwise at once, as before."""
    import moteus

    ctrl = moteus.Controller(id=1, transport=object())  # builds the frames only

    def command(robot, position):
        cmd = ctrl.make_position(position=position, velocity=0.0, watchdog_timeout=math.nan)
        robot.moteus.handle(moteus_arbitration_id(cmd), cmd.data)
        robot._couple_tendon()  # what service() does after a moteus frame

    for realtime in (False, True):
        robot, physics = _robot(RobotConfig(k_l0=5341.0), f"prepare-hold-{realtime}")
        try:
            stop = ctrl.make_stop()
            robot.moteus.handle(moteus_arbitration_id(stop), stop.data)
            command(robot, 0.40)
            _drive(robot, 150, grid=True)  # the motor holds 0.40 rev; the bellows move
            assert robot.moteus.mode == POSITION and robot.arduino.moving
            robot.realtime = realtime
            n = len(physics.commands)
            command(robot, 0.41)  # a new hold angle, the tendon already retracted
            new = physics.commands[n:]
            if realtime:
                assert new == []  # not yet
                robot._next_leg_t = -math.inf  # the next tick is a leg update
                robot.tick(robot.t + robot.config.tick_s)
                new = physics.commands[n:]
            assert [c.kind for c in new] == (["set_leg"] if realtime else ["set_leg", "retract"])
            k_l = new[0].k_l
            assert k_l == robot.arduino.k_l
            p = robot.config.spool.compression_m(robot.moteus.command_target, k_l)
            assert new[0].E_in == pytest.approx(0.5 * k_l * p * p, rel=1e-12)
        finally:
            robot.bus.shutdown()


@pytest.mark.parametrize("realtime", [False, True])
def test_the_tendon_going_slack_or_taut_keeps_the_forecast(realtime):
    """A release while the bellows move changes only the leg's energy (a slack tendon's is the
    physics' own), which the plant rebases, and a retract between two leg updates brings the
    bellows' stiffness of its moment (in real time the last leg update's: an energy change
    alone): neither costs a new forecast, and the physics gets exactly what a robot without
    a forecast sends it."""
    import moteus

    ctrl = moteus.Controller(id=1, transport=object())  # builds the frames only

    def run(config, channel):
        robot, physics = _robot(config, channel)
        robot.realtime = realtime
        batches = []
        prepare = physics.prepare_legs
        physics.prepare_legs = lambda legs: batches.append(robot._grid[1]) or prepare(legs)

        def command(position):
            cmd = ctrl.make_position(position=position, velocity=0.0, watchdog_timeout=math.nan)
            robot.moteus.handle(moteus_arbitration_id(cmd), cmd.data)
            robot._couple_tendon()  # what service() does after a moteus frame

        try:
            stop = ctrl.make_stop()
            robot.moteus.handle(moteus_arbitration_id(stop), stop.data)
            command(0.40)  # the drop
            t0 = robot.t
            states = []
            for k in range(1, 1000):
                if k == 100:
                    robot.arduino.target = 3351.0
                if k in (300, 500, 700):
                    command(0.0)  # released: the tendon slack
                if k in (400, 600, 800):
                    command(0.40)  # retracted again
                robot._grid = (t0, k)
                robot.tick(t0 + k * robot.config.tick_s)
                states.append(robot._state)
        finally:
            robot.bus.shutdown()
        return robot, physics, states, batches

    robot, physics, states, batches = run(RobotConfig(k_l0=5341.0), "prepare-slack-a")
    plain, plain_physics, plain_states, _ = run(
        RobotConfig(k_l0=5341.0, leg_forecast=0), "prepare-slack-b"
    )
    kinds = [c.kind for c in physics.commands]
    assert kinds.count("release") == 3 and kinds.count("retract") == 4  # and the drop
    assert states == plain_states
    assert physics.commands == plain_physics.commands
    assert robot.leg_updates == plain.leg_updates >= 40
    # the first change (the drop, before the bellows move) foresees nothing; then a batch per
    # 12 leg updates, whatever the tendon does between them: a release changes only the
    # energy; a retract brings the stiffness of its moment (built, not foreseen; the forecast
    # stays for the leg updates to come), in real time the last leg update's (no change)
    cmds = physics.commands
    retracts = [i for i, c in enumerate(cmds) if c.kind == "retract"][1:]  # after the drop
    for r in retracts:
        assert cmds[r - 1].kind == "set_leg"  # the retract's leg, sent with it
        before = [c.k_l for c in cmds[: r - 1] if c.kind == "set_leg"]
        assert (cmds[r - 1].k_l == before[-1]) is realtime  # the last leg update's, or not
    on_grid = robot.leg_updates - 1 - (0 if realtime else len(retracts))
    assert len(batches) == math.ceil(on_grid / 13)
    assert robot.leg_forecast_hits == on_grid - len(batches)


def test_the_forecast_length_is_checked():
    with pytest.raises(ValueError, match="leg_forecast"):
        RobotConfig(leg_forecast=-1)
    with pytest.raises(ValueError, match="leg_forecast"):
        RobotConfig(leg_forecast=1001)
