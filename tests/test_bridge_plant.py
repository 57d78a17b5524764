"""The plant behind the simulated robot's physics seam (firmware_bridge/sim/plant_physics.py):
the drop, the tendon commands moving the robot, the bellows, ground switches between hops."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_bridge.sim.physics import Physics, PhysicsError
from firmware_bridge.sim.plant_physics import GroundSwitch, PlantPhysics
from hasta_ctrl.params import HopParams
from hasta_ctrl.sim.plant import Plant
from hasta_ctrl.sim.simulate import SimOptions

HP = HopParams.from_values(k_l=4279, d_l=35, k_g=4420, d_g=35.2, E_in=0.97, h0=0.05)


def drive(phys: PlantPhysics, t_end: float, *, t0: float = 0.003, delay: float = 0.150):
    """A controller on the 1 ms grid: hold (the drop) at ``t0``, release at the first tick in
    contact, retract ``delay`` later; returns the touch samples."""
    n0 = round(t0 * 1000)
    touch, t_rel = [], None
    for n in range(1, round(t_end * 1000) + 1):
        t = n / 1000
        phys.advance_to(t)
        st = phys.state()
        touch.append(st.contact)
        if n == n0:
            phys.retract()
        elif t_rel is None and st.contact and n > n0 and (len(touch) < 2 or not touch[-2]):
            phys.release()
            t_rel = n
        elif t_rel is not None and n == t_rel + round(delay * 1000):
            phys.retract()
            t_rel = None
    return np.array(touch)


def test_it_is_a_physics_and_hangs_until_the_first_hold():
    phys = PlantPhysics(HP)
    assert isinstance(phys, Physics)
    s0 = phys.state()
    phys.advance_to(0.001)
    phys.advance_to(0.002)
    phys.release()  # a stopped motor before the start changes nothing
    assert not phys.running and phys.state().x_b == s0.x_b and phys.state().v_b == 0.0
    assert s0.x_t == pytest.approx(0.05) and not s0.contact
    p = math.sqrt(2 * 0.97 / 4279)
    assert s0.leg_compression_m == pytest.approx(p, rel=1e-12)  # held at l - p
    phys.retract()  # the drop
    assert phys.running and phys.t_drop == 0.002
    phys.advance_to(0.012)
    assert phys.plant.t_s == 0.010  # the plant's own clock: n / 1000 since the drop
    assert phys.state().v_b == pytest.approx(-9.81 * 0.010, rel=1e-9)  # free fall


def test_the_tendon_commands_move_the_robot_exactly():
    """Released and retracted over the seam at the ticks a controller would, the robot is the
    plant driven directly at the same times (independent driver), and a later release moves it
    differently."""
    phys = PlantPhysics(HP)
    drive(phys, 0.8)
    released = [t for t, k in phys.events if k == "release"]
    retracted = [t for t, k in phys.events if k == "retract"]
    tds = [t for t, k in phys.events if k == "touchdown"]
    assert len(tds) >= 3 and len(released) >= 3
    for td, rel in zip(tds, released, strict=False):
        assert 0 < rel - td <= 0.001 + 1e-12  # released at the first tick in contact
        assert abs(rel * 1000 - round(rel * 1000)) < 1e-6
    for rel, ret in zip(released, retracted, strict=False):
        assert ret - rel == pytest.approx(0.150, abs=1e-12)
    # the same commands given to a plant directly
    ref = Plant(HP, SimOptions(physics="robot"), controller="external")
    for t, kind in sorted(
        [(t - phys.t_drop, "release") for t in released]
        + [(t - phys.t_drop, "retract") for t in retracted]
    ):
        ref.advance_to(round(t * 1000) / 1000)
        ref.release() if kind == "release" else ref.retract()
    ref.advance_to(phys.plant.t_s)
    assert np.array_equal(ref.z, phys.plant.z)
    assert [h.apex_m for h in ref.hops] == [h.apex_m for h in phys.hops]
    # a controller 20 ms slower to release changes the hops
    late = PlantPhysics(HP)
    drive(late, 0.8, delay=0.120)
    assert abs(late.hops[2].apex_m - phys.hops[2].apex_m) > 1e-4


def test_the_bellows_reach_the_plant_and_the_exact_tendon_keeps_e_in():
    phys = PlantPhysics(HP)
    phys.advance_to(0.001)
    phys.set_leg(k_l=5341.0)  # before the drop: the leg the plant starts with
    phys.retract()
    assert phys.plant.params.leg.k_l == 5341.0
    phys.advance_to(0.05)
    phys.set_leg(k_l=5000.0)  # E_in kept: p = sqrt(2 E_in / k_l)
    assert phys.plant.params.E_in == 0.97 and phys.plant.params.leg.k_l == 5000.0
    phys.set_leg(k_l=5000.0, E_in=0.9)
    assert phys.plant.params.E_in == 0.9
    with pytest.raises(PhysicsError, match="impossible"):
        phys.set_leg(k_l=-1.0)


@pytest.mark.parametrize("physics", ["robot", "paper"])
def test_a_ground_switch_comes_in_the_flight_before_its_touchdown(physics):
    sw = GroundSwitch(3, 2401.7, 71.4)
    phys = PlantPhysics(HP, physics=physics, switches=(sw,))
    drive(phys, 1.2)
    (t_sw, k_g, d_g), *_ = phys.ground_changes
    assert (k_g, d_g) == (2401.7, 71.4)
    tds = phys.touchdowns
    assert [td[1] for td in tds[:4]] == [4420.0, 4420.0, 2401.7, 2401.7]
    # between touchdown 2 and 3, after the release of hop 2 and its retraction
    assert tds[1][0] < t_sw < tds[2][0]
    kinds = [(t, k) for t, k in phys.events if tds[1][0] <= t <= t_sw]
    assert "release" in [k for _, k in kinds] and "retract" in [k for _, k in kinds]
    last_contact_end = max(t for t, k in phys.events if k == "contact_end" and t <= t_sw)
    last_retract = max(t for t, k in phys.events if k == "retract" and t <= t_sw)
    # the first tick in the air after the retraction (hasta adapt's rule, docs/closed-loop.md
    # step 5): the retraction's own tick if the toe has left, else the tick after the contact end
    first_air = max(last_contact_end, last_retract)
    assert abs(t_sw * 1000 - round(t_sw * 1000)) < 1e-6  # on the tick grid
    assert first_air <= t_sw < first_air + 0.001
    if physics == "robot":
        assert (t_sw == last_retract) == (last_retract >= last_contact_end)
    assert [h.k_g for h in phys.hops[1:4]] == [4420.0, 4420.0, 2401.7]


def test_paper_physics_keeps_its_150_ms_timer_while_the_leg_changes():
    """The paper physics' lift-off timer (robot guards) runs from the touchdown even when the
    bellows change the leg during the stance (every set_leg starts a new phase)."""
    phys = PlantPhysics(HP, physics="paper")
    phys.advance_to(0.001)
    phys.retract()
    k = 4279.0
    for n in range(5, 600, 5):
        phys.advance_to(n / 1000)
        k -= 5.0
        phys.set_leg(k_l=k)
    tds = [t for t, kind in phys.events if kind == "touchdown"]
    ends = [t for t, kind in phys.events if kind == "contact_end"]
    assert len(tds) >= 2
    for td, end in zip(tds, ends, strict=False):
        assert end - td == pytest.approx(0.150, abs=1e-12)


def test_bad_parameters_are_refused_up_front():
    with pytest.raises(ValueError, match="physics"):
        PlantPhysics(HP, physics="moon")
    with pytest.raises(ValueError, match="hop"):
        GroundSwitch(0, 4000.0, 30.0)
    with pytest.raises(ValueError, match="k_g"):
        GroundSwitch(2, -4000.0, 30.0)
    with pytest.raises(PhysicsError, match="impossible"):
        PlantPhysics(HP).set_leg(k_l=10.0)  # before the drop: p = sqrt(2 E_in / k_l) > l


class _Checked(PlantPhysics):
    """A PlantPhysics whose every state is checked against the plant's own ``z`` at once."""

    checked = 0

    def state(self):
        st = super().state()
        if self.plant is not None:
            z = self.plant.z  # the direct evaluation at the plant's time
            assert [st.x_b, st.v_b, st.x_t, st.v_t, st.r] == z.tolist(), self.plant.t_s
            assert st.leg_compression_m == self.plant.params.robot.l - (z[0] - z[2])
            type(self).checked += 1
        return st


