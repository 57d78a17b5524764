"""Online ground estimator: the ground profile ``(k_g, d_g)`` from the touch sensor and the leg
compression, with the leg (``k_l``, ``d_l``, ``E_in``) known. The filter, its bounds and the
observability result are described in ``docs/estimator.md``.

State ``w = [x_b, v_b, x_t, v_t, log k_g, log d_g]``: the robot's state at a known sample time
and the ground in log space (positive by construction; a relative random walk).

The filter: an iterated extended Kalman filter (filterpy 2.x ``predict``/``update``), processed
phase by phase.

* **Flight** is linear and does not depend on the ground: the samples of one flight are one
  linear measurement of the state at the flight's first sample, ``c_j = l - e_q^T (Phi(s_j) z +
  gamma(s_j))``, with ``Phi, gamma`` the exact closed-form flight solution
  (:mod:`hasta_ctrl.sim.modal`, matrices from the CasADi model). The stacked, whitened rows are
  compressed by a thin SVD into at most 4 rows (an exact sufficient statistic of a linear
  Gaussian measurement) and applied with one filterpy ``update``: the same posterior as one update
  per sample (``tests/test_estimator.py`` checks both this and the Riccati solution), at a small
  fraction of the cost. Then filterpy ``predict`` with the exact flight transition carries the
  state to the last sample before touchdown, adding the ground's random walk
  ``Q = diag(walk_k^2, walk_d^2) * elapsed`` (and a small velocity noise per hop, the model's
  error).
* **Stance** (a touch onset to the end of the tendon/contact episode) is nonlinear in the ground:
  the exact hybrid map from the state at the last flight sample ``t_a`` to every stance sample:
  flight to the touchdown (``x_t = 0``, solved), stance (the CasADi model's stance matrices at
  ``(k_g, d_g)``, closed form) to the end of the episode (the leg-length guard, or the tendon
  timer with the robot's guards), flight after it. Its measurements are the compression samples
  (noise ``noise_m``) and the touch sensor's two edges, which place the touchdown and (paper
  schedule) the lift-off within one sample interval: pseudo-measurements of those times, with
  the standard deviation of a uniform over the interval. The update is an iterated EKF
  (Gauss-Newton on the stance's MAP problem, Bell and Cathey 1993), each iterate one filterpy
  ``update`` relinearized at the current estimate, with a step-halving safeguard; a step inside
  the map's linear range ends it without another evaluation. Jacobians are forward differences
  of the exact closed-form map (analytic in ``w``; one batched evaluation of 7 points per
  iteration). A fit whose data misfit is 6 standard deviations above its chi-square mean is a
  wrong minimum and is fitted again from several starts. The posterior is then carried to the
  first sample after the episode by the same map (EKF propagation).

Why this filter: the stance data are far more informative than any prior after a terrain
change (one stance pins ``k_g`` to ~1 %), so a single linearization (EKF) or a single unscented
transform (UKF) at a prior that is 30 % off gives a poor, overconfident update; iterating to the
MAP fixes that at the cost of a few evaluations of a closed-form map. An IMM would need every
model to run this iterated update; the innovation test below gives the same fast reaction with
one filter. Processing a phase at its end (not sample by sample) keeps :meth:`update` to a few
list appends, which is what makes the filter much faster than real time.

Change detector: the normalized innovation squared of the stance's compressed measurement,
linearized at the predicted prior, ``NIS = nu^T S^-1 nu`` (``chi^2`` with as many degrees of
freedom as rows under "same ground"). Above ``change_quantile`` of that ``chi^2`` the ground is
declared changed: its block of the prior is reset to the population prior (``prior_*``), its
cross-covariances dropped, and the stance is fitted from there.

Tendon schedules (``robot_guards``):

* paper (``False``): the leg's rest length is ``l`` while the touch sensor is on (the stance mode)
  and ``l - p`` in flight; the stance ends at the leg-length guard, which the touch-off edge
  brackets.
* robot (``True``): the tendon is released at the touch onset and retracted ``liftoff_delay_s``
  later, whatever the contact does. With the paper's physics the contact ends with the
  retraction (the simulator's ``robot_guards``); a touch-off edge that does not bracket the
  retraction means a physics with contact and tendon as separate modes, which this estimator
  does not model yet: it reports the stance as skipped rather than fit the wrong model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hasta_ctrl.params import LegParams, RobotParams

__all__ = [
    "EstimatorConfig",
    "StanceEstimate",
    "EstimateResult",
    "GroundEstimator",
    "estimate",
    "ESTIMATE_COLUMNS",
]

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


@dataclass(frozen=True)
class EstimatorConfig:
    """Settings of :class:`GroundEstimator` (SI units).

    ``k_l, d_l, E_in``: the known leg. ``robot_guards``: the robot's tendon schedule (see the
    module docstring). ``noise_m``: standard deviation of ``leg_compression_m``.
    ``prior_k_g, prior_d_g`` and ``prior_log_sd_k, prior_log_sd_d``: the population prior of the
    ground (median and standard deviation of its log), used at the start and after a detected
    change; the defaults cover the paper's grid (2400-5400 N/m, 15-75 N s/m) within about two
    standard deviations. ``walk_k, walk_d``: random-walk intensity of ``log k_g``, ``log d_g``
    [1/sqrt(s)]. ``velocity_noise_mps``: process noise added to ``v_b`` and ``v_t`` once per hop.
    ``change_quantile``: the innovation test's quantile (1 - false-alarm rate per stance).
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
        ):
            v = getattr(self, name)
            if (
                isinstance(v, bool)
                or not isinstance(v, int | float)
                or not math.isfinite(v)
                or v <= 0
            ):
                raise ValueError(f"EstimatorConfig.{name} must be a positive number, got {v!r}")
        for name in ("walk_k", "walk_d", "velocity_noise_mps"):
            v = getattr(self, name)
            if (
                isinstance(v, bool)
                or not isinstance(v, int | float)
                or not math.isfinite(v)
                or v < 0
            ):
                raise ValueError(f"EstimatorConfig.{name} must be a non-negative number, got {v!r}")
        if not isinstance(self.robot_guards, bool):
            raise ValueError(
                f"EstimatorConfig.robot_guards must be True or False, got {self.robot_guards!r}"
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


@dataclass(frozen=True)
class StanceEstimate:
    """The ground estimate after one stance (the per-hop summary).

    ``hop``: stance count in this log (0 = first processed); ``t_s``: time the estimate became
    available (the sample that ended the stance episode) [s]; ``k_g`` [N/m], ``d_g`` [N s/m]:
    posterior medians ``exp(mean of log)``; ``k_g_sd, d_g_sd``: standard deviations in the same
    units (delta method, ``value * sd of log``); ``log_mean``, ``log_cov``: the Gaussian posterior
    of ``(log k_g, log d_g)``; ``t_touchdown_s``, ``t_stance_end_s``: the estimated touchdown
    and end of the episode; ``samples``: compression samples used; ``residual_rms_m``: RMS of
    the compression residuals at the estimate (about ``noise_m`` when the model fits; much more
    means a wrong leg, schedule or physics); ``nis``: the innovation statistic, ``change``:
    whether the test declared a new ground; ``status``: ``ok``, or why the stance was skipped.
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


class _Model:
    """The exact mode solutions the filter needs, from the CasADi model (built once)."""

    def __init__(self, cfg: EstimatorConfig):
        from hasta_ctrl.model import affine_matrices
        from hasta_ctrl.sim.modal import FlightBasis

        r = cfg.robot
        self.l = r.l
        self.p = cfg.precompression_m
        self.noise_m = cfg.noise_m

        def theta(k_g, d_g, l=r.l, e_in=cfg.E_in):
            return [r.m_b, r.m_t, l, r.g, cfg.k_l, cfg.d_l, k_g, d_g, e_in]

        # The stance matrix is affine in (k_g, d_g): A = A0 + k_g A_k + d_g A_d (checked).
        th = np.array([theta(0.0, 0.0), theta(1.0, 0.0), theta(0.0, 1.0), theta(3e3, 40.0)])
        A_f, b_f, A_s, b_s = affine_matrices(th)
        self.A0, self.Ak, self.Ad = A_s[0], A_s[1] - A_s[0], A_s[2] - A_s[0]
        self.b_s = b_s[0]
        if not (
            np.allclose(A_s[3], self.A0 + 3e3 * self.Ak + 40.0 * self.Ad, rtol=1e-12, atol=1e-9)
            and np.allclose(b_s, b_s[0], rtol=0, atol=0)
        ):  # pragma: no cover - a guard on future model edits
            raise AssertionError("the stance mode is not affine in (k_g, d_g) with a fixed b")
        self.basis = FlightBasis(A_f[:1], b_f[:1], np.array([r.m_b]), np.array([r.m_t]))
        if not self.basis.ok[0]:
            raise ValueError(f"the flight mode cannot be solved: {self.basis.reason[0]}")
        self._flight_cache: dict = {}
        fb = self.basis  # the lean flight form's constants (see _FlightPhase)
        self.fl_T, self.fl_Tinv = fb.T[0], fb.Tinv[0]
        self.fl_a, self.fl_q_eq = float(fb.a_cm[0]), fb.q_eq[0]
        self.fl_lam, self.fl_W, self.fl_Vinv = fb.lam[0], fb.W[0], fb.Vinv_rel[0]

    def stance(self, log_k, log_d, z0) -> _StancePhase:
        """The exact stance from ``z0`` (n, 4) on the grounds ``exp(log_k), exp(log_d)``."""
        # rows on the first row's ground (the state perturbations of a Jacobian) share its
        # eigendecomposition
        same = (log_k == log_k[0]) & (log_d == log_d[0])
        rows = np.where(same, 0, np.cumsum(~same))
        pick = np.concatenate([[0], np.flatnonzero(~same)])
        kg = np.exp(log_k[pick])[:, None, None]
        dg = np.exp(log_d[pick])[:, None, None]
        A = self.A0[None] + kg * self.Ak[None] + dg * self.Ad[None]
        return _StancePhase(A, self.b_s, z0, rows)

    def flight(self, z: np.ndarray) -> _FlightPhase:
        """The exact flight from states ``z`` (n, 4), in a lean form of the same closed form."""
        return _FlightPhase(self, z)

    def flight_start(self, z: np.ndarray):
        return self.basis.start(np.zeros(len(z), dtype=int), z)

    def uniform_flight(self, s: np.ndarray):
        """For offsets ``s = 0, dt, 2 dt, ...`` (no gap): the leg length's affine part and the
        SVD compression ``(U, S V^T)`` of the whitened flight rows, cached per ``(dt, N)``;
        ``None`` for any other offsets."""
        n = len(s)
        if n < 2 or s[0] != 0.0:
            return None
        dt = float(s[1])
        if not dt > 0 or np.max(np.abs(s - dt * np.arange(n))) > 1e-9:
            return None
        key = (round(dt, 12), n)
        hit = self._flight_cache.get(key)
        if hit is None:
            if len(self._flight_cache) > 256:
                self._flight_cache.clear()
            Phi, gamma = self.flight_linear(dt * np.arange(n))
            H = -(Phi[:, 0, :] - Phi[:, 2, :]) / self.noise_m
            U, S, Vt = np.linalg.svd(H, full_matrices=False)
            keep = S > S[0] * 1e-10
            hit = (gamma[:, 0] - gamma[:, 2], U[:, keep], S[keep, None] * Vt[keep])
            self._flight_cache[key] = hit
        return hit

    def flight_linear(self, s: np.ndarray):
        """``(Phi, gamma)`` of the flight over offsets ``s`` (N,): ``z(s) = Phi z0 + gamma``,
        shapes ``(N, 4, 4)`` and ``(N, 4)``."""
        s = np.asarray(s, dtype=float)
        # gamma(s) = z(s) from z0 = 0; column j of Phi(s) = z(s) from e_j minus gamma(s); the
        # lean form is linear in z0, so both come from its terms evaluated once
        T, Tinv, a = self.fl_T, self.fl_Tinv, self.fl_a
        gamma_modes = -self.fl_q_eq @ self.fl_Vinv.T  # modes of z0 = 0 (y0 = 0)
        e = np.expm1(self.fl_lam[None, :] * s[:, None])  # (N, modes)
        poly = (0.5 * a * s * s)[:, None] * Tinv[:, 0] + (a * s)[:, None] * Tinv[:, 1]
        gamma = poly + ((gamma_modes[None, :] * e) @ self.fl_W.T).real
        # d z(s) / d z0 = I + Tinv_0 (d v_cm / d z0) s + Re W diag(e) Vinv T[2:]
        G = self.fl_Vinv @ T[2:]  # (modes, 4): d gamma / d z0
        Phi = np.eye(4)[None] + s[:, None, None] * (Tinv[:, 0][:, None] * T[1][None, :])[None]
        Phi = Phi + np.einsum("im,nm,mj->nij", self.fl_W, e, G).real
        return Phi, gamma


class _FlightPhase:
    """The flight solution of :class:`hasta_ctrl.sim.modal.FlightBasis` written from its start
    state: with ``y = T z`` (centre of mass and leg) and the leg modes ``gamma = V^-1 (q - q_eq)``,
    ``z(s) = z0 + Tinv_0 (v_cm s + a s^2 / 2) + Tinv_1 a s + Re W (gamma (exp(lam s) - 1))``,
    exact at ``s = 0`` and a handful of array operations per evaluation."""

    def __init__(self, m: _Model, z0: np.ndarray):
        self.m = m
        self.z0 = z0
        y0 = z0 @ m.fl_T.T
        self.v_cm = y0[:, 1]
        self.gamma = (y0[:, 2:] - m.fl_q_eq) @ m.fl_Vinv.T  # (n, modes)

    def state(self, s: np.ndarray) -> np.ndarray:
        m = self.m
        poly = (self.v_cm * s + 0.5 * m.fl_a * s * s)[:, None] * m.fl_Tinv[:, 0]
        poly = poly + (m.fl_a * s)[:, None] * m.fl_Tinv[:, 1]
        modal = ((self.gamma * np.expm1(m.fl_lam * s[:, None])) @ m.fl_W.T).real
        return self.z0 + poly + modal

    def values(self, w: np.ndarray, offset: float, s: np.ndarray) -> np.ndarray:
        """``w . z(s) + offset`` at times ``s`` (n, k)."""
        m = self.m
        w0, w1 = w @ m.fl_Tinv[:, 0], w @ m.fl_Tinv[:, 1]
        a = self.gamma * (w @ m.fl_W)[None, :]  # (n, modes)
        e = np.expm1(m.fl_lam[None, None, :] * s[:, :, None])
        poly = (self.v_cm[:, None] * s + 0.5 * m.fl_a * s * s) * w0 + m.fl_a * s * w1
        return (self.z0 @ w + offset)[:, None] + poly + (e * a[:, None, :]).real.sum(axis=2)


class _StancePhase:
    """``z(s) = z_eq + Re V diag(exp(lam s)) V^-1 (z0 - z_eq)`` for a batch of stance matrices
    (the same closed form as :class:`hasta_ctrl.sim.modal.StanceBasis`, without its batch
    bookkeeping: the filter evaluates a handful of nearby grounds many times per stance).
    ``ok`` flags rows that are finite and decaying."""

    def __init__(self, A: np.ndarray, b: np.ndarray, z0: np.ndarray, rows: np.ndarray):
        """``A`` (g, 4, 4) distinct stance matrices, ``rows`` (n,) the matrix of each start
        state ``z0`` (n, 4)."""
        n = len(z0)
        with np.errstate(all="ignore"):
            try:
                lam, V = np.linalg.eig(A)
                z_eq = -np.linalg.solve(A, np.broadcast_to(b, (len(A), 4))[..., None])[..., 0]
                Vinv = np.linalg.inv(V)
                self.lam, self.z_eq = lam[rows], z_eq[rows]
                gamma = np.einsum("nij,nj->ni", Vinv[rows], (z0 - self.z_eq).astype(complex))
                V = V[rows]
            except np.linalg.LinAlgError:
                self.lam = np.full((n, 4), np.nan + 0j)
                self.z_eq = np.full((n, 4), np.nan)
                V = np.full((n, 4, 4), np.nan + 0j)
                gamma = np.full((n, 4), np.nan + 0j)
            self.C = V * gamma[:, None, :]  # column i: V_i gamma_i
        self.ok = (
            np.isfinite(self.C).all(axis=(1, 2))
            & np.isfinite(self.z_eq).all(axis=1)
            & (self.lam.real < 0).all(axis=1)
        )
        # A conjugate pair contributes 2 Re(a e^{lam s}) of its upper member: fold the pairs
        # (half the exponentials in values()).
        weight = np.where(self.lam.imag > 0, 2.0, np.where(self.lam.imag < 0, 0.0, 1.0))
        order = np.argsort(weight == 0, axis=1, kind="stable")
        m = max(int((weight > 0).sum(axis=1).max()), 1)
        rows = np.arange(len(weight))[:, None]
        self._order, self._w = order[:, :m], weight[rows, order[:, :m]]
        self._lam = self.lam[rows, self._order]

    def state(self, s: np.ndarray) -> np.ndarray:
        e = np.exp(self.lam * s[:, None])
        return self.z_eq + np.einsum("nij,nj->ni", self.C, e).real

    def values(self, w: np.ndarray, offset: float, s: np.ndarray) -> np.ndarray:
        """``w . z(s) + offset`` at times ``s`` (n, k)."""
        a = w @ self.C  # (n, 4): the functional's modal coefficients
        a = a[np.arange(len(a))[:, None], self._order] * self._w
        e = np.exp(self._lam[:, None, :] * s[:, :, None])
        return (self.z_eq @ w + offset)[:, None] + (e * a[:, None, :]).real.sum(axis=2)


@dataclass
class _Episode:
    t_a: float  # last flight sample before the touch onset
    t_b: float  # the touch onset sample
    t: list = field(default_factory=list)  # samples with a compression, inside the episode
    c: list = field(default_factory=list)
    t_last_touch: float = math.nan
    t_off: float = math.nan  # first sample with touch off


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
        self._m = _Model(config)
        self._phase = "wait"  # "wait" (no flight sample yet), "flight", "contact", "tail"
        self._t_prev = -math.inf
        self._flight_t: list = []
        self._flight_c: list = []
        self._t_last_flight = math.nan
        self._episode: _Episode | None = None
        self._x: np.ndarray | None = None  # belief at self._t_ref
        self._P: np.ndarray | None = None
        self._t_ref = math.nan
        self._t_walk = math.nan
        self._hop = 0
        self._keep_ground = None
        self._thresholds: dict = {}
        self.estimates: list = []

    # ----------------------------------------------------------------- streaming
    def set_leg(self, *, k_l: float | None = None, d_l: float | None = None, E_in=None) -> None:
        """Change the known leg (the selector moved the bellows). It applies to every phase
        processed from now on, including the flight in progress: call it while the toe is in the
        air, after the :meth:`update` that returned the last stance's summary (that stance was
        processed with the old leg); the stiffness is taken constant over a hop."""
        import dataclasses

        changes = {k: v for k, v in (("k_l", k_l), ("d_l", d_l), ("E_in", E_in)) if v is not None}
        self.config = dataclasses.replace(self.config, **changes)
        self._m = _Model(self.config)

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

    def _flight_add(self, t, c):
        self._t_last_flight = t
        if c == c:
            self._flight_t.append(t)
            self._flight_c.append(c)

    def _episode_add(self, t, c, touch):
        ep = self._episode
        if touch:
            ep.t_last_touch = t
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
        if status != "ok":
            return self._skip(ep, t_close, status, x, P)
        with np.errstate(all="ignore"):  # wild trial points are rejected, not reported
            fit = self._stance_update(x, P, ep, t_close)
        if fit is None:
            return self._skip(ep, t_close, "the stance fit did not converge", x, P)
        (x_post, P_post, z_c, J_c, nis, change, iters, t_td, t_end, rms_m) = fit
        # propagate the posterior to the first sample after the episode (EKF)
        self._x = np.concatenate([z_c, x_post[4:]])
        self._P = J_c @ P_post @ J_c.T
        self._P = 0.5 * (self._P + self._P.T)
        self._t_ref = t_close
        return self._summary(
            ep, t_close, x_post, P_post, nis, change, iters, t_td, t_end, "ok", rms_m
        )

    def _flight_predict(self, x, P, t_from: float, t_to: float):
        """filterpy ``predict`` with the exact flight transition from ``t_from`` to ``t_to``,
        plus the process noise (:meth:`_walk`)."""
        from filterpy.kalman import predict

        Phi, gamma = self._m.flight_linear(np.array([t_to - t_from]))
        F = np.eye(6)
        F[:4, :4] = Phi[0]
        u = np.zeros(6)
        u[:4] = gamma[0]
        return predict(x, P, F=F, Q=self._walk(t_to), u=u, B=np.eye(6))

    def _walk(self, t: float) -> np.ndarray:
        cfg = self.config
        elapsed = 0.0 if not math.isfinite(self._t_walk) else max(t - self._t_walk, 0.0)
        self._t_walk = t
        Q = np.zeros((6, 6))
        Q[1, 1] = Q[3, 3] = cfg.velocity_noise_mps**2
        Q[4, 4] = cfg.walk_k**2 * elapsed
        Q[5, 5] = cfg.walk_d**2 * elapsed
        return Q

    def _population_prior(self):
        cfg = self.config
        mean = np.array([math.log(cfg.prior_k_g), math.log(cfg.prior_d_g)])
        cov = np.diag([cfg.prior_log_sd_k**2, cfg.prior_log_sd_d**2])
        return mean, cov

    def _initial_belief(self, ep: _Episode, flight_c):
        """A broad prior at the last flight sample ``t_a`` before the first touchdown: toe near
        the ground (touchdown inside the touch interval for the prior touchdown speed), falling
        at 0.6 +- 0.4 m/s, leg length from the last flight sample, leg nearly at rest."""
        cfg = self.config
        dt = ep.t_b - ep.t_a if math.isfinite(ep.t_a) else 1e-3
        c_a = flight_c[-1] if flight_c else self._m.p
        v0, v_sd = -0.6, 0.4
        # independent components u = [x_t, v_t, q, q'] -> z = [x_t + q, v_t + q', x_t, v_t]
        mu_u = np.array([-v0 * dt / 2, v0, self._m.l - c_a, 0.0])
        sd_u = np.array([abs(v0) * dt, v_sd, cfg.noise_m, 0.05])
        T = np.array([[1, 0, 1, 0], [0, 1, 0, 1], [1, 0, 0, 0], [0, 1, 0, 0]], dtype=float)
        x = np.zeros(6)
        P = np.zeros((6, 6))
        x[:4] = T @ mu_u
        P[:4, :4] = T @ np.diag(sd_u**2) @ T.T
        x[4:], P[4:, 4:] = self._keep_ground or self._population_prior()
        self._t_walk = ep.t_a
        return x, P

    def _flight_update(self, x, P, t_ref, flight_t, flight_c):
        """All samples of one flight as one linear measurement of the state at ``t_ref``,
        compressed by an SVD (exact) and applied with filterpy's ``update``."""
        from filterpy.kalman import update

        if not flight_t:
            return x, P
        m = self._m
        s = np.asarray(flight_t) - t_ref
        sigma = self.config.noise_m
        uniform = m.uniform_flight(s)
        if uniform is not None:  # the usual case: no gap; the compression is cached per length
            q_gamma, U, Hc = uniform
            z = U.T @ ((np.asarray(flight_c) - (m.l - q_gamma)) / sigma)
        else:
            Phi, gamma = m.flight_linear(s)
            H = -(Phi[:, 0, :] - Phi[:, 2, :]) / sigma  # leg length rows
            y = (np.asarray(flight_c) - (m.l - (gamma[:, 0] - gamma[:, 2]))) / sigma
            z, Hc = _compress(y, H)
        if z.size == 0:
            return x, P
        H6 = np.zeros((len(z), 6))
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
        self._x, self._P = None, None
        self._keep_ground = (x[4:].copy(), P[4:, 4:].copy())
        return self._summary(ep, t_close, x, P, math.nan, False, 0, math.nan, math.nan, status)

    def _summary(self, ep, t_close, x, P, nis, change, iters, t_td, t_end, status, rms_m=math.nan):
        lm = (float(x[4]), float(x[5]))
        lc = ((float(P[4, 4]), float(P[4, 5])), (float(P[5, 4]), float(P[5, 5])))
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

    # ----------------------------------------------------------------- the stance map
    def _stance_map(self, W: np.ndarray, ep: _Episode, ts: np.ndarray, t_close: float):
        """The exact hybrid map for each row of ``W`` (m, 6): predicted compressions at ``ts``,
        touchdown time, episode end time, and the state at ``t_close``."""
        with np.errstate(all="ignore"):  # a wild trial point gives NaN, rejected by `ok`
            return self._stance_map_unchecked(W, ep, ts, t_close)

    def _stance_map_unchecked(self, W, ep, ts, t_close):
        m = self._m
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

    def _stance_update(self, x0, P0, ep: _Episode, t_close):
        cfg = self.config
        ts = np.asarray(ep.t)
        cs = np.asarray(ep.c)
        sig_td = max(ep.t_b - ep.t_a, 1e-9) / _SQRT12
        y = [cs / cfg.noise_m, np.array([0.5 * (ep.t_a + ep.t_b) / sig_td])]
        scale = [np.full(len(cs), 1.0 / cfg.noise_m), np.array([1.0 / sig_td])]
        paper = not cfg.robot_guards
        if paper:
            sig_lo = max(ep.t_off - ep.t_last_touch, 1e-9) / _SQRT12
            y.append(np.array([0.5 * (ep.t_last_touch + ep.t_off) / sig_lo]))
            scale.append(np.array([1.0 / sig_lo]))
        y = np.concatenate(y)
        scale = np.concatenate(scale)
        steps = np.array([1e-7, 1e-6, 1e-7, 1e-6, 1e-6, 1e-6])
        linear = np.array([1e-4, 1e-3, 1e-4, 1e-3, 1e-3, 1e-3])  # m, m/s, m, m/s, log, log

        n_c = len(cs)

        def extrapolate(ev, step):
            """The map at ``x + step`` from its linearization at ``x``."""
            h, Hj, z_c, G, tau_td, tau_end = ev
            dh = Hj @ step
            tau_td = tau_td + dh[n_c] / scale[n_c]
            tau_end = (
                tau_end + dh[n_c + 1] / scale[n_c + 1] if paper else tau_td + (tau_end - ev[4])
            )
            return h + dh, Hj, z_c + G[:4] @ step, G, tau_td, tau_end

        def evaluate(xi):
            """The map at ``xi`` and its Jacobians (forward differences, one batch)."""
            W = np.vstack([xi, xi + np.diag(steps)])
            c, tau_td, tau_end, z_c, ok = self._stance_map(W, ep, ts, t_close)
            pred = [c, tau_td[:, None]] + ([tau_end[:, None]] if paper else [])
            h = np.concatenate(pred, axis=1) * scale[None, :]
            if not ok.all():
                return None
            Hj = ((h[1:7] - h[0]) / steps[:, None]).T
            G = np.eye(6)  # d[z_c, log k_g, log d_g] / dw
            G[:4, :] = ((z_c[1:7] - z_c[0]) / steps[:, None]).T
            return h[0], Hj, z_c[0], G, tau_td[0], tau_end[0]

        def cost(xi, hi, x0_, P0inv):
            d = xi - x0_
            r = y - hi
            return float(d @ P0inv() @ d + r @ r)

        def run(x0_, P0_, start, test=False):
            """Iterated EKF from the prior ``(x0_, P0_)``, starting the iterations at
            ``start``; returns ``(x, P, evaluation, nis, iterations, dof, map_cost)``, or with
            ``test`` ``("change", nis)`` as soon as the first linearization's innovation fails
            the change test (no point iterating towards the old ground)."""
            from filterpy.kalman import update

            P0inv = _Lazy(lambda: np.linalg.pinv(P0_, hermitian=True))
            xi = start.copy()
            ev = evaluate(xi)
            if ev is None:
                return None
            J = _Lazy(lambda x=xi, h=ev[0]: cost(x, h, x0_, P0inv))  # only to halve a step
            nis, P_new, dof = math.nan, None, 0
            iterations = 0
            while iterations < cfg.max_iterations:
                iterations += 1
                h, Hj, *_ = ev
                z, Hc = _compress(y - h + Hj @ xi, Hj)
                dof = len(z)
                nu = z - Hc @ x0_
                S = Hc @ P0_ @ Hc.T + np.eye(dof)
                if iterations == 1:  # the innovation of the linearization at the prior
                    nis = float(nu @ np.linalg.solve(S, nu))
                    if test and nis > self._threshold(dof):
                        return ("change", nis)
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
                    ev_new = evaluate(xi + step)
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
            +-1 sd in the touchdown speed; one batched evaluation of the map, no Jacobian),
            then the prior mean and points one standard deviation away in the ground, tried
            only if the first fit is a wrong minimum."""
            sd = np.sqrt(np.diag(P0_))
            out = [x0_]
            for a, b in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
                out.append(x0_ + np.array([0, 0, 0, 0, a * sd[4], b * sd[5]]))
            speeds = (-1.0, 0.0, 1.0) if sd[3] > 0.1 else (0.0,)
            if len(speeds) > 1:  # the first stance: the touchdown speed is barely known
                for a in (-1, 1):
                    out.append(x0_ + a * sd[3] * np.array([0, 1, 0, 1, 0, 0]))
            g = np.linspace(-2.0, 2.0, 5)
            grid = np.array([(a, b, v) for a in g for b in g for v in speeds])
            W = np.repeat(x0_[None, :], len(grid), axis=0)
            W[:, 4] += grid[:, 0] * sd[4]
            W[:, 5] += grid[:, 1] * sd[5]
            W[:, 1] += grid[:, 2] * sd[3]
            W[:, 3] += grid[:, 2] * sd[3]
            c, tau_td, tau_end, _, ok = self._stance_map(W, ep, ts, t_close)
            pred = [c, tau_td[:, None]] + ([tau_end[:, None]] if paper else [])
            r = y[None, :] - np.concatenate(pred, axis=1) * scale[None, :]
            d = W - x0_[None, :]
            Pinv = np.linalg.pinv(P0_, hermitian=True)
            J = np.where(ok, np.einsum("ni,ij,nj->n", d, Pinv, d) + (r * r).sum(axis=1), np.inf)
            if np.isfinite(J).any():
                out.insert(0, W[int(np.argmin(J))])
            return out

        # a broad prior (the first stance, or after a skipped one): grid start, no change test
        first = P0[4, 4] >= self._population_prior()[1][0, 0] * 0.99 or P0[3, 3] > 0.01
        res = best_of(x0, P0, starts_for(x0, P0)) if first else run(x0, P0, x0, test=True)
        change = res is not None and isinstance(res[0], str)
        nis = res[1] if change else (res[3] if res is not None else math.nan)
        if (res is None and not first) or change:
            x1, P1 = x0.copy(), P0.copy()
            x1[4:], P1[4:, 4:] = self._population_prior()
            P1[4:, :4] = 0.0
            P1[:4, 4:] = 0.0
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


def estimate(log, config: EstimatorConfig) -> EstimateResult:
    """Run the estimator over a whole log (a :class:`hasta_ctrl.sensorlog.SensorLog`, or
    anything with arrays ``t_s``, ``touch``, ``leg_compression_m``): the same numbers as feeding
    its samples to :meth:`GroundEstimator.update` one by one."""
    est = GroundEstimator(config)
    for t, touch, c in zip(
        np.asarray(log.t_s, dtype=float).tolist(),
        np.asarray(log.touch, dtype=float).tolist(),
        np.asarray(log.leg_compression_m, dtype=float).tolist(),
        strict=True,
    ):
        est.update((t, None if touch != touch else touch > 0.5, c))
    return EstimateResult(stances=list(est.estimates), config=config)
