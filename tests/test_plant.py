"""The single-run plant (hasta_ctrl.sim.plant) against simulate() and the solve_ivp reference."""

import math

import numpy as np
import pytest

from hasta_ctrl.params import HopParams, ParameterError
from hasta_ctrl.sim.plant import Plant, PlantError, TouchTendon
from hasta_ctrl.sim.reference_robot import reference_robot_run
from hasta_ctrl.sim.robot import ROBOT_HOP_FIELDS
from hasta_ctrl.sim.simulate import HOP_FIELDS, SimOptions, simulate

#: The paper's hardware example (Fig. 3): k_l 4279, k_g 4420, d_g 35.2, E_in 0.97.
HARDWARE = dict(k_l=4279.0, d_l=35.0, k_g=4420.0, d_g=35.2, E_in=0.97)
#: A stiff leg on hard, heavily damped ground: the tendon retracts while the toe is still on the
#: plate, the toe leaves it and lands again in every hop (a bounce; found by a random search).
BOUNCY = dict(k_l=5378.3, d_l=38.25, k_g=5079.3, d_g=69.2, E_in=1.0, h0=0.02)


def _params(**kw):
    return HopParams.from_values(**kw)


def _same_records(plant_hops, result, fields, atol=0.0):
    assert len(plant_hops) >= 2
    for rec in plant_hops:
        k = rec.index
        if k >= result.hop["apex_m"].shape[1]:
            break
        for name in fields:
            a, b = rec.values[name], result.hop[name][0, k]
            if math.isnan(a) and math.isnan(b):
                continue
            assert abs(a - b) <= atol, (k, name, a, b)


@pytest.mark.parametrize(
    "physics, plate_mass",
    [("robot", 0.0), ("robot", 0.4), ("paper", 0.0)],
)
def test_builtin_controller_reproduces_simulate(physics, plate_mass):
    hp = _params(**HARDWARE)
    opts = SimOptions(physics=physics, plate_mass_kg=plate_mass, fixed_hops=12)
    result = simulate(hp, opts)
    plant = Plant(hp, opts)
    # stepped in uneven pieces, with samples: the steps do not change the numbers
    t = 0.0
    for dt in np.r_[np.full(700, 1e-3), np.full(80, 0.037)]:
        t += dt
        plant.advance_to(t, sample_times=[t])
    fields = ROBOT_HOP_FIELDS if physics == "robot" else HOP_FIELDS
    assert len(plant.hops) >= 13
    _same_records(plant.hops, result, fields, atol=1e-12)
    assert plant.hops[3].apex_m == result.hop["apex_m"][0, 3]  # same code: the same numbers


def test_plant_on_random_runs_matches_simulate_hop_for_hop():
    rng = np.random.default_rng(4)
    for _ in range(4):
        hp = _params(
            k_l=rng.uniform(2500, 6000),
            d_l=rng.uniform(5, 45),
            k_g=rng.uniform(2000, 6000),
            d_g=rng.uniform(3, 80),
            E_in=rng.uniform(0.7, 2.2),
            h0=rng.uniform(0.01, 0.1),
        )
        m_p = float(rng.choice([0.0, 0.3]))
        opts = SimOptions(physics="robot", plate_mass_kg=m_p, fixed_hops=8)
        result = simulate(hp, opts)
        plant = Plant(hp, opts)
        plant.advance_to(result.hop["t_touchdown_s"][0, 8])
        _same_records(plant.hops, result, ROBOT_HOP_FIELDS, atol=1e-12)


