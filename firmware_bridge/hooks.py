"""The seams where the ground estimator and the stiffness selector plug into the controller.

The controller decodes every Pico frame into a :class:`SensorSample` and hands each one, in bus
order, to every :class:`SampleSink` it was given (the sensor log is one; the ground estimator is
another). The estimator's :meth:`GroundEstimator.update` returns a :class:`GroundEstimate` when
the sample it was given ended a stance (the estimator decides when: with the robot's schedule,
the first sample after the tendon's retraction), else None; an estimator that works beside the
loop (in a thread) returns None and hands its summaries out through ``poll()``, which the
controller calls once per period. Each usable estimate (``status == "ok"``) goes at once to the
selector, if any, whose answer is the stiffness setpoint sent to the Arduino (not while the
safe state holds the bellows). A :class:`SensorSample` depends on its frame and on the frames
before it in the log only (``t`` is the Pico's own clock, ``k_l`` the stiffness the last Arduino
status reported), so decoding a log gives the same samples in the same order as the run did:
the basis of replaying a run offline (``firmware_bridge.replay``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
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
    ``d_g`` [N s/m] with their standard deviations, available at ``t_s`` (the Pico time of the
    sample that ended the stance). ``t_touch_s``: the Pico time of the touch sample that began
    it (the controller's hop); ``log_mean``, ``log_cov``: the Gaussian posterior of
    ``(log k_g, log d_g)`` (what a selector needs); ``status``: ``ok`` or why the stance gave
    no estimate (then the values are the belief before it); ``detail``: the estimator's own
    record (e.g. a ``hasta_ctrl.estimator.StanceEstimate``)."""

    hop: int
    t_s: float
    k_g: float
    d_g: float
    k_g_sd: float
    d_g_sd: float
    t_touch_s: float = math.nan
    log_mean: tuple = (math.nan, math.nan)
    log_cov: tuple = ((math.nan, math.nan), (math.nan, math.nan))
    status: str = "ok"
    detail: object = field(default=None, compare=False, repr=False)

    def row(self, k_l_chosen: float) -> dict:
        """One row of ``estimates.csv`` (the online run's and ``hasta replay``'s): the values,
        the log-space posterior, the selector's answer, then the estimator's own ``detail``
        keys that are not already there."""
        row = {
            "t_s": self.t_s,
            "t_touch_s": self.t_touch_s,
            "status": self.status,
            "k_g": self.k_g,
            "d_g": self.d_g,
            "k_g_sd": self.k_g_sd,
            "d_g_sd": self.d_g_sd,
            "log_k_g": self.log_mean[0],
            "log_d_g": self.log_mean[1],
            "var_log_k_g": self.log_cov[0][0],
            "cov_log_k_g_d_g": self.log_cov[0][1],
            "var_log_d_g": self.log_cov[1][1],
            "k_l_chosen": k_l_chosen,
        }
        if isinstance(self.detail, dict):
            row.update({k: v for k, v in self.detail.items() if k not in row})
        return row


@runtime_checkable
class SampleSink(Protocol):
    """Takes every decoded sample, in order (the return value is ignored)."""

    def update(self, sample: SensorSample) -> object: ...


@runtime_checkable
class GroundEstimator(Protocol):
    """A streaming ground estimator: :meth:`update` per sample, returning the stance's
    :class:`GroundEstimate` when this sample ended a stance, else None. Optionally ``poll()``
    (summaries completed beside the loop, in order), ``close()`` (end of the run: the
    summaries still in the works, in order) and ``tendon(switch)`` (real time: a
    ``canlog.TendonSwitch``, when a tendon switch took effect, in its place among the
    samples)."""

    def update(self, sample: SensorSample) -> GroundEstimate | None: ...


@runtime_checkable
class StiffnessSelector(Protocol):
    """A stateful selector: after each stance, the leg stiffness [N/m] to use next, given the
    estimate and the stiffness now commanded (it keeps its own dwell and hysteresis)."""

    def choose(self, estimate: GroundEstimate, *, k_l_current: float) -> float: ...
