"""The exact hybrid simulator: closed-form phases (:mod:`~hasta_ctrl.sim.modal`), certified guard
crossings (:mod:`~hasta_ctrl.sim.events`), the batched driver (:mod:`~hasta_ctrl.sim.simulate`),
trajectory sampling (:mod:`~hasta_ctrl.sim.trajectory`) and the independent ``solve_ivp``
reference it is checked against (:mod:`~hasta_ctrl.sim.reference`)."""

from hasta_ctrl.sim.simulate import HOP_FIELDS, STATUSES, BatchResult, SimOptions, simulate
from hasta_ctrl.sim.trajectory import trajectory

__all__ = ["simulate", "SimOptions", "BatchResult", "HOP_FIELDS", "STATUSES", "trajectory"]
