"""The plant with a parameter change at every tick (the bellows moving in the closed loop). A
change shortly after a contact end used to stop the plant ("contact end tangent to the plate",
fixed in ``hasta_ctrl/sim/robot.py``: ``Engine.end``)."""

import math

import numpy as np
import pytest

from hasta_ctrl.params import HopParams
from hasta_ctrl.sim.plant import Plant, TouchTendon


def _run(ticks: int, stiffness):
    hp = HopParams.from_values(k_l=4279, d_l=35, k_g=4420, d_g=35.2, E_in=0.97, h0=0.05)
    plant = Plant(hp, controller="external")
    tendon, touch = TouchTendon(), []
    for k in range(1, ticks + 1):
        t = k * 1e-3
        plant.advance_to(t)
        k_l = stiffness(k)
        if k_l is not None:
            plant.set_leg(k_l=k_l, E_in=0.97)
        touch.append(tendon.step(plant, t))
    return plant, np.array(touch)


def test_the_bellows_moving_every_tick_keep_the_energy_account():
    """4279 -> 5341 N/m with the bellows' 1.5 s lag, one change per tick (the old code stopped
    at t = 1.425 s, 18 ms after a contact end)."""
    k = [4279.0]

    def lag(_):
        k[0] += (5341.0 - k[0]) * (1.0 - math.exp(-1e-3 / 1.5))
        return k[0]

    plant, _ = _run(1500, lag)
    assert len(plant.hops) >= 6
    for a, b in zip(plant.hops[1:-1], plant.hops[2:], strict=False):
        v = a.values
        lhs = b.values["E_mech_start_J"] - v["E_mech_start_J"]
        rhs = (
            v["E_tendon_release_J"]
            + v["E_tendon_retract_J"]
            + v["E_parameter_change_J"]
            - v["E_impact_J"]
            - v["E_leg_damper_J"]
            - v["E_ground_damper_J"]
        )
        assert abs(lhs - rhs) < 1e-10


def test_a_negligible_change_every_tick_leaves_the_motion_as_it_was():
    plain, touch = _run(700, lambda k: None)
    wiggled, touch_w = _run(700, lambda k: 4279.0 * (1.0 + (1e-13 if k % 2 else -1e-13)))
    assert len(plain.hops) >= 3 and len(wiggled.hops) == len(plain.hops)
    np.testing.assert_array_equal(touch, touch_w)
    np.testing.assert_allclose(
        [h.apex_m for h in wiggled.hops], [h.apex_m for h in plain.hops], rtol=0, atol=1e-9
    )
    np.testing.assert_allclose(wiggled.z, plain.z, rtol=0, atol=1e-9)


def test_the_touch_tendon_releases_at_the_touch_tick_and_retracts_150_ms_later():
    hp = HopParams.from_values(k_l=4279, d_l=35, k_g=4420, d_g=35.2, E_in=0.97, h0=0.05)
    plant, tendon = Plant(hp, controller="external"), TouchTendon()
    touch, released = [False], [False]
    for k in range(1, 1201):
        plant.advance_to(k * 1e-3)
        touch.append(tendon.step(plant, k * 1e-3))
        released.append(plant.released)
    ticks = range(1, len(touch))
    rising = [k for k in ticks if touch[k] and not touch[k - 1]]
    releases = [k for k in ticks if released[k] and not released[k - 1]]
    retracts = [k for k in ticks if released[k - 1] and not released[k]]
    assert len(releases) >= 3
    assert set(releases) <= set(rising)  # at a rising touch (one in stance is a bounce)
    assert retracts == [k + 150 for k in releases][: len(retracts)]
    assert len(retracts) >= len(releases) - 1
    with pytest.raises(ValueError, match="delay_s"):
        TouchTendon(-0.1)
    with pytest.raises(ValueError, match="delay_s"):
        TouchTendon(float("nan"))