def test_events_and_samples_against_the_reference():
    """Contact starts and ends, retractions, apexes and 1 kHz samples against solve_ivp with
    hand-typed equations (bounces included)."""
    hp = _params(**BOUNCY)
    times = np.arange(1, 1801) / 1000.0
    ref = reference_robot_run(hp, fixed_hops=5, sample_times=times, max_step=2e-4)
    plant = Plant(hp)
    step = plant.advance_to(1.8, sample_times=times)
    kinds = [e.kind for e in step.events]
    assert kinds.count("contact_start") >= 1, "the case should bounce"
    starts = [e.t_s for e in step.events if e.kind in ("touchdown", "contact_start")]
    ends = [e.t_s for e in step.events if e.kind == "contact_end"]
    retracts = [e.t_s for e in step.events if e.kind == "retract"]
    n = min(len(starts), len(ref.contact_starts_s))
    assert n >= 6
    np.testing.assert_allclose(starts[:n], ref.contact_starts_s[:n], rtol=0, atol=1e-9)
    m = min(len(ends), len(ref.contact_ends_s))
    np.testing.assert_allclose(ends[:m], ref.contact_ends_s[:m], rtol=0, atol=1e-9)
    m = min(len(retracts), len(ref.retract_times_s))
    np.testing.assert_allclose(retracts[:m], ref.retract_times_s[:m], rtol=0, atol=1e-9)
    apexes = [h.apex_m for h in plant.hops if h.index >= 1]
    k = min(len(apexes), len(ref.apexes_m))
    np.testing.assert_allclose(apexes[:k], ref.apexes_m[:k], rtol=0, atol=1e-9)
    rs = ref.samples
    k = len(rs["t"])
    assert k > 1000
    np.testing.assert_array_equal(step.samples.contact[:k], rs["contact"])
    for col in (0, 2, 4):  # positions (and the plate)
        np.testing.assert_allclose(step.samples.z[:k, col], rs["z"][:, col], rtol=0, atol=1e-9)
    for col in (1, 3):
        np.testing.assert_allclose(step.samples.z[:k, col], rs["z"][:, col], rtol=0, atol=1e-7)


def test_external_controller_mirroring_the_builtin_one():
    """Release at each sensed touchdown, retract 150 ms later: the built-in controller's hops."""
    hp = _params(**HARDWARE)
    builtin = Plant(hp)
    builtin.advance_to(3.0)
    ext = Plant(hp, controller="external")
    due = None
    while ext.t_s < 3.0:
        step = ext.advance_to(min(3.0, due) if due is not None else 3.0, until="touchdown")
        if step.events and step.events[-1].kind == "touchdown":
            assert not ext.released and ext.contact
            ext.release()
            due = ext.t_s + 0.150
        elif due is not None and ext.t_s == due:
            ext.retract()
            due = None
    assert len(ext.hops) == len(builtin.hops) >= 10
    for a, b in zip(builtin.hops, ext.hops, strict=True):
        for name in ROBOT_HOP_FIELDS:
            x, y = a.values[name], b.values[name]
            assert (math.isnan(x) and math.isnan(y)) or abs(x - y) < 1e-12, name


def test_external_controller_that_never_releases_rests_on_the_plate():
    plant = Plant(_params(**HARDWARE), controller="external")
    step = plant.advance_to(4.0)
    assert [e.kind for e in step.events][:1] == ["touchdown"]
    assert plant.contact and not plant.released
    # at rest on the plate: leg at l - p under the body's weight, toe on the deflected plate
    z = plant.z
    assert abs(z[1]) < 1e-6 and abs(z[3]) < 1e-6
    assert z[4] == z[2] < 0
    assert plant.hops[0].index == 0  # the release interval was recorded at the touchdown
    with pytest.raises(ValueError, match="external"):
        Plant(_params(**HARDWARE)).release()


def test_set_leg_and_set_ground_converge_to_the_new_steady_state():
    hp = _params(**HARDWARE)
    plant = Plant(hp)
    plant.advance_to(2.0)
    plant.set_leg(k_l=5341.0)
    plant.set_ground(k_g=3410.8, d_g=17.1)
    assert plant.params.precompression_m == pytest.approx(math.sqrt(2 * 0.97 / 5341.0))
    plant.advance_to(16.0)
    new = _params(**{**HARDWARE, "k_l": 5341.0, "k_g": 3410.8, "d_g": 17.1})
    steady = simulate(new, SimOptions(physics="robot"))
    assert steady.status[0] == "ok"
    last = [h.apex_m for h in plant.hops[-10:]]
    assert np.ptp(last) < 1e-9
    assert abs(np.mean(last) - steady.apex_m[0]) < 1e-9
    # the energy account, with the jump the changes caused, closes hop by hop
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


def test_paper_physics_plant_and_its_limits():
    hp = _params(**HARDWARE)
    plant = Plant(hp, physics="paper")
    step = plant.advance_to(1.0, sample_times=np.linspace(0.01, 1.0, 100))
    assert {e.kind for e in step.events} == {"touchdown", "release", "contact_end", "retract"}
    # flight: plate at 0; stance: the ground surface follows the toe
    s = step.samples
    assert (s.z[~s.contact, 4] == 0).all() and (s.z[s.contact, 4] == s.z[s.contact, 2]).all()
    with pytest.raises(ValueError, match="external controller needs the robot physics"):
        Plant(hp, physics="paper", controller="external")
    failing = Plant(_params(k_l=5000.0, d_l=35.0, k_g=2400.0, d_g=75.0, E_in=1.0), physics="paper")
    with pytest.raises(PlantError, match="no_liftoff"):
        failing.advance_to(5.0)


