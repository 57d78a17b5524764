"""Fit one ground-emulator calibration trial: a weight released on the plate, oscillating freely.

Physics (docs/model.md, "The ground emulator"; paper Sec. III-B). The plate with the weight
``m_w`` on it obeys ``m_w r'' = -k_g (r - r0) - d_g r' - m_w g`` about the unloaded plate position
``r0``, so it rests at ``r0 - g/alpha`` and, released, moves as

    r(t) = A exp(-beta (t - t0)) cos(omega_d (t - t0) + phi) + offset,
    alpha = k_g / m_w,  beta = d_g / (2 m_w),  omega_d = sqrt(alpha - beta^2),

which is the paper's ``A exp(-beta t) cos(sqrt(alpha - beta^2) t + phi) - g/alpha`` written in
the marker's frame. The marker's vertical origin is arbitrary, so ``offset`` is fitted, unless
the caller gives the unloaded plate position ``y0`` in which case ``offset = y0 - g/alpha`` and
the static sag informs ``alpha`` too. ``t0`` is the time of the first fitted sample.

Units: the track's ``y`` values are multiplied by ``length_scale`` (metres per track unit;
1.0 when Tracker was calibrated in metres, 0.001 for millimetres). ``y`` must point up (Tracker's
default axes). Every result (``A``, ``offset``, ``noise``) is in metres and SI units.

Segmentation: the release is found as the bottom of the push (the end of the pushed-down hold,
where the free motion starts); the fit ends where the fitted envelope ``|A| exp(-beta t)``
has decayed to ``end_factor`` times the noise (estimated from the fit's own residuals), but not
before 1.5 damped periods (or the end of the track).
Dropped frames (NaN) are left out of the residuals, never interpolated.

Errors: :class:`OscillationFitError` (a ``ValueError``) names the trial and the reason.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

__all__ = [
    "OscillationFitError",
    "OscillationFit",
    "fit_oscillation",
    "fit_tracker_trial",
    "oscillation_model",
    "simulate_release",
    "G",
]

G = 9.81
"""Gravitational acceleration [m/s^2] (Table I)."""

_PARAMS = ("A", "alpha", "beta", "phi", "offset")


class OscillationFitError(ValueError):
    """A trial whose free oscillation cannot be found or fitted; the message names the trial."""


@dataclass(frozen=True)
class OscillationFit:
    """The fitted free oscillation of one trial (SI units; see the module docstring).

    ``stderr`` and ``ci95`` map each of ``A, alpha, beta, phi, offset, k_g, d_g`` to its
    standard error and 95 % interval (t distribution, ``n_samples - n_params`` degrees of
    freedom) from the fit's Jacobian, ``cov = s^2 (J^T J)^-1``. With a known ``y0`` the offset
    is derived, not fitted (``offset_fitted`` is False). ``noise`` is the residual RMS [m].
    """

    trial: str
    m_w: float
    A: float
    alpha: float
    beta: float
    phi: float
    offset: float
    k_g: float
    d_g: float
    r2: float
    stderr: dict
    ci95: dict
    n_samples: int
    t_release: float
    t_start: float
    t_end: float
    noise: float
    offset_fitted: bool = True

    @property
    def omega_d(self) -> float:
        """Damped angular frequency [rad/s]."""
        return math.sqrt(self.alpha - self.beta**2)

    @property
    def zeta(self) -> float:
        """Damping ratio d_g / (2 sqrt(k_g m_w))."""
        return self.beta / math.sqrt(self.alpha)

    def predict(self, t) -> np.ndarray:
        """The fitted model's position [m] at times ``t`` [s]."""
        return oscillation_model(
            np.asarray(t, float) - self.t_start,
            self.A,
            self.omega_d,
            self.beta,
            self.phi,
            self.offset,
        )

    def to_dict(self) -> dict:
        """A flat dict (``k_g_se``, ``k_g_ci95_lo`` ...) for tables."""
        out = {k: v for k, v in asdict(self).items() if k not in ("stderr", "ci95")}
        for name in (*_PARAMS, "k_g", "d_g"):
            out[f"{name}_se"] = self.stderr[name]
            out[f"{name}_ci95_lo"], out[f"{name}_ci95_hi"] = self.ci95[name]
        out["zeta"] = self.zeta
        return out