@pytest.mark.parametrize("physics", ["robot", "paper"])
def test_the_states_evaluated_ahead_are_the_plants_own(physics):
    """``PlantPhysics.state`` evaluates the next ticks of a phase at once and keeps them while
    the phase lasts: every tick's state equals the plant's own ``z`` there, to the bit,
    through touchdowns, tendon commands, new legs (the bellows every 20 ms for a while, and a
    tick off the grid) and a ground switch."""
    _Checked.checked = 0
    phys = _Checked(HP, physics=physics, switches=(GroundSwitch(3, 2401.7, 53.3),))
    n_legs = 0
    for n in range(1, 2400):
        t = n / 1000
        phys.advance_to(t)
        st = phys.state()
        if n == 3:
            phys.retract()
        elif physics == "robot" and st.contact and not getattr(phys, "_rel", None):
            phys.release()
            phys._rel = n
        elif physics == "robot" and getattr(phys, "_rel", None) and n == phys._rel + 150:
            phys.retract()
            phys._rel = None
        if 900 <= n < 1300 and n % 20 == 0:
            phys.set_leg(k_l=4279.0 + 5 * (n - 900))
            n_legs += 1
        if n == 1500:
            phys.advance_to(t + 0.0004)  # off the grid
            phys.state()
    assert phys.ground_changes and n_legs == 20 and len(phys.hops) >= 4
    assert _Checked.checked >= 2390  # every tick after the drop
