"""The seams where the ground estimator and the stiffness selector plug into the controller.

The controller decodes every Pico frame into a :class:`SensorSample` and hands each one, in bus
order, to every :class:`SampleSink` it was given (the sensor log is one; the ground estimator is
another). At the end of each stance (the touch sensor falls) it asks the estimator, if any, for
its :class:`GroundEstimate` of that stance, and gives the estimate to the selector, if any, whose
answer is the stiffness setpoint sent to the Arduino. A :class:`SensorSample` depends on its
frame and on the frames before it in the log only (``t`` is the Pico's own clock, ``k_l`` the
stiffness the last Arduino status reported), so decoding a log gives the same samples in the
same order as the run did: the basis of replaying a run offline.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

__all__ = ["GroundEstimate", "GroundEstimator", "SampleSink", "SensorSample", "StiffnessSelector"]


@dataclass(frozen=True)
class SensorSample:
    """One Pico sample, in the names of the sensor log (docs/firmware-bridge.md): ``t`` [s] on the
    Pico's clock (``counter / 1000``), ``touch`` (0/1), ``leg_compression_m`` [m], the raw
    ``touch_v`` [V] and bellows pressures [kPa], and ``k_l`` [N/m], the leg stiffness of the
    last Arduino status before this sample (NaN before the first)."""

    t: float
    counter: int
    touch: int
    leg_compression_m: float
    touch_v: float
    pressure_1_kpa: float
    pressure_2_kpa: float
    pressure_3_kpa: float
    k_l: float = math.nan


@dataclass(frozen=True)
class GroundEstimate:
    """The estimator's summary of one stance: ground stiffness ``k_g`` [N/m] and damping
    ``d_g`` [N s/m] with their standard deviations, available at ``t_s`` (the stance's end)."""

    hop: int
    t_s: float
    k_g: float
    d_g: float
    k_g_sd: float
    d_g_sd: float


@runtime_checkable
class SampleSink(Protocol):
    """Takes every decoded sample, in order."""

    def update(self, sample: SensorSample) -> None: ...


@runtime_checkable
class GroundEstimator(SampleSink, Protocol):
    """A streaming ground estimator: :meth:`update` per sample; after each stance the
    controller calls :meth:`stance_summary` once (None: no estimate from this stance)."""

    def stance_summary(self) -> GroundEstimate | None: ...


@runtime_checkable
class StiffnessSelector(Protocol):
    """A stateful selector: after each stance, the leg stiffness [N/m] to use next, given the
    estimate and the stiffness now commanded (it keeps its own dwell and hysteresis)."""

    def choose(self, estimate: GroundEstimate, *, k_l_current: float) -> float: ...
