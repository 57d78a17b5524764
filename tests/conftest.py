"""Shared reference problems for the simulator tests, and small helpers shared by tests."""

import numpy as np
import pytest

from hasta_ctrl.params import HopParams

#: model.md's number to check against (independent solve_ivp reference, DOP853, rtol 1e-10).
MODEL_MD_CASE = {"k_l": 4300.0, "d_l": 35.0, "k_g": 4400.0, "d_g": 35.0, "E_in": 1.5, "h0": 0.05}
MODEL_MD_APEX_MM = 11.6149
#: A stiff leg on soft, heavily damped ground: never lifts off (found with the reference).
NO_LIFTOFF_CASE = {"k_l": 5000.0, "d_l": 35.0, "k_g": 2400.0, "d_g": 75.0, "E_in": 1.0}


def random_params(seed: int, n: int) -> list[HopParams]:
    """Random but physical runs around the paper's ranges (some fail, most hop)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        out.append(
            HopParams.from_values(
                k_l=rng.uniform(2500, 6000),
                d_l=rng.uniform(5, 45),
                k_g=rng.uniform(2000, 6000),
                d_g=rng.uniform(5, 80),
                E_in=rng.uniform(0.8, 2.4),
                h0=rng.uniform(0.01, 0.1),
                m_b=rng.uniform(2.0, 3.0),
                m_t=rng.uniform(0.2, 0.4),
            )
        )
    return out


@pytest.fixture
def strict_numpy():
    old = np.seterr(all="raise")
    yield
    np.seterr(**old)


def moteus_arbitration_id(cmd) -> int:
    """The arbitration id moteus' transport puts on a command (its documented layout)."""
    return (
        cmd.destination
        | (0x8000 if cmd.reply_required else 0)
        | (cmd.source << 8)
        | (cmd.can_prefix << 16)
    )