def test_bad_input_is_refused_clearly():
    plant = Plant(_params(**HARDWARE))
    plant.advance_to(0.5)
    with pytest.raises(ValueError, match="before the plant's time"):
        plant.advance_to(0.4)
    with pytest.raises(ValueError, match=r"sample_times must lie in \(t, t_end\]"):
        plant.advance_to(0.6, sample_times=[0.5])
    with pytest.raises(ValueError, match="increasing"):
        plant.advance_to(0.6, sample_times=[0.58, 0.55])
    with pytest.raises(ValueError, match="unknown event kind"):
        plant.advance_to(0.6, until="lift-off")
    with pytest.raises(ValueError, match="t_end must be finite"):
        plant.advance_to(float("nan"))
    with pytest.raises(ParameterError, match="k_l must be positive"):
        plant.set_leg(k_l=-1.0)
    with pytest.raises(ParameterError, match="pre-compression"):
        plant.set_leg(E_in=100.0)
    assert plant.params.leg.k_l == 4279.0 and plant.t_s == 0.5
    with pytest.raises(ValueError, match="disagrees"):
        Plant(_params(**HARDWARE), SimOptions(physics="paper"), physics="robot")
    with pytest.raises(ValueError, match="controller must be"):
        Plant(_params(**HARDWARE), controller="pi")


def test_sample_views_match_the_sensor_log_names():
    plant = Plant(_params(**HARDWARE))
    step = plant.advance_to(0.5, sample_times=np.arange(1, 501) / 1000)
    s = step.samples
    assert len(s) == 500
    np.testing.assert_array_equal(s.touch, s.contact.astype(np.int8))
    np.testing.assert_allclose(s.leg_compression_m, 0.0975 - (s.z[:, 0] - s.z[:, 2]))
    assert s.touch.sum() > 50 and (s.touch == 0).sum() > 50
    # leg compression during the release drop is the pre-compression p
    assert s.leg_compression_m[0] == pytest.approx(plant.params.precompression_m, abs=1e-12)


def test_trajectory_with_the_robot_physics_samples_the_plant():
    from hasta_ctrl.sim.trajectory import trajectory

    hp = _params(**HARDWARE)
    tr = trajectory([hp], n_hops=3, rate_hz=240.0, options=SimOptions(physics="robot"))
    assert list(tr.columns) == [
        "run",
        "t",
        "x_b",
        "v_b",
        "x_t",
        "v_t",
        "r",
        "mode",
        "contact",
        "hop",
    ]
    assert sorted(set(tr["hop"])) == [0, 1, 2, 3]
    np.testing.assert_allclose(np.diff(tr["t"]), 1 / 240.0)
    free = tr["contact"] == 0
    assert (tr.loc[free, "x_t"] >= tr.loc[free, "r"]).all()
    assert (tr.loc[~free, "x_t"] == tr.loc[~free, "r"]).all()
    plant = Plant(hp)
    step = plant.advance_to(float(tr["t"].iloc[-1]), sample_times=tr["t"].to_numpy())
    np.testing.assert_array_equal(step.samples.z[:, 0], tr["x_b"])
    # the sampled maximum of each hop is below its exact apex, and close at 240 Hz
    apex = {h.index: h.apex_m for h in plant.hops}
    for k, sub in tr.groupby("hop"):
        if k in apex:
            assert sub["x_b"].max() - 0.0975 <= apex[k] + 1e-15
            assert sub["x_b"].max() - 0.0975 > apex[k] - 1e-3


@pytest.mark.parametrize("physics", ["robot", "paper"])
def test_one_time_state_equals_the_array_evaluation_to_the_bit(physics):
    """``Plant.z`` (``_evaluate_one``, the simulated robot's per-tick state) against
    ``_evaluate`` of an array of one time, over every phase of a run: the same bits."""
    from hasta_ctrl.sim.plant import _evaluate, _evaluate_one

    options = SimOptions(physics=physics, robot_guards=physics == "paper")
    controller = "external" if physics == "robot" else "builtin"
    plant = Plant(_params(**HARDWARE), options, controller=controller)
    tendon = TouchTendon() if physics == "robot" else None
    rng = np.random.default_rng(3)
    checked = 0
    for k in range(1, 1500):
        plant.advance_to(k * 1e-3)
        if tendon is not None:
            tendon.step(plant, k * 1e-3)
        core = plant._core
        if physics == "paper":
            core._plan()
            phase, t0 = core.phase, core.t0
        else:
            phase, t0 = core._ensure_plan().phase, float(core.eng.t0[0])
        for t in (core.t, core.t + float(rng.uniform(0.0, 3e-3))):
            a = _evaluate(phase, t0, np.array([t]))[0]
            b = _evaluate_one(phase, t0, t)
            assert a.tobytes() == b.tobytes(), (k, t)
            checked += 1
        assert plant.z.tobytes() == plant._core.state_at(plant._core.t)[:5].tobytes()
    assert len(plant.hops) >= 4 and checked == 2998


