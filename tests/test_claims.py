"""The six claims on small synthetic sweep tables whose answer is known by construction."""

import itertools

import numpy as np
import pandas as pd
import pytest

from hasta_ctrl.study.claims import (
    CLAIM_TEXTS,
    Claim,
    claim1_leg_vs_ground,
    claim2_ground_trend,
    claim3_margins,
    claim4_leg_damping,
    claim5_energy_region,
    claim6_limit_cycle,
    evaluate_claims,
)
from hasta_ctrl.study.sweep import SWEEP_COLUMNS, best_leg_table

LEGS = (3000.0, 5000.0)
D_L = (30.0, 40.0)
E_IN = (1.0, 2.0)
K_G = (2000.0, 3000.0, 4000.0, 5000.0)  # median 3500
D_G = (10.0, 20.0, 30.0, 40.0)  # median 25


def hardness(k_g, d_g):
    """> 0 on hard, lightly damped ground, < 0 on soft, damped ground."""
    return (k_g - 3500.0) / 1000.0 - (d_g - 25.0) / 10.0


def make_frame(apex, ok=lambda *a: True):
    rows = []
    for k_l, d_l, E, k_g, d_g in itertools.product(LEGS, D_L, E_IN, K_G, D_G):
        good = ok(k_l, d_l, E, k_g, d_g)
        rows.append(
            {
                "k_l": k_l,
                "d_l": d_l,
                "E_in": E,
                "k_g": k_g,
                "d_g": d_g,
                "apex_m": apex(k_l, d_l, E, k_g, d_g) if good else np.nan,
                "apex_std_m": 0.0 if good else np.nan,
                "hops": 30,
                "status": "ok" if good else "no_liftoff",
            }
        )
    frame = pd.DataFrame(rows)
    assert tuple(frame.columns[:9]) == SWEEP_COLUMNS
    return frame, best_leg_table(frame)


def physical_apex(k_l, d_l, E, k_g, d_g):
    """Rises with k_g, falls with d_g and d_l; the stiff leg wins on hard ground by a lot, the
    soft leg on soft ground by a little; leg damping favours the stiff leg."""
    base = 0.02 + 2e-6 * k_g - 2e-4 * d_g - 4e-4 * d_l + 5e-3 * E
    h = hardness(k_g, d_g) + (d_l - 35.0) / 10.0
    sign = (k_l - 4000.0) / 1000.0  # -1 soft, +1 stiff
    return base + sign * h * (1.5e-3 if h > 0 else 0.5e-3)


def physical_ok(k_l, d_l, E, k_g, d_g):
    """Soft, damped ground fails; the stiff leg fails more; more energy helps there."""
    h = hardness(k_g, d_g)
    limit = -3.0 + (1.0 if k_l > 4000 else 0.0) - (1.5 if E > 1.5 else 0.0)
    return h > limit


@pytest.fixture(scope="module")
def physical():
    return make_frame(physical_apex, physical_ok)


def test_every_claim_holds_on_a_frame_built_to_satisfy_them(physical):
    frame, best = physical
    portrait = pd.DataFrame(
        {
            "h0": [0.01, 0.03, 0.05],
            "apex_m": [0.0116, 0.0116, 0.0116],
            "status": ["ok"] * 3,
            "hops": [30, 31, 29],
            "last_flight_duration_s": [0.2] * 3,
            "last_stance_duration_s": [0.1] * 3,
        }
    )
    claims = evaluate_claims(frame, best, portrait)
    assert [c.number for c in claims] == [1, 2, 3, 4, 5, 6]
    for c in claims:
        assert isinstance(c, Claim)
        assert c.text == CLAIM_TEXTS[c.number]
        assert c.holds, (c.number, c.evidence)
        assert c.figure.startswith("figures/") and c.figure.endswith(".png")
        assert c.verdict == "holds"


def test_claim1_fails_when_the_soft_leg_wins_on_hard_ground(physical):
    frame, best = make_frame(
        lambda k_l, d_l, E, k_g, d_g: 0.02 - 1e-3 * hardness(k_g, d_g) * (k_l - 4000) / 1000,
        physical_ok,
    )
    c = claim1_leg_vs_ground(frame, best)
    assert not c.holds
    assert "hard, lightly damped quadrant" in c.evidence


