"""The multiple-shooting problem against independent references.

* its continuity, switch and guard constraints vanish at the exact simulator's states
  (``hasta_ctrl.sim``, closed-form phases) and at the independent ``solve_ivp`` reference's
  (``hasta_ctrl.sim.reference``, hand-typed equations), for the model's and the robot's guards;
* its Taylor transitions agree with ``scipy.linalg.expm``;
* its Gauss-Newton covariance (Schur complement) equals the direct inverse of the KKT matrix.
"""

import numpy as np
import pytest

from hasta_ctrl.params import HopParams
from hasta_ctrl.sim.reference import reference_trajectory
from identification.hybrid import check_transitions, paper_spec, taylor_plan
from identification.segment import Segmentation, trial_from_frame
from identification.shooting import ParamEntry, Problem, TrialSetup, Values
from identification.synthetic import synthetic_trial

PARAMS = {"k_l": 4279.0, "d_l": 30.0, "k_g": 4420.0, "d_g": 35.2, "E_in": 1.5}
TRUE = np.array([PARAMS["d_l"], PARAMS["k_g"], PARAMS["d_g"]])


def _exact_problem(robot_guards=False, n_hops=4, seed=3):
    hp = HopParams.from_values(**PARAMS)
    tr = synthetic_trial(
        hp, n_hops=n_hops, noise_m=0.0, jitter_s=0.0, seed=seed, robot_guards=robot_guards
    )
    td = trial_from_frame(tr.frame)
    t_sw = np.array([s["t_s"] for s in tr.truth["switches"]])
    mids = np.array([int(np.argmin(np.abs(td.t - x))) for x in t_sw])
    first = np.concatenate([[0], mids + 1])
    last = np.concatenate([mids - 1, [td.n - 1]])
    m0 = tr.truth["first_mode"]
    other = {"flight": "stance", "stance": "flight"}
    modes = tuple(m0 if i % 2 == 0 else other[m0] for i in range(len(t_sw) + 1))
    seg = Segmentation(modes, first, last, t_sw, {}, 0.0)
    entries = [
        ParamEntry("d_l", "leg", 30.0, 0.0, 90.0),
        ParamEntry("k_g", "g", 4420.0, 1000.0, 13000.0),
        ParamEntry("d_g", "g", 35.2, 8.0, 105.0),
    ]
    fixed = {"m_b": 2.5, "m_t": 0.3, "l": 0.0975, "g": 9.81, "k_l": 4279.0, "E_in": 1.5}
    st = TrialSetup(
        td,
        seg,
        fixed,
        {"d_l": 0, "k_g": 1, "d_g": 2},
        dict.fromkeys(("body", "toe", "ground"), 1e-3),
    )
    off = np.array([tr.truth["offsets_m"][k] for k in ("body", "toe", "ground")])
    spec = paper_spec(robot_guards)
    prob = Problem([st], entries, spec, offset0=[off])
    values = Values(
        TRUE, [off], [np.zeros(2)], [float(tr.plate[0])], [tr.states], [tr.switch_states], [t_sw]
    )
    return hp, tr, prob, values


@pytest.mark.parametrize("robot_guards", [False, True])
def test_constraints_vanish_at_the_simulators_states(robot_guards):
    _, tr, prob, values = _exact_problem(robot_guards)
    w = prob.pack(values)
    g = prob.constraint_values(w)
    for kind in ("continuity", "guard"):
        sel = prob.row_kind == kind
        assert sel.sum() > 0
        # scaled units: 1 = 1 cm or 0.1 m/s; 1e-9 is 1e-11 m
        assert np.abs(g[sel]).max() < 1e-9, kind
    direction = prob.row_kind == "direction"
    if direction.any():
        assert g[direction].min() > 0  # every guard crossed in its direction
    # the measurement model reproduces the noise-free markers
    assert np.abs(prob.residual_values(w)[: prob.n_res]).max() * 1e-3 < 1e-12


def test_constraints_vanish_at_the_independent_references_states():
    hp, tr, prob, values = _exact_problem()
    start = tr.truth["start_in_simulation_s"]
    t_frames = start + tr.frame.index.to_numpy()
    # every phase of the reference needs an output time: a coarse grid before the record
    t_eval = np.union1d(np.arange(0.0, start, 1e-3), t_frames)
    ref = reference_trajectory(hp, t_frames[-1] + 1e-6, t_eval=t_eval)
    keep = np.isin(ref["t"], t_frames)
    states = np.column_stack([ref[k][keep] for k in ("x_b", "v_b", "x_t", "v_t")])
    assert states.shape == values.states[0].shape
    assert np.abs(states - values.states[0]).max() < 1e-8  # the two simulators agree
    values.states[0] = states  # the switch states stay the exact simulator's
    g = prob.constraint_values(prob.pack(values))
    cont = g[prob.row_kind == "continuity"]
    # within phases the reference (rtol 1e-12) and the problem's transitions agree to ~1e-10 m
    assert np.median(np.abs(cont)) < 1e-7
    assert np.abs(cont).max() < 1e-5


def test_taylor_transitions_match_expm():
    hp = HopParams.from_values(**PARAMS)
    from hasta_ctrl.model import theta_from_params

    theta = theta_from_params(hp)
    corners = np.tile(theta, (2, 1))
    corners[1, 5:8] *= 3.0
    plan = taylor_plan(corners, 1 / 240)
    assert check_transitions(theta, plan) < 1e-12
    assert check_transitions(corners[1], plan) < 1e-9


def test_schur_covariance_equals_the_kkt_inverse():
    import scipy.sparse as sp

    from identification.intervals import gn_covariance
    from identification.shooting import NLPSolver

    _, _, prob, values = _exact_problem(n_hops=3)
    solver = NLPSolver(prob, {})
    w = prob.pack(values)
    cov = gn_covariance(solver, w)
    r, J, G = solver.jacobians(w)
    G = G[prob.lbg == prob.ubg]
    K = sp.bmat([[J.T @ J, G.T], [G, None]]).toarray()
    idx = np.arange(prob.n_w)[prob.p_slice]
    direct = np.linalg.inv(K)[np.ix_(idx, idx)] * np.outer(prob.p_scale, prob.p_scale)
    assert np.allclose(cov.cov / cov.s2, direct, rtol=1e-6, atol=0)