@pytest.mark.parametrize("physics", ["robot", "paper"])
def test_a_step_without_samples_is_the_step_with_an_empty_sample_list(physics):
    """``advance_to`` without ``sample_times`` (before ``quiet_until_s`` it only moves the
    time) and with ``[]`` (the cores' whole advance): the same events, hops and times, and
    empty samples of the right shapes; never an event before ``quiet_until_s``."""
    options = SimOptions(physics=physics)
    controller = "external" if physics == "robot" else "builtin"
    a = Plant(_params(**HARDWARE), options, controller=controller)
    b = Plant(_params(**HARDWARE), options, controller=controller)
    tendons = (TouchTendon(), TouchTendon()) if physics == "robot" else None
    quiet_steps = 0
    for k in range(1, 1500):
        quiet = a.quiet_until_s
        sa = a.advance_to(k * 1e-3, until=("contact_end",))
        sb = b.advance_to(k * 1e-3, [], until=["contact_end"])
        assert (sa.t_start_s, sa.t_end_s) == (sb.t_start_s, sb.t_end_s)
        assert [repr((h, dict(h.values))) for h in sa.hops] == [  # NaN fields alike
            repr((h, dict(h.values))) for h in sb.hops
        ]
        assert [(e.kind, e.t_s) for e in sa.events] == [(e.kind, e.t_s) for e in sb.events]
        assert a.z.tobytes() == b.z.tobytes()
        if k * 1e-3 < quiet:
            assert not sa.events
            quiet_steps += 1
        assert sa.samples.z.shape == sb.samples.z.shape == (0, 5)
        assert sa.samples.v_r.shape == sa.samples.contact.shape == (0,)
        assert len(sa.samples) == 0 and sa.samples.l == sb.samples.l
        if tendons is not None:
            tendons[0].step(a, sa.t_end_s)
            tendons[1].step(b, sb.t_end_s)
    assert len(a.hops) == len(b.hops) >= 3 and quiet_steps > 1000
    with pytest.raises(ValueError, match="unknown event kind"):
        a.advance_to(a.t_s + 1e-3, until="landing")


@pytest.mark.parametrize("physics", ["robot", "paper"])
def test_states_ahead_are_the_states_the_plant_then_has(physics):
    """``states_at`` (the phase in progress, evaluated ahead without advancing) gives, to the
    bit, the ``z`` the plant has at each of those times while ``phase_token`` stays; a
    command or a new leg changes the token; times outside ``[t_s, quiet_until_s)`` are
    refused."""
    options = SimOptions(physics=physics, robot_guards=physics == "paper")
    controller = "external" if physics == "robot" else "builtin"
    plant = Plant(_params(**HARDWARE), options, controller=controller)
    tendon = TouchTendon() if physics == "robot" else None
    ahead: dict[float, tuple] = {}  # time -> (token, predicted state bytes)
    checked = 0
    for k in range(1, 2000):
        t = k * 1e-3
        plant.advance_to(t)
        token = plant.phase_token
        if t in ahead and ahead[t][0] is token:
            assert plant.z.tobytes() == ahead[t][1], t
            checked += 1
        times = [j * 1e-3 for j in range(k, k + 8) if j * 1e-3 < plant.quiet_until_s]
        if times:
            for tt, z in zip(times, plant.states_at(times), strict=True):
                ahead[tt] = (token, z.tobytes())
        if tendon is not None:
            tendon.step(plant, t)
        if k == 700:
            before = plant.phase_token
            plant.set_leg(k_l=5000.0)
            assert plant.phase_token is not before
    assert checked > 1000
    with pytest.raises(ValueError, match="quiet_until_s"):
        plant.states_at([plant.t_s - 1e-3])
    with pytest.raises(ValueError, match="quiet_until_s"):
        plant.states_at([plant.quiet_until_s])