def test_claim1_fails_when_the_soft_leg_fails_more(physical):
    def ok(k_l, d_l, E, k_g, d_g):
        return physical_ok(8000.0 - k_l, d_l, E, k_g, d_g)  # the soft leg now fails more

    frame, best = make_frame(physical_apex, ok)
    c = claim1_leg_vs_ground(frame, best)
    assert not c.holds
    assert "does not grow strictly with k_l" in c.evidence


def test_claim2_counts_the_pairs_and_fails_when_damping_raises_hops():
    frame, best = make_frame(lambda k_l, d_l, E, k_g, d_g: 0.01 + 1e-6 * k_g + 1e-4 * d_g)
    c = claim2_ground_trend(frame, best)
    assert not c.holds
    # each leg: 2 d_l x 2 E x 4 d_g x 3 k_g steps = 48 pairs along each axis
    assert "in 100.0 % of 48 pairs, falls with d_g in 0.0 % of 48 pairs" in c.evidence


def test_claim3_fails_when_the_soft_legs_margin_is_the_larger_one():
    def apex(k_l, d_l, E, k_g, d_g):
        h = hardness(k_g, d_g)
        return 0.02 + (k_l - 4000) / 1000 * h * (1e-3 if h > 0 else 3e-3)

    frame, best = make_frame(apex)
    c = claim3_margins(frame, best)
    assert not c.holds
    assert "median margin" in c.evidence


def test_claim4_fails_when_leg_damping_raises_the_hops():
    frame, best = make_frame(
        lambda k_l, d_l, E, k_g, d_g: 0.02 + 1e-4 * d_l + 1e-3 * hardness(k_g, d_g) * k_l / 1000
    )
    c = claim4_leg_damping(frame, best)
    assert not c.holds
    assert "common-ok runs" in c.evidence


def test_claim5_fails_when_energy_opens_hard_light_ground_only():
    def ok(k_l, d_l, E, k_g, d_g):
        if E > 1.5:
            return True
        return not (k_g > 3500 and d_g < 25)  # low energy fails on hard, lightly damped ground

    frame, best = make_frame(physical_apex, ok)
    c = claim5_energy_region(frame, best)
    assert not c.holds
    assert "0.0 % of them lie in the soft, damped quadrant" in c.evidence


def test_claim5_fails_when_the_region_does_not_grow():
    frame, best = make_frame(physical_apex, lambda k_l, d_l, E, k_g, d_g: hardness(k_g, d_g) > -2)
    c = claim5_energy_region(frame, best)
    assert not c.holds
    assert "does not grow strictly" in c.evidence


@pytest.mark.parametrize(
    "apex, status, stance, why",
    [
        ([0.0116, 0.0116, 0.0126], ["ok"] * 3, [0.1] * 3, "apex spread"),
        ([0.0116, 0.0116, np.nan], ["ok", "ok", "not_converged"], [0.1] * 3, "status"),
        ([0.0116] * 3, ["ok"] * 3, [0.1, 0.1, 0.2], "final cycle"),
    ],
)
def test_claim6_fails_without_a_common_limit_cycle(apex, status, stance, why):
    portrait = pd.DataFrame(
        {
            "h0": [0.01, 0.03, 0.05],
            "apex_m": apex,
            "status": status,
            "hops": [30, 31, 29],
            "last_flight_duration_s": [0.2] * 3,
            "last_stance_duration_s": stance,
        }
    )
    c = claim6_limit_cycle(portrait)
    assert not c.holds, why
    assert c.figure == "figures/phase_portrait.png"


def test_claim6_on_the_real_phase_portrait():
    from hasta_ctrl.study.claims import phase_portrait_runs

    steady, traj = phase_portrait_runs(n_hops=5, rate_hz=500.0)
    assert len(steady) == 6 and set(traj["run"]) == set(range(6))
    c = claim6_limit_cycle(steady)
    assert c.holds, c.evidence
    assert "11.6149 mm" in c.evidence
