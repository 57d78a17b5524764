"""Online ground estimator: the ground profile ``(k_g, d_g)`` from the touch sensor and the leg
compression, with the leg (``k_l``, ``d_l``, ``E_in``) known. The filter, its bounds and the
observability result are described in ``docs/estimator.md``.

State ``w = [x_b, v_b, x_t, v_t, (r), log k_g, log d_g]``: the robot's state at a known sample
time, for the robot physics the plate height ``r`` (at the end of the last episode), and the
ground in log space (positive by construction; a relative random walk).

The filter: an iterated extended Kalman filter (filterpy 2.x ``predict``/``update``), processed
phase by phase, on the exact process model of :mod:`hasta_ctrl.process_model` (every matrix from
the CasADi model, every phase in closed form).

* **Flight** (the toe off the ground, the tendon retracted) is linear and does not depend on
  the ground: the samples of one flight are one linear measurement of the state at the flight's
  first sample, ``c_j = l - e_q^T (Phi(s_j) z + gamma(s_j))``, with ``Phi, gamma`` the exact
  flight solution (chained over the leg's changes when the bellows move). The stacked, whitened
  rows are compressed by a thin SVD into at most 4 rows (an exact sufficient statistic of a
  linear Gaussian measurement) and applied with one filterpy ``update``: the same posterior as
  one update per sample (``tests/test_estimator.py`` checks both this and the Riccati solution),
  at a small fraction of the cost. Then filterpy ``predict`` with the exact flight transition
  carries the state to the last sample before the touch onset, adding the ground's random walk
  ``Q = diag(walk_k^2, walk_d^2) * elapsed`` (and a small velocity noise per hop, the model's
  error). The plate (robot physics) is not seen in flight; it stays given at the last episode's
  end and relaxes inside the episode map.
* **An episode** (a touch onset to the sample that ends it) is nonlinear in the ground: its
  measurement function is the exact hybrid map from the state at the last flight sample
  ``t_a`` to every sample of the episode and to its end (:func:`hasta_ctrl.process_model.
  evaluate`): the physics' modes chained in the order the data fix (touch edges, the tendon's
  release and retraction, the leg's changes), each guard event solved on the closed form.
  Its measurements are the compression samples (noise ``noise_m``) and the touch sensor's edges,
  which place each contact start and end within one sample interval: pseudo-measurements of
  those times, with the standard deviation of a uniform over the interval. The update is an
  iterated EKF (Gauss-Newton on the episode's MAP problem, Bell and Cathey 1993), each iterate
  one filterpy ``update`` relinearized at the current estimate, with a step-halving safeguard;
  a step inside the map's linear range ends it without another evaluation. Jacobians are
  forward differences of the exact closed-form map (one batched evaluation per iteration). A
  fit whose data misfit is 6 standard deviations above its chi-square mean is a wrong minimum
  and is fitted again from several starts. The posterior is then carried to the episode's end
  by the same map (EKF propagation).

Why this filter: the stance data are far more informative than any prior after a terrain
change (one stance pins ``k_g`` to ~1 %), so a single linearization (EKF) or a single unscented
transform (UKF) at a prior that is 30 % off gives a poor, overconfident update; iterating to the
MAP fixes that at the cost of a few evaluations of a closed-form map. An IMM would need every
model to run this iterated update; the innovation test below gives the same fast reaction with
one filter. Processing a phase at its end (not sample by sample) keeps :meth:`update` to a few
list appends, which is what makes the filter much faster than real time.

Change detector: the normalized innovation squared of the episode's compressed measurement,
linearized at the predicted prior, ``NIS = nu^T S^-1 nu`` (``chi^2`` with as many degrees of
freedom as rows under "same ground"). Above ``change_quantile`` of that ``chi^2`` the ground is
declared changed: its block of the prior is reset to the population prior (``prior_*``), its
cross-covariances dropped, and the episode is fitted from there.

Physics and tendon schedules (``physics``, ``robot_guards``):

* ``physics="paper"`` (the default), ``robot_guards=False``: the paper's model; the leg's rest
  length is ``l`` while the touch sensor is on (the sticky stance) and ``l - p`` in flight; the
  stance ends at the leg-length guard, which the touch-off edge brackets.
* ``physics="paper"``, ``robot_guards=True``: the paper's sticky stance with the robot's timer:
  the tendon is released at the touchdown and the stance ends with the retraction
  ``liftoff_delay_s`` later (the simulator's ``SimOptions(robot_guards=True)``); a touch-off
  edge that does not bracket the retraction is reported as a skipped stance.
* ``physics="robot"``: the robot physics (``docs/model.md``; the plant of
  :mod:`hasta_ctrl.sim.plant` with its controller on the sample grid, as the robot's own
  controller and ``hasta adapt`` run it): the touch sensor is the contact; the tendon is
  released at the touch-onset sample and retracted at the first sample ``liftoff_delay_s``
  later, whatever the contact does; in contact the toe feels ``F_g = -k_g x_t - d_g v_t`` and
  the contact ends when ``F_g`` falls through 0; a free massless plate relaxes,
  ``k_g r + d_g r' = 0``, and the next contact starts where the toe meets it; there may be
  several contacts (bounces) before the retraction. An episode runs from a touch onset (the
  release) to the first touch-off sample at or after the retraction. The robot's tendon
  schedule is part of this physics: ``robot_guards`` applies to the paper physics only.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from hasta_ctrl.params import LegParams, RobotParams, require_number
from hasta_ctrl.process_model import (
    LegKey,
    compiled_episode_map,
    episode_program,
    evaluate,
    leg_models,
)

__all__ = [
    "EstimatorConfig",
    "StanceEstimate",
    "EstimateResult",
    "GroundEstimator",
    "estimate",
    "ESTIMATE_COLUMNS",
    "PHYSICS",
]

#: The physics the estimator models.
PHYSICS = ("paper", "robot")

#: The columns of :meth:`EstimateResult.to_frame` (one row per stance), in this order.
ESTIMATE_COLUMNS = (
    "hop",
    "t_s",
    "k_g",
    "d_g",
    "k_g_sd",
    "d_g_sd",
    "k_g_d_g_corr",
    "t_touchdown_s",
    "t_stance_end_s",
    "samples",
    "residual_rms_m",
    "nis",
    "change",
    "iterations",
    "status",
)

_SQRT12 = math.sqrt(12.0)
#: The starting grid's cost (a broad prior) uses every this-many-th compression sample, each
#: weighted by the ratio of the counts: the grid only ranks starting points for Gauss-Newton,
#: which then fits every sample.
COARSE_EVERY = 3
#: A ground prior narrower than this (sd of log k_g, log d_g) is tested for a change at its own
#: linearization; a broader one (the map not linear over it) at the MAP's.
TIGHT_LOG_SD = (0.01, 0.03)


#: Upper limits of the noise and prior settings: a log-sd of 10 is a factor e^10, a random walk
#: of 10 / sqrt(s) the same in a second, 10 m/s of velocity noise ten times the hop's velocities,
#: 0.1 m of compression noise the leg's whole length.
_MOST = {
    "prior_log_sd_k": 10.0,
    "prior_log_sd_d": 10.0,
    "walk_k": 10.0,
    "walk_d": 10.0,
    "velocity_noise_mps": 10.0,
    "noise_m": 0.1,
}


@dataclass(frozen=True)
class EstimatorConfig:
    """Settings of :class:`GroundEstimator` (SI units).

    ``k_l, d_l, E_in``: the known leg. ``physics``: ``"paper"`` or ``"robot"``;
    ``robot_guards``: the robot's tendon timer with the paper physics (see the module
    docstring; the robot physics always has it). ``noise_m``: standard deviation of
    ``leg_compression_m``. ``prior_k_g, prior_d_g`` and ``prior_log_sd_k, prior_log_sd_d``: the
    population prior of the ground (median and standard deviation of its log), used at the start
    and after a detected change; the defaults cover the paper's grid (2400-5400 N/m, 15-75 N s/m)
    within about two standard deviations. ``walk_k, walk_d``: random-walk intensity of
    ``log k_g``, ``log d_g`` [1/sqrt(s)]. ``velocity_noise_mps``: process noise added to ``v_b``
    and ``v_t`` once per hop. ``change_quantile``: the innovation test's quantile (1 - false-alarm
    rate per stance). ``plate_sd_m`` (robot physics): prior standard deviation of the plate's
    height when the filter (re)starts; ``stance_limit_s`` (robot physics): an episode whose toe
    is still on the plate this long after the retraction is given up (``no_liftoff``).
    ``tendon_reports`` (robot physics): the tendon's release and retraction take effect when
    :meth:`GroundEstimator.tendon` says (a robot whose commands act some time after the sample
    they are decided on, as in real time), not at the robot's schedule; an episode waits for
    its retraction's report up to ``liftoff_delay_s`` after the schedule's, then takes the
    schedule's. ``map_backend``: the episode map's implementation
    (:func:`hasta_ctrl.process_model.evaluate`): ``"auto"`` (the compiled kernel where it is
    built, else NumPy), ``"numpy"`` or ``"compiled"``; the two agree to rounding, except that
    without the compiled kernel the paper physics on one leg takes a NumPy fast path whose
    events are a fixed number of Newton steps (not converged to 1e-11 s).
    """

    k_l: float
    d_l: float
    E_in: float
    robot: RobotParams = field(default_factory=RobotParams)
    robot_guards: bool = False
    liftoff_delay_s: float = 0.150
    noise_m: float = 3e-4
    prior_k_g: float = 3700.0
    prior_d_g: float = 36.0
    prior_log_sd_k: float = 0.4
    prior_log_sd_d: float = 0.7
    walk_k: float = 2e-5
    walk_d: float = 2e-5
    velocity_noise_mps: float = 1e-5
    change_quantile: float = 0.999
    max_iterations: int = 10
    physics: str = "paper"
    plate_sd_m: float = 2e-3
    stance_limit_s: float = 1.0
    tendon_reports: bool = False
    map_backend: str = "auto"

    def __post_init__(self):
        LegParams(k_l=self.k_l, d_l=self.d_l)  # validates k_l > 0, d_l >= 0
        for name in (
            "E_in",
            "liftoff_delay_s",
            "noise_m",
            "prior_k_g",
            "prior_d_g",
            "prior_log_sd_k",
            "prior_log_sd_d",
            "plate_sd_m",
            "stance_limit_s",
        ):
            require_number("EstimatorConfig", name, getattr(self, name))
        for name in ("walk_k", "walk_d", "velocity_noise_mps"):
            require_number("EstimatorConfig", name, getattr(self, name), allow_zero=True)
        for name, most in _MOST.items():  # beyond these the numbers overflow (a 1e308 sd)
            if getattr(self, name) > most:
                raise ValueError(
                    f"EstimatorConfig.{name} must be at most {most:g}, got {getattr(self, name)!r}"
                )
        if not isinstance(self.tendon_reports, bool):
            raise ValueError(
                f"EstimatorConfig.tendon_reports must be True or False, got {self.tendon_reports!r}"
            )
        if self.tendon_reports and self.physics != "robot":
            raise ValueError("EstimatorConfig.tendon_reports applies to the robot physics only")
        if not isinstance(self.robot_guards, bool):
            raise ValueError(
                f"EstimatorConfig.robot_guards must be True or False, got {self.robot_guards!r}"
            )
        if self.physics not in PHYSICS:
            raise ValueError(
                f"EstimatorConfig.physics must be one of {', '.join(PHYSICS)}, got {self.physics!r}"
            )
        if self.physics == "robot" and self.robot_guards:
            raise ValueError(
                "EstimatorConfig.robot_guards applies to the paper physics only (the robot "
                "physics always has the robot's touch sensor and tendon timer)"
            )
        if self.map_backend not in ("auto", "numpy", "compiled"):
            raise ValueError(
                "EstimatorConfig.map_backend must be one of auto, numpy, compiled, got "
                f"{self.map_backend!r}"
            )
        if self.map_backend == "compiled" and not compiled_episode_map():
            raise ValueError(
                "EstimatorConfig.map_backend is 'compiled' but the compiled episode map is not "
                "built (hasta_ctrl/sim/_march.c: reinstall with a C compiler)"
            )
        if not (0.5 < self.change_quantile < 1.0):
            raise ValueError(
                f"EstimatorConfig.change_quantile must be in (0.5, 1), got {self.change_quantile!r}"
            )
        p = math.sqrt(2.0 * self.E_in / self.k_l)
        if p >= self.robot.l:
            raise ValueError(
                f"pre-compression p = sqrt(2 E_in / k_l) = {p:.6g} m must be smaller than the leg "
                f"rest length l = {self.robot.l:.6g} m"
            )

    @property
    def precompression_m(self) -> float:
        return math.sqrt(2.0 * self.E_in / self.k_l)

    @property
    def leg(self) -> LegKey:
        return LegKey(float(self.k_l), float(self.d_l), float(self.E_in))


@dataclass(frozen=True)
class StanceEstimate:
    """The ground estimate after one stance (the per-hop summary).

    ``hop``: stance count in this log (0 = first processed); ``t_s``: time the estimate became
    available (the sample that ended the stance episode) [s]; ``k_g`` [N/m], ``d_g`` [N s/m]:
    posterior medians ``exp(mean of log)``; ``k_g_sd, d_g_sd``: standard deviations in the same
    units (delta method, ``value * sd of log``); ``log_mean``, ``log_cov``: the Gaussian posterior
    of ``(log k_g, log d_g)``; ``t_touchdown_s``, ``t_stance_end_s``: the estimated touchdown
    and end of the episode's last contact; ``samples``: compression samples used;
    ``residual_rms_m``: RMS of the compression residuals at the estimate (about ``noise_m`` when
    the model fits; much more means a wrong leg, schedule or physics); ``nis``: the innovation
    statistic, ``change``: whether the test declared a new ground; ``status``: ``ok``, or why
    the stance was skipped.
    """

    hop: int
    t_s: float
    k_g: float
    d_g: float
    k_g_sd: float
    d_g_sd: float
    log_mean: tuple
    log_cov: tuple
    t_touchdown_s: float
    t_stance_end_s: float
    samples: int
    residual_rms_m: float
    nis: float
    change: bool
    iterations: int
    status: str = "ok"

    @property
    def k_g_d_g_corr(self) -> float:
        c = self.log_cov
        return c[0][1] / math.sqrt(c[0][0] * c[1][1]) if c[0][0] > 0 and c[1][1] > 0 else math.nan

    def row(self) -> dict:
        return {
            name: (getattr(self, name) if name != "change" else int(self.change))
            for name in ESTIMATE_COLUMNS
        }


@dataclass(frozen=True)
class EstimateResult:
    """All per-stance estimates of a log."""

    stances: list
    config: EstimatorConfig

    def to_frame(self):
        import pandas as pd

        return pd.DataFrame([s.row() for s in self.stances], columns=list(ESTIMATE_COLUMNS))


@dataclass
class _Episode:
    t_a: float  # last flight sample before the touch onset
    t_b: float  # the touch onset sample
    t: list = field(default_factory=list)  # samples with a compression, inside the episode
    c: list = field(default_factory=list)
    t_last_touch: float = math.nan
    t_off: float = math.nan  # first sample with touch off
    times: list = field(default_factory=list)  # every sample of the episode (robot physics)
    touch: list = field(default_factory=list)
    t_release: float = math.nan  # reported tendon switches (EstimatorConfig.tendon_reports)
    t_retract: float = math.nan


@dataclass(frozen=True)
class _MapSpec:
    """An episode's measurement function: ``fn(W) -> (c, ev, z_c, ok, t_td, t_end)``, the
    compression samples ``ts, cs``, the edges' intervals (pseudo-measurements of the events'
    times, the touchdown first), the edge that ends the last contact (-1: the end is the
    touchdown plus the delay); ``coarse``: the same map at every ``COARSE_EVERY``-th
    compression sample only (the starting grid's cost)."""

    fn: object
    ts: np.ndarray
    cs: np.ndarray
    edges: tuple
    end_edge: int
    coarse: object = None


class GroundEstimator:
    """The streaming estimator: feed every sample to :meth:`update`; after each stance it
    returns a :class:`StanceEstimate` (otherwise ``None``). Deterministic; plain Python and
    NumPy (no pandas) in the per-sample path.

    ``update(sample)`` takes a :class:`hasta_ctrl.sensorlog.Sample`, or any object with
    ``t_s``, ``touch`` and ``leg_compression_m``, or a tuple ``(t_s, touch, leg_compression_m)``;
    ``touch`` None/NaN means the sample is missing, ``leg_compression_m`` NaN means only the
    compression is missing. Times must increase.
    """

    def __init__(self, config: EstimatorConfig):
        self.config = config
        self._robot = config.physics == "robot"
        self._nz = 5 if self._robot else 4  # [x_b, v_b, x_t, v_t, (r)]
        self._nw = self._nz + 2
        self._models: dict = {}  # LegKey -> LegModel
        self._legs: list = [(-math.inf, config.leg)]  # the leg schedule: (t_from, LegKey)
        self._phase = "wait"  # "wait" (no flight sample yet), "flight", "contact", "tail"
        self._t_prev = -math.inf
        self._flight_t: list = []
        self._flight_c: list = []
        self._t_last_flight = math.nan
        self._episode: _Episode | None = None
        self._x: np.ndarray | None = None  # belief at self._t_ref
        self._P: np.ndarray | None = None
        self._t_ref = math.nan
        self._t_plate = math.nan  # robot physics: the time the state's plate height is given at
        self._t_walk = math.nan
        self._hop = 0
        self._keep_ground = None
        self._thresholds: dict = {}
        # the Jacobians' forward-difference steps, the map's linear range (both per component
        # of w) and the offsets of one batched evaluation (xi and xi + steps_j e_j)
        plate = [1e-7] if self._robot else []
        steps = np.array([1e-7, 1e-6, 1e-7, 1e-6] + plate + [1e-6, 1e-6])
        linear = np.array([1e-4, 1e-3, 1e-4, 1e-3] + [x * 1e3 for x in plate] + [1e-3, 1e-3])
        self._steps = (steps, linear, np.vstack([np.zeros(self._nw), np.diag(steps)]))
        self.estimates: list = []
        self._model_for([config.leg])

    # ----------------------------------------------------------------- the leg
    @property
    def _m(self):
        """The mode solutions of the current leg."""
        return self._model_for([self.config.leg])[0]

    def _model_for(self, keys) -> list:
        """The :class:`~hasta_ctrl.process_model.LegModel` of each leg, the new ones built in
        one batch."""
        new = list(dict.fromkeys(k for k in keys if k not in self._models))
        if new:
            if len(self._models) + len(new) > 4096:
                current = self.config.leg
                self._models = {k: v for k, v in self._models.items() if k == current}
            built = leg_models(self.config.robot, new, self.config.physics)
            for k, m in zip(new, built, strict=True):
                self._models[k] = m
        return [self._models[k] for k in keys]

    def set_leg(
        self,
        *,
        k_l: float | None = None,
        d_l: float | None = None,
        E_in=None,
        t_s: float | None = None,
    ) -> None:
        """Change the known leg (the selector moved the bellows).

        Without ``t_s`` the new leg applies to every phase processed from now on, including the
        flight in progress: call it while the toe is in the air, after the :meth:`update` that
        returned the last stance's summary (that stance was processed with the old leg); the
        stiffness is then taken constant over a hop. With ``t_s`` [s] the leg changes at that
        time, inside a flight or a stance alike (the bellows moving during a hop: call it at
        every change, e.g. every control tick); ``t_s`` may not lie before the end of the last
        processed episode. The pre-compression ``p = sqrt(2 E_in / k_l)`` follows."""

        changes = {k: v for k, v in (("k_l", k_l), ("d_l", d_l), ("E_in", E_in)) if v is not None}
        new = dataclasses.replace(self.config, **changes)  # validates the leg
        if t_s is None:
            t_from = self._t_ref if math.isfinite(self._t_ref) else -math.inf
        else:
            if isinstance(t_s, bool) or not isinstance(t_s, int | float) or not math.isfinite(t_s):
                raise ValueError(f"set_leg: t_s must be a finite time, got {t_s!r}")
            t_from = float(t_s)
            if math.isfinite(self._t_ref) and t_from < self._t_ref:
                raise ValueError(
                    f"set_leg: t_s = {t_from!r} s is before the end of the last processed "
                    f"episode ({self._t_ref!r} s)"
                )
        self.config = new
        legs = self._legs
        if legs[-1][0] >= t_from:  # changes from t_from on are replaced
            legs = [(t, k) for t, k in legs if t < t_from]
        if not legs or legs[-1][1] != new.leg:
            legs.append((t_from, new.leg))
        if legs[0][0] > -math.inf:
            legs[0] = (-math.inf, legs[0][1])
        self._legs = legs

    def _pieces(self, t0: float, t1: float):
        """The leg schedule over ``[t0, t1]``: ``(start, end, LegModel)`` in time order (the
        first starts at ``t0``, the last ends at ``t1``)."""
        legs = self._legs
        i = 0
        while i + 1 < len(legs) and legs[i + 1][0] <= t0:
            i += 1
        out = []
        start = t0
        while True:
            nxt = legs[i + 1][0] if i + 1 < len(legs) else math.inf
            end = min(nxt, t1)
            out.append((start, end, legs[i][1]))
            if nxt >= t1:
                break
            start, i = nxt, i + 1
        models = self._model_for([k for _, _, k in out])
        return [(a, b, m) for (a, b, _), m in zip(out, models, strict=True)]

    def _prune_legs(self, t: float) -> None:
        """Forget the legs that ended before ``t`` (already processed)."""
        legs = self._legs
        i = 0
        while i + 1 < len(legs) and legs[i + 1][0] <= t:
            i += 1
        if i:
            self._legs = [(-math.inf, legs[i][1])] + legs[i + 1 :]

    # ----------------------------------------------------------------- streaming
    def update(self, sample) -> StanceEstimate | None:
        """Consume one sample; returns the stance summary when this sample ended a stance."""
        if isinstance(sample, tuple):
            t, touch, c = sample
        else:
            t, touch, c = sample.t_s, sample.touch, sample.leg_compression_m
        t = float(t)
        if not t > self._t_prev:
            raise ValueError(f"sample times must increase: {t!r} after {self._t_prev!r}")
        if touch is None or touch != touch:
            return None  # a missing sample: the phase is unknown, skip it
        self._t_prev = t
        touch = bool(touch)
        c = float(c) if c is not None else math.nan
        phase = self._phase
        if phase == "wait":
            if not touch:
                self._phase = "flight"
                self._flight_add(t, c)
            return None
        if phase == "flight":
            if not touch:
                self._flight_add(t, c)
                return None
            self._episode = _Episode(t_a=self._t_last_flight, t_b=t)
            self._episode_add(t, c, touch)
            self._phase = "contact"
            return None
        ep = self._episode
        if self._robot:
            return self._update_robot(ep, t, touch, c)
        if phase == "contact":
            if touch:
                self._episode_add(t, c, touch)
                return None
            ep.t_off = t
            if not self.config.robot_guards:
                return self._close_episode(t, c)
            self._phase = "tail"
        # robot schedule: the episode ends at the first sample after the retraction timer
        if t > ep.t_b + self.config.liftoff_delay_s:
            return self._close_episode(t, c)
        self._episode_add(t, c, touch)
        if touch:  # contact again before the retraction: not the paper physics
            ep.t_off = math.nan
            self._phase = "contact"
        return None

    def tendon(self, kind: str, t: float) -> None:
        """The tendon's ``kind`` switch (``"release"`` or ``"retract"``) took effect at ``t``
        [s, the samples' clock] (robot physics with ``EstimatorConfig.tendon_reports``). It
        belongs to the episode open now (the first report of each kind counts); with none open
        (the estimator waits for a flight, or gave the episode up) it is ignored."""
        if kind not in ("release", "retract"):
            raise ValueError(f"tendon kind must be 'release' or 'retract', got {kind!r}")
        t = float(t)
        if not math.isfinite(t):
            raise ValueError(f"tendon time must be finite, got {t!r}")
        if not self.config.tendon_reports:
            raise ValueError("tendon reports need EstimatorConfig(tendon_reports=True)")
        ep = self._episode
        if ep is None or t < ep.t_b - 1e-9:
            return
        name = "t_" + kind
        if math.isnan(getattr(ep, name)):
            setattr(ep, name, t)

    def _update_robot(self, ep: _Episode, t: float, touch: bool, c: float):
        """Robot physics: the episode ends at the first touch-off sample at or after the
        retraction (the first sample ``liftoff_delay_s`` after the touch onset, or the reported
        one: :meth:`tendon`)."""
        cfg = self.config
        due = ep.t_b + cfg.liftoff_delay_s - 1e-9
        if cfg.tendon_reports:
            if not math.isnan(ep.t_retract):
                due = ep.t_retract - 1e-9
            elif t < due + cfg.liftoff_delay_s:
                due = math.inf  # the retraction's report is still to come
        if not touch and t >= due:
            ep.t_off = t
            return self._close_episode(t, c)
        if touch and t > due + cfg.stance_limit_s:
            # the toe stays on the plate: give the episode up, start again at the next flight
            self._episode = None
            self._phase = "wait"
            self._flight_t, self._flight_c = [], []
            x, P = self._x, self._P
            if x is None:
                nz = self._nz
                x, P = np.zeros(self._nw), np.eye(self._nw)
                x[nz:], P[nz:, nz:] = self._keep_ground or self._population_prior()
            why = "the toe stayed on the plate after the retraction (no_liftoff)"
            return self._record(self._skip(ep, t, why, x, P))
        self._episode_add(t, c, touch)
        return None

    def _flight_add(self, t, c):
        self._t_last_flight = t
        if c == c:
            self._flight_t.append(t)
            self._flight_c.append(c)

    def _episode_add(self, t, c, touch):
        ep = self._episode
        if touch:
            ep.t_last_touch = t
        if self._robot:
            ep.times.append(t)
            ep.touch.append(touch)
        if c == c:
            ep.t.append(t)
            ep.c.append(c)

    def _close_episode(self, t, c) -> StanceEstimate | None:
        ep = self._episode
        self._episode = None
        flight_t, flight_c = self._flight_t, self._flight_c
        self._flight_t, self._flight_c = [], []
        self._phase = "flight"
        result = self._process(ep, flight_t, flight_c, t)
        self._flight_add(t, c)
        return self._record(result)

    def _record(self, result):
        if result is not None:
            self.estimates.append(result)
            self._hop += 1
        return result

    # ----------------------------------------------------------------- filtering
    def _process(self, ep: _Episode, flight_t, flight_c, t_close) -> StanceEstimate | None:
        if self._x is None:
            x, P = self._initial_belief(ep, flight_c)
        else:
            x, P = self._flight_update(self._x, self._P, self._t_ref, flight_t, flight_c)
            x, P = self._flight_predict(x, P, self._t_ref, ep.t_a)
        status = self._check_episode(ep)
        spec = None
        if status == "ok":
            spec = self._map_spec(ep, t_close)
            if isinstance(spec, str):
                status = spec
        if status != "ok":
            return self._skip(ep, t_close, status, x, P)
        with np.errstate(all="ignore"):  # wild trial points are rejected, not reported
            fit = self._stance_update(x, P, ep, t_close, spec)
        if fit is None:
            return self._skip(ep, t_close, "the stance fit did not converge", x, P)
        (x_post, P_post, z_c, J_c, nis, change, iters, t_td, t_end, rms_m) = fit
        # propagate the posterior to the first sample after the episode (EKF)
        nz = self._nz
        self._x = np.concatenate([z_c, x_post[nz:]])
        self._P = J_c @ P_post @ J_c.T
        self._P = 0.5 * (self._P + self._P.T)
        self._t_ref = t_close
        self._t_plate = t_close
        self._prune_legs(t_close)
        return self._summary(
            ep, t_close, x_post, P_post, nis, change, iters, t_td, t_end, "ok", rms_m
        )

    def _flight_affine(self, t_ref: float, times: np.ndarray, pieces=None):
        """``(Phi, gamma)`` with ``z(times) = Phi z(t_ref) + gamma`` in flight, chained over
        the leg's pieces."""
        times = np.asarray(times, dtype=float)
        pieces = pieces or self._pieces(t_ref, float(times[-1]))
        if len(pieces) == 1:
            return pieces[0][2].flight_linear(times - t_ref)
        Phi = np.empty((len(times), 4, 4))
        gamma = np.empty((len(times), 4))
        F, u = np.eye(4), np.zeros(4)
        for k, (a, b, m) in enumerate(pieces):
            last = k == len(pieces) - 1
            sel = (times >= a) & ((times < b) | last)
            if sel.any():
                Ps, gs = m.flight_linear(times[sel] - a)
                Phi[sel] = Ps @ F
                gamma[sel] = np.einsum("nij,j->ni", Ps, u) + gs
            if not last:
                Pe, ge = m.flight_linear(np.array([b - a]))
                F, u = Pe[0] @ F, Pe[0] @ u + ge[0]
        return Phi, gamma

    def _flight_predict(self, x, P, t_from: float, t_to: float):
        """filterpy ``predict`` with the exact flight transition from ``t_from`` to ``t_to``,
        plus the process noise (:meth:`_walk`)."""
        from filterpy.kalman import predict

        Phi, gamma = self._flight_affine(t_from, np.array([t_to]))
        F = np.eye(self._nw)
        F[:4, :4] = Phi[0]
        u = np.zeros(self._nw)
        u[:4] = gamma[0]
        return predict(x, P, F=F, Q=self._walk(t_to), u=u, B=np.eye(self._nw))

    def _walk(self, t: float) -> np.ndarray:
        cfg = self.config
        nz = self._nz
        elapsed = 0.0 if not math.isfinite(self._t_walk) else max(t - self._t_walk, 0.0)
        self._t_walk = t
        Q = np.zeros((self._nw, self._nw))
        Q[1, 1] = Q[3, 3] = cfg.velocity_noise_mps**2
        Q[nz, nz] = cfg.walk_k**2 * elapsed
        Q[nz + 1, nz + 1] = cfg.walk_d**2 * elapsed
        return Q

    def _population_prior(self):
        cfg = self.config
        mean = np.array([math.log(cfg.prior_k_g), math.log(cfg.prior_d_g)])
        cov = np.diag([cfg.prior_log_sd_k**2, cfg.prior_log_sd_d**2])
        return mean, cov

    def _initial_belief(self, ep: _Episode, flight_c):
        """A broad prior at the last flight sample ``t_a`` before the first touchdown: toe near
        the ground (touchdown inside the touch interval for the prior touchdown speed), falling
        at 1.0 +- 0.5 m/s (the robot released from rest at Table I's heights, h0 = 0.01-0.11 m:
        sqrt(2 g h0) = 0.44-1.47 m/s, within one standard deviation), leg length from the last
        flight sample, leg nearly at rest; for the robot physics the plate near rest
        (``plate_sd_m``), the toe just above it."""
        cfg = self.config
        dt = ep.t_b - ep.t_a if math.isfinite(ep.t_a) else 1e-3
        c_a = flight_c[-1] if flight_c else self._m.p
        v0, v_sd = -1.0, 0.5
        nz = self._nz
        # independent components u = [h, v_t, q, q', (r)] (h the toe's height above the plate)
        # -> z = [h + r + q, v_t + q', h + r, v_t, (r)]
        mu_u = [-v0 * dt / 2, v0, self._m.l - c_a, 0.0]
        sd_u = [abs(v0) * dt, v_sd, cfg.noise_m, 0.05]
        T = np.array([[1, 0, 1, 0], [0, 1, 0, 1], [1, 0, 0, 0], [0, 1, 0, 0]], dtype=float)
        if self._robot:
            mu_u.append(0.0)
            sd_u.append(cfg.plate_sd_m)
            T = np.pad(T, ((0, 1), (0, 1)))
            T[0, 4] = T[2, 4] = T[4, 4] = 1.0
            self._t_plate = ep.t_a
        x = np.zeros(self._nw)
        P = np.zeros((self._nw, self._nw))
        x[:nz] = T @ np.array(mu_u)
        P[:nz, :nz] = T @ np.diag(np.array(sd_u) ** 2) @ T.T
        x[nz:], P[nz:, nz:] = self._keep_ground or self._population_prior()
        self._t_walk = ep.t_a
        return x, P

    def _flight_update(self, x, P, t_ref, flight_t, flight_c):
        """All samples of one flight as one linear measurement of the state at ``t_ref``,
        compressed by an SVD (exact) and applied with filterpy's ``update``."""
        from filterpy.kalman import update

        if not flight_t:
            return x, P
        s = np.asarray(flight_t) - t_ref
        sigma = self.config.noise_m
        pieces = self._pieces(t_ref, float(flight_t[-1]))
        m = pieces[0][2]
        uniform = m.uniform_flight(s, sigma) if len(pieces) == 1 else None
        if uniform is not None:  # the usual case: no gap; the compression is cached per length
            q_gamma, U, Hc = uniform
            z = U.T @ ((np.asarray(flight_c) - (m.l - q_gamma)) / sigma)
        else:
            Phi, gamma = self._flight_affine(t_ref, np.asarray(flight_t), pieces)
            H = -(Phi[:, 0, :] - Phi[:, 2, :]) / sigma  # leg length rows
            y = (np.asarray(flight_c) - (m.l - (gamma[:, 0] - gamma[:, 2]))) / sigma
            z, Hc = _compress(y, H)
        if z.size == 0:
            return x, P
        H6 = np.zeros((len(z), self._nw))
        H6[:, :4] = Hc
        return update(x, P, z, np.eye(len(z)), H6)

    def _check_episode(self, ep: _Episode) -> str:
        if not math.isfinite(ep.t_a):
            return "no flight sample before the touch onset"
        if len(ep.t) < 3:
            return "fewer than 3 compression samples in the stance"
        if self.config.robot_guards:
            delay = self.config.liftoff_delay_s
            if not math.isfinite(ep.t_off):
                return "contact again before the tendon retraction (not the paper physics)"
            # the retraction lies in (t_a + delay, t_b + delay]; with the paper physics the
            # contact ends with it, so the touch-off edge must bracket that interval
            if ep.t_off <= ep.t_a + delay or ep.t_last_touch > ep.t_b + delay + 1e-9:
                return "the contact did not end with the tendon retraction (not the paper physics)"
        return "ok"

    def _skip(self, ep, t_close, status, x, P) -> StanceEstimate:
        # the state is lost track of: start again at the next touchdown, keeping the ground
        nz = self._nz
        self._x, self._P = None, None
        self._keep_ground = (x[nz:].copy(), P[nz:, nz:].copy())
        return self._summary(ep, t_close, x, P, math.nan, False, 0, math.nan, math.nan, status)

    def _summary(self, ep, t_close, x, P, nis, change, iters, t_td, t_end, status, rms_m=math.nan):
        i, j = self._nz, self._nz + 1
        lm = (float(x[i]), float(x[j]))
        lc = ((float(P[i, i]), float(P[i, j])), (float(P[j, i]), float(P[j, j])))
        k_g, d_g = math.exp(lm[0]), math.exp(lm[1])
        return StanceEstimate(
            hop=self._hop,
            t_s=float(t_close),
            k_g=k_g,
            d_g=d_g,
            k_g_sd=k_g * math.sqrt(lc[0][0]),
            d_g_sd=d_g * math.sqrt(lc[1][1]),
            log_mean=lm,
            log_cov=lc,
            t_touchdown_s=float(t_td),
            t_stance_end_s=float(t_end),
            samples=len(ep.t),
            residual_rms_m=rms_m,
            nis=float(nis),
            change=bool(change),
            iterations=int(iters),
            status=status,
        )

    # ----------------------------------------------------------------- the episode map
    def _map_spec(self, ep: _Episode, t_close: float):
        """The episode's measurement function (:class:`_MapSpec`), or why it has none."""
        cfg = self.config
        ts, cs = np.asarray(ep.t), np.asarray(ep.c)
        pieces = self._pieces(ep.t_a, t_close)
        compiled = cfg.map_backend != "numpy" and compiled_episode_map()
        backend = "compiled" if compiled else "numpy"
        if not self._robot and len(pieces) == 1 and not compiled:
            # the paper physics on one leg, without the compiled episode map: the NumPy fast
            # path (its guard events by a fixed number of Newton steps, not to convergence)
            m = pieces[0][2]
            edges = ((ep.t_a, ep.t_b),)
            if not cfg.robot_guards:
                edges += ((ep.t_last_touch, ep.t_off),)

            def fn(W, m=m, ts=ts):
                return self._paper_map(W, m, ep, ts, t_close)

            def coarse(W, m=m, ts=ts[::COARSE_EVERY]):
                return self._paper_map(W, m, ep, ts, t_close)

            return _MapSpec(fn, ts, cs, edges, -1 if cfg.robot_guards else 1, coarse)
        delay = cfg.liftoff_delay_s
        if self._robot:
            times, touch = ep.times, ep.touch
            due = ep.t_b + delay
            # the first sample at or after the timer (times increase; t_close is after them)
            i = bisect.bisect_left(times, due - 1e-9)
            first = times[i] if i < len(times) else (t_close if t_close >= due - 1e-9 else None)
            t_retract = first if first is not None and first <= due + 1e-6 else due
            if cfg.tendon_reports and not math.isnan(ep.t_retract):
                t_retract = ep.t_retract
        else:
            times = ep.times or ep.t
            touch = ep.touch or [True] * len(times)
            t_retract = math.nan
            if not cfg.robot_guards:  # the stance: from the onset to the last touch sample
                times, touch = [ep.t_b, ep.t_last_touch], [True, True]
        prog = episode_program(
            physics=cfg.physics,
            robot_guards=cfg.robot_guards,
            delay_s=delay,
            t_a=ep.t_a,
            t_b=ep.t_b,
            times=times,
            touch=touch,
            ts=ts,
            t_close=t_close,
            t_retract=t_retract,
            t_release=ep.t_release if cfg.tendon_reports else math.nan,
            legs=[(a, m) for a, _, m in pieces],
            t_plate=self._t_plate,
        )
        if isinstance(prog, str):
            return prog

        def fn(W, prog=prog):
            return evaluate(prog, W, backend=backend)

        sub = []  # the same chain on fewer samples (its guard events' warm starts shared)

        def coarse(W, prog=prog):
            if not sub:  # built on first use (only a broad prior needs it)
                sub.append(dataclasses.replace(prog, ts=prog.ts[::COARSE_EVERY], warm=prog.warm))
            return evaluate(sub[0], W, rank_only=True, backend=backend)

        return _MapSpec(fn, ts, cs, prog.edges, prog.end_edge, coarse)

    def _paper_map(self, W: np.ndarray, m, ep: _Episode, ts: np.ndarray, t_close: float):
        """The paper physics' exact hybrid map on one leg ``m`` for each row of ``W`` (n, 6):
        compressions at ``ts``, the edges' event times, the state at ``t_close``, validity,
        touchdown and stance end (the fast path of :func:`hasta_ctrl.process_model.evaluate`)."""
        with np.errstate(all="ignore"):  # a wild trial point gives NaN, rejected by `ok`
            c, tau_td, tau_end, z_c, ok = self._paper_map_unchecked(W, m, ep, ts, t_close)
        ev = tau_td[:, None] if self.config.robot_guards else np.column_stack([tau_td, tau_end])
        return c, ev, z_c, ok, tau_td, tau_end

    def _paper_map_unchecked(self, W, m, ep, ts, t_close):
        cfg = self.config
        n = W.shape[0]
        z_a = W[:, :4]
        # flight from t_a to the touchdown x_t = 0 (Newton on the closed form)
        fl = m.flight(z_a)
        with np.errstate(all="ignore"):
            delta = np.clip(-z_a[:, 2] / np.minimum(z_a[:, 3], -1e-3), -0.05, 0.05)
            for _ in range(2):
                zz = fl.state(delta)
                delta = delta - zz[:, 2] / np.where(zz[:, 3] < -1e-6, zz[:, 3], -1e-6)
            z_td = fl.state(delta)
        tau_td = ep.t_a + delta
        st = m.stance(W[:, 4], W[:, 5], z_td)
        # end of the episode (stance duration s_end after the touchdown)
        if cfg.robot_guards:
            s_end = np.full(n, cfg.liftoff_delay_s)
        else:
            s_end = np.full(n, 0.5 * (ep.t_last_touch + ep.t_off)) - tau_td
            w_q = np.array([1.0, 0.0, -1.0, 0.0])
            with np.errstate(all="ignore"):
                for _ in range(3):
                    zz = st.state(s_end)
                    g = zz @ w_q - m.l
                    g1 = zz[:, 1] - zz[:, 3]
                    s_end = s_end - g / np.where(np.abs(g1) > 1e-6, g1, 1e-6)
        z_end = st.state(s_end)
        after = m.flight(z_end)
        s = ts[None, :] - tau_td[:, None]
        w_c = np.array([-1.0, 0.0, 1.0, 0.0])  # c = l - (x_b - x_t)
        c = st.values(w_c, m.l, s)
        beyond = s >= s_end[:, None]
        if beyond.any():
            c = np.where(beyond, after.values(w_c, m.l, s - s_end[:, None]), c)
        z_c = after.state(t_close - tau_td - s_end)
        ok = np.isfinite(c).all(axis=1) & np.isfinite(z_c).all(axis=1) & st.ok
        return c, tau_td, tau_td + s_end, z_c, ok

    def _threshold(self, dof: int) -> float:
        """The change test's ``chi^2`` quantile for ``dof`` degrees of freedom (cached)."""
        if dof not in self._thresholds:
            from scipy.stats import chi2

            self._thresholds[dof] = float(chi2.ppf(self.config.change_quantile, dof))
        return self._thresholds[dof]

    def _stance_update(self, x0, P0, ep: _Episode, t_close, spec: _MapSpec):
        cfg = self.config
        nz, nw = self._nz, self._nw
        cs = spec.cs
        n_c = len(cs)
        sig = np.array([max(hi - lo, 1e-9) / _SQRT12 for lo, hi in spec.edges])
        mid = np.array([0.5 * (lo + hi) for lo, hi in spec.edges])
        y = np.concatenate([cs / cfg.noise_m, mid / sig])
        scale = np.concatenate([np.full(n_c, 1.0 / cfg.noise_m), 1.0 / sig])
        steps, linear, offsets = self._steps
        end_edge = spec.end_edge
        y_coarse = y[:n_c][::COARSE_EVERY]  # the starting grid's samples, each for COARSE_EVERY
        coarse_weight = n_c / max(len(y_coarse), 1)

        def extrapolate(ev, step):
            """The map at ``x + step`` from its linearization at ``x``."""
            h, Hj, z_c, G, tau_td, tau_end = ev
            dh = Hj @ step
            tau_td = tau_td + dh[n_c] / scale[n_c]
            if end_edge >= 0:
                tau_end = tau_end + dh[n_c + end_edge] / scale[n_c + end_edge]
            else:
                tau_end = tau_td + (tau_end - ev[4])
            return h + dh, Hj, z_c + G[:nz] @ step, G, tau_td, tau_end

        def evaluate_at(xi):
            """The map at ``xi`` and its Jacobians (forward differences, one batch)."""
            W = xi + offsets  # xi and xi + steps_j e_j
            c, evt, z_c, ok, tau_td, tau_end = spec.fn(W)
            h = np.concatenate([c, evt], axis=1) * scale[None, :]
            if not ok.all():
                return None
            Hj = ((h[1:] - h[0]) / steps[:, None]).T
            G = np.eye(nw)  # d[z_c, log k_g, log d_g] / dw
            G[:nz, :] = ((z_c[1:] - z_c[0]) / steps[:, None]).T
            return h[0], Hj, z_c[0], G, tau_td[0], tau_end[0]

        inverses: dict = {}  # the priors' pseudo-inverses (a prior is shared by several fits)

        def pinv(P):
            key = id(P)
            if key not in inverses:
                inverses[key] = (P, np.linalg.pinv(P, hermitian=True))
            return inverses[key][1]

        def cost(xi, hi, x0_, P0inv):
            d = xi - x0_
            r = y - hi
            return float(d @ P0inv() @ d + r @ r)

        # the ground's prior is tight when the map is linear over it; a broad one (after a
        # first stance) is tested at the MAP's linearization instead of the prior's
        tight = P0[nz, nz] <= TIGHT_LOG_SD[0] ** 2 and P0[nz + 1, nz + 1] <= TIGHT_LOG_SD[1] ** 2

        def run(x0_, P0_, start, test=False):
            """Iterated EKF from the prior ``(x0_, P0_)``, starting the iterations at
            ``start``; returns ``(x, P, evaluation, nis, iterations, dof, map_cost)``, or with
            ``test`` ``("change", nis)`` when the innovation fails the change test: at once
            when the first linearization's (at the prior) fails and the prior is tight (no
            point iterating towards the old ground), else at the last linearization."""
            from filterpy.kalman import update

            P0inv = _Lazy(lambda: pinv(P0_))
            xi = start.copy()
            ev = evaluate_at(xi)
            if ev is None:
                return None
            J = _Lazy(lambda x=xi, h=ev[0]: cost(x, h, x0_, P0inv))  # only to halve a step
            nis, P_new, dof = math.nan, None, 0
            iterations = 0
            suspect = False
            while iterations < cfg.max_iterations:
                iterations += 1
                h, Hj, *_ = ev
                z, Hc = _compress(y - h + Hj @ xi, Hj)
                dof = len(z)
                if iterations == 1 or suspect:  # the innovation of this linearization
                    nu = z - Hc @ x0_
                    S = Hc @ P0_ @ Hc.T + np.eye(dof)
                    nis = float(nu @ np.linalg.solve(S, nu))
                    if test and nis > self._threshold(dof):
                        if tight or iterations > 1 and not suspect:
                            return ("change", nis)
                        suspect = True  # a broad prior: test again nearer the MAP
                    elif suspect:
                        suspect = False
                x_new, P_new = update(x0_, P0_, z, np.eye(dof), Hc)
                step = x_new - xi
                sd = np.sqrt(np.maximum(np.diag(P_new), 1e-300))
                # a step below a tenth of a posterior standard deviation, or so small that the
                # map is linear over it to ~1e-6 relative, ends the iterations: the map at the
                # end point is the linearization at xi (no further evaluation)
                if np.max(np.abs(step) / sd) < 0.1 or bool(np.all(np.abs(step) < linear)):
                    ev = extrapolate(ev, step)
                    xi = xi + step
                    J = _Lazy(lambda x=xi, h=ev[0]: cost(x, h, x0_, P0inv))
                    break
                accepted = False
                for _ in range(6):  # step halving until the MAP cost falls
                    ev_new = evaluate_at(xi + step)
                    if ev_new is not None:
                        J_new = cost(xi + step, ev_new[0], x0_, P0inv)
                        if J_new <= J() + 1e-9 * abs(J()):
                            accepted = True
                            break
                    step = 0.5 * step
                if not accepted:
                    break  # xi is the minimum to within rounding
                xi = xi + step
                ev, J = ev_new, _Lazy(lambda v=J_new: v)
            if suspect:
                return ("change", nis)
            if P_new is None:
                return None
            return xi, P_new, ev, nis, iterations, dof, J

        # a fit whose data misfit exceeds its chi-square mean by 6 sd is a wrong minimum
        misfit_limit = len(y) + 6.0 * math.sqrt(2.0 * len(y))

        def misfit(r):
            return float(np.sum((y - r[2][0]) ** 2))

        def best_of(x0_, P0_, starts):
            first = run(x0_, P0_, starts[0])
            if first is not None and misfit(first) <= misfit_limit:
                return first
            results = [r for r in (run(x0_, P0_, st) for st in starts[1:]) if r is not None]
            results += [first] if first is not None else []
            return min(results, key=lambda r: r[6]()) if results else None

        def starts_for(x0_, P0_):
            """Starting points for a broad prior (the first stance, a new ground): the best
            point of a coarse grid over the prior (+-2 sd in the ground, and at the first stance
            +-1 sd in the touchdown speed; one batched rank-only evaluation of the map on every
            COARSE_EVERY-th compression sample, no Jacobian),
            then the prior mean and points one standard deviation away in the ground, tried
            only if the first fit is a wrong minimum."""
            sd = np.sqrt(np.diag(P0_))
            out = [x0_]
            for a, b in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                d = np.zeros(nw)
                d[nz], d[nz + 1] = a * sd[nz], b * sd[nz + 1]
                out.append(x0_ + d)
            speeds = (-1.0, 0.0, 1.0) if sd[3] > 0.1 else (0.0,)
            if len(speeds) > 1:  # the first stance: the touchdown speed is barely known
                v = np.zeros(nw)
                v[1] = v[3] = 1.0
                for a in (-1, 1):
                    out.append(x0_ + a * sd[3] * v)
            g = np.linspace(-2.0, 2.0, 5)
            grid = np.array([(a, b, v) for a in g for b in g for v in speeds])
            W = np.repeat(x0_[None, :], len(grid), axis=0)
            W[:, nz] += grid[:, 0] * sd[nz]
            W[:, nz + 1] += grid[:, 1] * sd[nz + 1]
            W[:, 1] += grid[:, 2] * sd[3]
            W[:, 3] += grid[:, 2] * sd[3]
            c, evt, _, ok, _, _ = spec.coarse(W)
            r_c = y_coarse[None, :] - c * scale[0]
            r_e = y[None, n_c:] - evt * scale[None, n_c:]
            d = W - x0_[None, :]
            Pinv = pinv(P0_)
            misfit = coarse_weight * (r_c * r_c).sum(axis=1) + (r_e * r_e).sum(axis=1)
            J = np.where(ok, np.einsum("ni,ij,nj->n", d, Pinv, d) + misfit, np.inf)
            if np.isfinite(J).any():
                out.insert(0, W[int(np.argmin(J))])
            return out

        # a broad prior (the first stance, or after a skipped one): grid start, no change test
        pop = self._population_prior()
        first = P0[nz, nz] >= pop[1][0, 0] * 0.99 or P0[3, 3] > 0.01
        res = best_of(x0, P0, starts_for(x0, P0)) if first else run(x0, P0, x0, test=True)
        change = res is not None and isinstance(res[0], str)
        nis = res[1] if change else (res[3] if res is not None else math.nan)
        if (res is None and not first) or change:
            x1, P1 = x0.copy(), P0.copy()
            x1[nz:], P1[nz:, nz:] = pop
            P1[nz:, :nz] = 0.0
            P1[:nz, nz:] = 0.0
            res = best_of(x1, P1, starts_for(x1, P1))
            change = True
        if res is None:
            return None
        xi, P_post, ev, _, iters, _, _ = res
        h, _, z_c, G, t_td, t_end = ev
        rms_m = float(np.sqrt(np.mean((y[:n_c] - h[:n_c]) ** 2))) * cfg.noise_m
        return xi, 0.5 * (P_post + P_post.T), z_c, G, nis, change, iters, t_td, t_end, rms_m


class _Lazy:
    """A value computed on first use (a MAP cost or an inverse the fast path never needs)."""

    def __init__(self, fn):
        self._fn, self._done, self._value = fn, False, None

    def __call__(self):
        if not self._done:
            self._value, self._done = self._fn(), True
        return self._value


def _compress(y: np.ndarray, H: np.ndarray):
    """An exact sufficient statistic of the whitened linear measurement ``y = H x + v``
    (``v ~ N(0, I)``): ``(U_r^T y, S_r V_r^T)`` from the thin SVD of ``H`` (rank ``r``)."""
    U, S, Vt = np.linalg.svd(H, full_matrices=False)
    keep = S > S[0] * 1e-10 if S.size and S[0] > 0 else np.zeros(0, dtype=bool)
    return U[:, keep].T @ y, S[keep, None] * Vt[keep]


def estimate(log, config: EstimatorConfig, *, k_l=None) -> EstimateResult:
    """Run the estimator over a whole log (a :class:`hasta_ctrl.sensorlog.SensorLog`, or
    anything with arrays ``t_s``, ``touch``, ``leg_compression_m``): the same numbers as feeding
    its samples to :meth:`GroundEstimator.update` one by one. ``k_l``: the leg stiffness of each
    sample [N/m] (an array, e.g. a log's ``k_l_actual`` column; NaN keeps the last value), given
    to :meth:`GroundEstimator.set_leg` with the sample's time whenever it changes, before the
    sample (the bellows moving; ``config.k_l`` is the leg before the first value)."""
    est = GroundEstimator(config)
    t_s = np.asarray(log.t_s, dtype=float).tolist()
    legs = [math.nan] * len(t_s) if k_l is None else np.asarray(k_l, dtype=float).tolist()
    if len(legs) != len(t_s):
        raise ValueError(f"k_l has {len(legs)} values for {len(t_s)} samples")
    current = float(config.k_l)
    for t, touch, c, k in zip(
        t_s,
        np.asarray(log.touch, dtype=float).tolist(),
        np.asarray(log.leg_compression_m, dtype=float).tolist(),
        legs,
        strict=True,
    ):
        if k == k and k != current:
            est.set_leg(k_l=k, t_s=t)
            current = k
        est.update((t, None if touch != touch else touch > 0.5, c))
    return EstimateResult(stances=list(est.estimates), config=config)