def oscillation_model(tau, A, omega_d, beta, phi, offset) -> np.ndarray:
    """``A exp(-beta tau) cos(omega_d tau + phi) + offset``."""
    return A * np.exp(-beta * tau) * np.cos(omega_d * tau + phi) + offset


def _fail(trial: str, reason: str) -> OscillationFitError:
    return OscillationFitError(f"trial {trial}: {reason}")


def _running_median(y: np.ndarray, half: int = 2) -> np.ndarray:
    n = y.size
    if n < 2 * half + 1:
        return y.copy()
    pad = np.pad(y, half, mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(pad, 2 * half + 1)
    return np.median(windows, axis=1)


def _noise_estimate(y: np.ndarray) -> float:
    """Noise std from the third differences (robust MAD; exact for white noise on still parts)."""
    d3 = np.diff(y, 3)
    if d3.size == 0:
        return float("nan")
    mad = np.median(np.abs(d3 - np.median(d3)))
    return float(1.4826 * mad / math.sqrt(20.0))


def _initial_guess(t, y, s, trial, sigma0, c0):
    """Start values (A, omega_d, beta, phi) from the first swing and the zero crossings."""
    ys = _running_median(y)
    tau = t - t[s]
    depth = c0 - y[s]
    post = ys[s:]
    i_pk = s + int(np.argmax(post))
    overshoot = ys[i_pk] - c0
    if overshoot < 3 * sigma0 or i_pk == s:
        raise _fail(
            trial,
            f"overdamped or no oscillation: no overshoot above the noise after the release "
            f"(overshoot {overshoot * 1e3:.3g} mm, noise {sigma0 * 1e3:.3g} mm)",
        )
    omega = math.pi / tau[i_pk]
    # refine the frequency from zero crossings while the motion is well above the noise
    z = ys[s:] - c0
    sign = np.sign(z)
    idx = np.flatnonzero((sign[1:] != sign[:-1]) & (sign[1:] != 0))
    if idx.size >= 3:
        tz = tau[s:]
        tc = tz[idx] - z[idx] * (tz[idx + 1] - tz[idx]) / (z[idx + 1] - z[idx])
        # keep crossings separated by at least a quarter of the first-swing estimate
        keep = [tc[0]]
        for c in tc[1:]:
            if c - keep[-1] > 0.5 * math.pi / omega:
                keep.append(c)
        keep = np.asarray(keep[:12])
        if keep.size >= 3:
            half = np.median(np.diff(keep))
            if 0.5 < (math.pi / half) / omega < 2.0:
                omega = math.pi / half
    ratio = max(overshoot, 1e-12) / max(depth, 1e-12)
    beta = -math.log(min(ratio, 0.999)) * omega / math.pi
    beta = float(np.clip(beta, 1e-3 * omega, 2.0 * omega))
    phi = math.pi - math.atan(beta / omega)
    A = depth / abs(math.cos(phi))
    return A, omega, beta, phi


def _find_release(t: np.ndarray, y: np.ndarray, trial: str, sigma0: float, c0: float) -> int:
    ys = _running_median(y)
    i_min = int(np.argmin(ys))
    depth = c0 - ys[i_min]
    span = float(np.max(ys) - ys[i_min])
    if span > 10 * sigma0 and depth < 0.25 * span:
        raise _fail(
            trial,
            f"too few samples: the track ends {float(t[-1] - t[i_min]):.3g} s after the lowest "
            "point, before the motion settles (tracking lost after the release?)",
        )
    if not depth > 10 * sigma0:
        raise _fail(
            trial,
            f"no oscillation: the push ({depth * 1e3:.3g} mm below the final position) is not "
            f"clearly above the noise ({sigma0 * 1e3:.3g} mm)",
        )
    above = np.flatnonzero(ys[i_min:] > ys[i_min] + 0.5 * depth)
    if above.size == 0:
        raise _fail(trial, "no release found: the marker never rises back after the push")
    k_rise = i_min + int(above[0])
    k = k_rise
    while k > i_min and ys[k - 1] < ys[k]:
        k -= 1
    # start where the free motion has clearly left the hold (a hand trembling during the hold
    # would otherwise pull the start back into it); the few samples skipped carry little
    h = min(max(3 * sigma0, 0.05 * depth), 0.2 * depth)
    return k + int(np.argmax(ys[k : k_rise + 1] > ys[k] + h))


def fit_oscillation(
    t,
    y,
    m_w: float,
    *,
    trial: str = "trial",
    y0: float | None = None,
    length_scale: float = 1.0,
    g: float = G,
    end_factor: float = 3.0,
    min_samples: int = 20,
) -> OscillationFit:
    """Find the free oscillation in a marker track and fit the damped-oscillator model.

    Parameters
    ----------
    t, y : array_like
        Time [s] and the marker's vertical position [track units, up positive]; NaN rows
        (dropped frames) are omitted.
    m_w : float
        The weight on the plate [kg].
    trial : str
        A name for error messages (e.g. the file name).
    y0 : float, optional
        The unloaded plate position in the marker's frame [track units]. Given, the offset is
        ``y0 - g/alpha`` instead of a free parameter.
    length_scale : float
        Metres per track unit (1.0 for a track calibrated in metres).
    end_factor : float
        The fit ends where the fitted envelope falls to ``end_factor`` times the noise.
    min_samples : int
        Fewer valid samples in the free oscillation raise :class:`OscillationFitError`.
    """
    from scipy.optimize import least_squares
    from scipy.special import stdtrit

    if not (math.isfinite(m_w) and m_w > 0):
        raise _fail(trial, f"weight m_w must be positive, got {m_w!r}")
    if not (math.isfinite(length_scale) and length_scale > 0):
        raise _fail(trial, f"length_scale must be positive, got {length_scale!r}")
    t = np.asarray(t, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    if t.shape != y.shape:
        raise _fail(trial, f"t and y differ in length ({t.size} vs {y.size})")
    ok = np.isfinite(t) & np.isfinite(y)
    t, y = t[ok], y[ok] * length_scale
    if t.size < min_samples:
        raise _fail(trial, f"too few samples: {t.size} valid, need at least {min_samples}")
    order = np.argsort(t, kind="stable")
    t, y = t[order], y[order]
    r0 = None if y0 is None else float(y0) * length_scale

    sigma0 = max(_noise_estimate(y), 1e-9 * max(np.ptp(y), 1e-300))
    n_tail = max(int(0.15 * t.size), 5)
    c0 = float(np.median(y[-n_tail:]))
    s = _find_release(t, y, trial, sigma0, c0)
    if t.size - s < min_samples:
        raise _fail(
            trial,
            f"too few samples: {t.size - s} valid after the release, need at least {min_samples}",
        )
    A0, w0, b0, p0 = _initial_guess(t, y, s, trial, sigma0, c0)
    tau_all = t[s:] - t[s]
    y_all = y[s:]

    def window_end(A, omega, beta, sigma):
        if beta <= 0:
            return y_all.size
        tau_e = math.log(max(abs(A) / (end_factor * sigma), 1.0)) / beta
        # at least 1.5 periods: a heavily damped swing decays below the envelope's threshold
        # before its first overshoot has settled
        tau_e = max(tau_e, 3 * math.pi / abs(omega))
        return int(np.searchsorted(tau_all, tau_e, side="right"))

    known = r0 is not None

    def unpack(p):
        if known:
            A, w, b, ph = p
            off = r0 - g / (w * w + b * b)
        else:
            A, w, b, ph, off = p
        return A, w, b, ph, off

    def make_fun(tau, yy):
        def res(p):
            A, w, b, ph, off = unpack(p)
            return oscillation_model(tau, A, w, b, ph, off) - yy

        def jac(p):
            A, w, b, ph, off = unpack(p)
            e = np.exp(-b * tau)
            arg = w * tau + ph
            c, sn = np.cos(arg), np.sin(arg)
            cols = [e * c, -A * e * sn * tau, -A * tau * e * c, -A * e * sn]
            if known:
                a2 = (w * w + b * b) ** 2
                cols[1] = cols[1] + 2 * g * w / a2
                cols[2] = cols[2] + 2 * g * b / a2
            else:
                cols.append(np.ones_like(tau))
            return np.column_stack(cols)

        return res, jac

    p = [A0, w0, b0, p0] if known else [A0, w0, b0, p0, c0]
    n_end = max(window_end(A0, w0, b0, sigma0), min_samples)
    sol = None
    for _ in range(3):
        tau, yy = tau_all[:n_end], y_all[:n_end]
        if tau.size < min_samples:
            raise _fail(
                trial,
                f"too few samples: {tau.size} in the free oscillation, need at least {min_samples}",
            )
        res, jac = make_fun(tau, yy)
        sol = least_squares(res, p, jac=jac, method="lm", x_scale="jac")
        p = sol.x
        A, w, b, _, _ = unpack(p)
        sigma = math.sqrt(2 * sol.cost / max(tau.size - len(p), 1))
        new_end = max(window_end(A, w, abs(b), max(sigma, sigma0 * 0.5)), min_samples)
        if abs(new_end - n_end) <= max(2, 0.02 * n_end):
            break
        n_end = new_end
    A, w, b, ph, off = unpack(p)
    if w < 0:
        w, ph = -w, -ph
    if A < 0:
        A, ph = -A, ph + math.pi
    ph = math.atan2(math.sin(ph), math.cos(ph))
    b_signed = b
    alpha = w * w + b * b
    tau, yy = tau_all[:n_end], y_all[:n_end]
    n = tau.size
    if not np.all(np.isfinite(p)) or b_signed <= 0:
        raise _fail(trial, f"the fit did not find a decaying oscillation (beta = {b_signed:.3g})")
    if b / math.sqrt(alpha) >= 0.98 or w * tau[-1] < math.pi / 2:
        raise _fail(
            trial,
            f"overdamped or no oscillation: damping ratio {b / math.sqrt(alpha):.3g}, "
            f"{w * tau[-1] / (2 * math.pi):.2g} periods in the fitted window",
        )
    pfinal = [A, w, b, ph] if known else [A, w, b, ph, off]
    res, jac = make_fun(tau, yy)
    r = res(pfinal)
    J = jac(pfinal)
    dof = n - len(pfinal)
    ssr = float(r @ r)
    sst = float(np.sum((yy - yy.mean()) ** 2))
    r2 = 1.0 - ssr / sst if sst > 0 else float("nan")
    s2 = ssr / max(dof, 1)
    try:
        cov_p = s2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError as exc:
        raise _fail(trial, "the fit is singular (parameters not determined by the data)") from exc
    # transform (A, w, b, phi[, off]) -> (A, alpha, beta, phi, offset, k_g, d_g)
    T = np.zeros((7, len(pfinal)))
    T[0, 0] = 1.0
    T[1, 1], T[1, 2] = 2 * w, 2 * b
    T[2, 2] = 1.0
    T[3, 3] = 1.0
    if known:
        T[4, 1], T[4, 2] = 2 * g * w / alpha**2, 2 * g * b / alpha**2
    else:
        T[4, 4] = 1.0
    T[5] = m_w * T[1]
    T[6] = 2 * m_w * T[2]
    cov = T @ cov_p @ T.T
    values = [A, alpha, b, ph, off, m_w * alpha, 2 * m_w * b]
    names = (*_PARAMS, "k_g", "d_g")
    se = np.sqrt(np.clip(np.diag(cov), 0, None))
    q = float(stdtrit(max(dof, 1), 0.975))
    stderr = {k: float(v) for k, v in zip(names, se, strict=True)}
    ci95 = {
        k: (float(v - q * e), float(v + q * e)) for k, v, e in zip(names, values, se, strict=True)
    }
    # the release: the model's velocity zero nearest to the first fitted sample
    k = round((ph + math.atan(b / w)) / math.pi)
    tau_rel = (k * math.pi - math.atan(b / w) - ph) / w
    return OscillationFit(
        trial=trial,
        m_w=float(m_w),
        A=float(A),
        alpha=float(alpha),
        beta=float(b),
        phi=float(ph),
        offset=float(off),
        k_g=float(m_w * alpha),
        d_g=float(2 * m_w * b),
        r2=float(r2),
        stderr=stderr,
        ci95=ci95,
        n_samples=int(n),
        t_release=float(t[s] + tau_rel),
        t_start=float(t[s]),
        t_end=float(t[s] + tau[-1]),
        noise=float(math.sqrt(ssr / n)),
        offset_fitted=not known,
    )


def fit_tracker_trial(
    frame,
    m_w: float,
    *,
    track: str | None = None,
    column: str = "y",
    trial: str = "trial",
    **kwargs,
) -> OscillationFit:
    """Fit a trial from a :func:`identification.tracker.read_tracker` frame.

    ``track`` defaults to the first track; ``column`` to ``y``. Other keywords go to
    :func:`fit_oscillation`. A missing track or column raises :class:`OscillationFitError`.
    """
    cols = frame.columns
    if getattr(cols, "nlevels", 1) == 2:
        tracks = list(dict.fromkeys(cols.get_level_values(0)))
        if not tracks:
            raise _fail(trial, "the file holds no track")
        name = tracks[0] if track is None else track
        if name not in tracks:
            raise _fail(trial, f"track {name!r} not found (tracks: {', '.join(map(str, tracks))})")
        sub = frame[name]
    else:
        sub = frame
        name = "" if track is None else track
    if column not in sub.columns:
        where = f" of track {name!r}" if name else ""
        raise _fail(
            trial,
            f"column {column!r} not found{where} (columns: {', '.join(map(str, sub.columns))})",
        )
    t = np.asarray(frame.index, dtype=float)
    y = np.asarray(sub[column], dtype=float)
    return fit_oscillation(t, y, m_w, trial=trial, **kwargs)


def simulate_release(
    k_g: float,
    d_g: float,
    m_w: float,
    *,
    depth: float = 0.02,
    rate: float = 240.0,
    t_rest: float = 0.4,
    t_push: float = 0.2,
    t_hold: float = 0.4,
    t_free: float | None = None,
    noise: float = 0.0,
    drop_rate: float = 0.0,
    tremor: float = 0.0,
    y_unloaded: float = 0.0,
    g: float = G,
    rng=None,
) -> tuple[np.ndarray, np.ndarray, float]:
    """A synthetic trial: rest, push down by ``depth`` [m], hold, release, free oscillation.

    The marker sits at ``y_unloaded - g m_w/k_g`` at rest (``y_unloaded`` is where the unloaded
    plate would be in the marker's frame). During the hold the hand trembles by ``tremor`` [m]
    (a 3 Hz sine that is zero at the release); the free motion starts from the hand's position
    and velocity and follows the damped oscillator exactly. ``noise`` [m] is white marker noise;
    a fraction ``drop_rate`` of frames are dropped (NaN), some in short bursts. ``t_free``
    defaults to the time the envelope needs to fall below the noise (or 1e-3 depth) plus 0.4 s.
    Returns ``(t, y, t_release)``.
    """
    rng = np.random.default_rng(rng)
    alpha, beta = k_g / m_w, d_g / (2 * m_w)
    w = math.sqrt(alpha - beta**2)
    eq = y_unloaded - g / alpha
    if t_free is None:
        floor = max(noise, 1e-3 * depth)
        t_free = math.log(depth / floor) / beta + 0.4
    dt = 1.0 / rate
    n = int(round((t_rest + t_push + t_hold + t_free) * rate)) + 1
    t = np.arange(n) * dt
    t_rel = t_rest + t_push + t_hold
    y = np.full(n, eq)
    push = (t >= t_rest) & (t < t_rest + t_push)
    y[push] = eq - depth * 0.5 * (1 - np.cos(math.pi * (t[push] - t_rest) / t_push))
    hold = (t >= t_rest + t_push) & (t < t_rel)
    f_tr = 3.0
    y[hold] = eq - depth + tremor * np.sin(2 * math.pi * f_tr * (t[hold] - t_rel))
    free = t >= t_rel
    tau = t[free] - t_rel
    x0, v0 = -depth, tremor * 2 * math.pi * f_tr
    y[free] = eq + np.exp(-beta * tau) * (
        x0 * np.cos(w * tau) + (v0 + beta * x0) / w * np.sin(w * tau)
    )
    if noise > 0:
        y = y + rng.normal(0.0, noise, n)
    if drop_rate > 0:
        drop = rng.random(n) < drop_rate * 0.7
        starts = np.flatnonzero(rng.random(n) < drop_rate * 0.3 / 3)
        for s0 in starts:
            drop[s0 : s0 + int(rng.integers(2, 5))] = True
        y[drop] = np.nan
    return t, y, t_rel
