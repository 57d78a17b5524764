"""The exact hybrid simulator: closed-form phases (:mod:`~hasta_ctrl.sim.modal`), certified guard
crossings (:mod:`~hasta_ctrl.sim.events`), the batched driver (:mod:`~hasta_ctrl.sim.simulate`;
the robot physics in :mod:`~hasta_ctrl.sim.robot`), trajectory sampling
(:mod:`~hasta_ctrl.sim.trajectory`), the single-run plant for closed-loop work
(:mod:`~hasta_ctrl.sim.plant`) and the independent ``solve_ivp`` references they are checked
against (:mod:`~hasta_ctrl.sim.reference`, :mod:`~hasta_ctrl.sim.reference_robot`)."""

from hasta_ctrl.sim.simulate import HOP_FIELDS, STATUSES, BatchResult, SimOptions, simulate
from hasta_ctrl.sim.trajectory import trajectory

__all__ = ["simulate", "SimOptions", "BatchResult", "HOP_FIELDS", "STATUSES", "trajectory"]
