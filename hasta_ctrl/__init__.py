"""hasta-ctrl: model, simulation and identification of the HASTA tunable-stiffness hopper."""

from hasta_ctrl.params import (
    GroundParams,
    HopParams,
    LegParams,
    ParameterError,
    RobotParams,
)

__all__ = ["GroundParams", "HopParams", "LegParams", "ParameterError", "RobotParams"]
__version__ = "0.1.0"
