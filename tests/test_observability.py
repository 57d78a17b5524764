"""The observability result documented in docs/estimator.md."""

import pytest

from hasta_ctrl.observability import observability_report


@pytest.mark.parametrize("robot_guards", [False, True])
def test_frozen_point_sees_no_ground_parameter_but_a_stance_sees_both(robot_guards):
    rep = observability_report(robot_guards=robot_guards)
    assert rep.stance_rank == 4 and rep.flight_rank == 2 and rep.ltv_rank == 6
    x_b, v_b, x_t, v_t, lk, ld = rep.stance_null_vector
    # the unobservable directions mix both ground parameters (neither is seen on its own)
    assert abs(ld) == 1.0 and abs(x_b - x_t) < 1e-9 and abs(v_b) < 1e-9 and abs(v_t) < 1e-9
    assert 1e-3 < rep.crb_k_rel < 0.05 and 1e-3 < rep.crb_d_rel < 0.1
    assert rep.crb_k_rel_state_known < rep.crb_k_rel
    assert len(rep.lines()) == 4
