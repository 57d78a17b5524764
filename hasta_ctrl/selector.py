"""Leg-stiffness selector: the setting that maximizes the expected steady apex on the estimated
ground (rules and bounds: ``docs/estimator.md``).

Given the ground posterior, a Gaussian of ``(log k_g, log d_g)`` (what the estimator returns),
each candidate setting ``k_l`` is scored over a fixed cloud of ``n_points`` posterior points
(a scrambled Sobol sequence mapped to standard normals, the same every call: deterministic):

* ``expected_apex_m`` = ``E[apex | ok]``: the mean steady apex (``docs/model.md``) over the
  points where the run is ``ok`` (an apex can be negative: the body's highest point below ``l``,
  so failures are not scored as a zero apex but bounded separately);
* ``failure_prob`` = ``P(status != ok)``: ``no_liftoff`` and every other non-``ok`` status.

The rule (:func:`choose`): settings with ``failure_prob > max_failure_prob`` (default 1 %) are
never chosen (if none qualifies, the least likely to fail is taken and the choice says so);
among the rest, those within ``tie_m`` (1 mm, the paper's tie rule) of the best expected apex
are ties, resolved towards the current setting (kept if tied, else the tie nearest to it).
:class:`StiffnessSelector` adds the slow bellows: the current setting is kept while it is best or
tied (within ``tie_m`` of the best); a setting outside the tie band is left for the one nearest to
it among those well inside the band (within ``tie_m - hysteresis_m`` of the best), so that the new
setting has to drift by more than ``hysteresis_m`` before it is left in turn; a change also needs
``min_dwell_s`` since the last one and the same destination for ``confirm`` decisions in a row; a
current setting that breaks the failure bound is left at once.

Apex models: :class:`SimulatedApex` runs the exact batched simulator at every point (exact; the
points of all settings in one batch: ~0.5 s for 3 settings x 256 points, right for one-off
decisions and the tests' reference); :class:`ApexTable` is an interpolant built once from a sweep
over a log-spaced ``(k_g, d_g)`` grid per setting (bilinear in log space, failure as an
interpolated ok-fraction), ~0.1 ms per decision: what runs after every stance (a Raspberry Pi
is ~5x slower than a desktop core: still well inside one hop). Sigma points alone would not do:
the failure probability is the mass beyond a discontinuity (the ``no_liftoff`` boundary), which
2n+1 points cannot resolve.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from hasta_ctrl.params import require_number, table1

__all__ = [
    "HARDWARE_SETTINGS",
    "SettingScore",
    "Choice",
    "SimulatedApex",
    "ApexTable",
    "posterior_points",
    "score_settings",
    "choose",
    "SelectorConfig",
    "Decision",
    "StiffnessSelector",
]

#: The physics an apex model can use (the order of ``ApexTable``'s saved code).
PHYSICS = ("paper", "robot")
#: The robot's leg-stiffness settings [N/m] (the paper's experiments).
HARDWARE_SETTINGS = tuple(float(k) for k in table1()["experiment"]["k_l"])


def posterior_points(log_mean, log_cov, n_points: int = 256) -> np.ndarray:
    """``n_points`` points ``(log k_g, log d_g)`` of the Gaussian posterior: a fixed scrambled
    Sobol cloud (seed 0) through the normal quantile, scaled by the Cholesky factor."""
    xi = _normal_cloud(int(n_points))
    mean = np.asarray(log_mean, dtype=float).reshape(2)
    cov = np.asarray(log_cov, dtype=float).reshape(2, 2)
    if not (np.isfinite(mean).all() and np.isfinite(cov).all()):
        raise ValueError("the ground estimate and its covariance must be finite")
    cov = 0.5 * (cov + cov.T)
    w, V = np.linalg.eigh(cov)
    if w.min() < -1e-12 * max(w.max(), 1e-300):
        raise ValueError(
            f"the ground covariance must be positive semi-definite, got {cov.tolist()}"
        )
    L = V * np.sqrt(np.clip(w, 0.0, None))
    return mean[None, :] + xi @ L.T


_CLOUDS: dict = {}


def _normal_cloud(n: int) -> np.ndarray:
    if n not in _CLOUDS:
        from scipy.stats import norm, qmc

        u = qmc.Sobol(d=2, scramble=True, seed=0).random(n)
        _CLOUDS[n] = norm.ppf(np.clip(u, 1e-12, 1 - 1e-12))
    return _CLOUDS[n]


def _sim_options(physics: str, robot_guards: bool):
    from hasta_ctrl.sim.simulate import SimOptions

    return SimOptions(toe_clearance=False, robot_guards=robot_guards, physics=physics)


@dataclass(frozen=True)
class SimulatedApex:
    """Steady apex and status from the exact simulator (``hasta_ctrl.sim.simulate``) for the
    leg ``d_l``, ``E_in``, the physics (``"paper"`` or ``"robot"``) and, for the paper physics,
    the guards given; ``evaluate`` runs all (setting, point) pairs in one batch."""

    d_l: float
    E_in: float
    robot_guards: bool = False
    physics: str = "paper"

    def __post_init__(self):
        _sim_options(self.physics, self.robot_guards)  # validates the pair

    def evaluate(self, settings, log_k_g, log_d_g):
        """``(apex_m, ok)`` arrays of shape ``(len(settings), len(points))``."""
        from hasta_ctrl.params import ParamBatch
        from hasta_ctrl.sim.simulate import simulate

        k = np.asarray(settings, dtype=float)
        n = len(log_k_g)
        batch = ParamBatch.from_arrays(
            k_l=np.repeat(k, n),
            d_l=self.d_l,
            E_in=self.E_in,
            k_g=np.tile(np.exp(log_k_g), len(k)),
            d_g=np.tile(np.exp(log_d_g), len(k)),
        )
        r = simulate(batch, _sim_options(self.physics, self.robot_guards))
        ok = (r.status == "ok").reshape(len(k), n).astype(float)
        return r.apex_m.reshape(len(k), n), ok


@dataclass(frozen=True)
class ApexTable:
    """A bilinear interpolant (in ``log k_g, log d_g``) of the steady apex and of the ok
    indicator per setting, from one sweep. Points outside the grid count as failures.

    Build with :meth:`build`; save and load with :meth:`save` / :meth:`load` (``.npz``).
    """

    settings: np.ndarray  # (K,)
    log_k_g: np.ndarray  # (nu,) uniform
    log_d_g: np.ndarray  # (nv,) uniform
    apex_m: np.ndarray  # (K, nu, nv), NaN where not ok
    ok: np.ndarray  # (K, nu, nv) 0/1
    d_l: float
    E_in: float
    robot_guards: bool
    physics: str = "paper"

    @classmethod
    def build(
        cls,
        settings,
        *,
        d_l: float,
        E_in: float,
        robot_guards: bool = False,
        k_g_range=(1500.0, 8000.0),
        d_g_range=(5.0, 150.0),
        n: int = 49,
        physics: str = "paper",
    ) -> ApexTable:
        """Sweep ``n x n`` log-spaced grounds for every setting (``n = 49``, 3 settings: 7203
        runs, a few seconds) with the physics given."""
        from hasta_ctrl.params import ParamBatch
        from hasta_ctrl.sim.simulate import simulate

        options = _sim_options(physics, robot_guards)

        k = np.asarray(settings, dtype=float)
        u = np.linspace(math.log(k_g_range[0]), math.log(k_g_range[1]), n)
        v = np.linspace(math.log(d_g_range[0]), math.log(d_g_range[1]), n)
        U, V = np.meshgrid(u, v, indexing="ij")
        batch = ParamBatch.from_arrays(
            k_l=np.repeat(k, U.size),
            d_l=d_l,
            E_in=E_in,
            k_g=np.tile(np.exp(U.ravel()), len(k)),
            d_g=np.tile(np.exp(V.ravel()), len(k)),
        )
        r = simulate(batch, options)
        ok = (r.status == "ok").reshape(len(k), n, n).astype(float)
        apex = np.where(ok > 0, r.apex_m.reshape(len(k), n, n), np.nan)
        return cls(k, u, v, apex, ok, float(d_l), float(E_in), bool(robot_guards), physics)

    def save(self, path) -> None:
        from hasta_ctrl.atomic import atomic_path

        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(
                    fh,
                    settings=self.settings,
                    log_k_g=self.log_k_g,
                    log_d_g=self.log_d_g,
                    apex_m=self.apex_m,
                    ok=self.ok,
                    meta=np.array(
                        [self.d_l, self.E_in, float(self.robot_guards), PHYSICS.index(self.physics)]
                    ),
                )

    @classmethod
    def load(cls, path) -> ApexTable:
        """A table written by :meth:`save`; ``ValueError`` naming ``path`` for anything else (a
        folder, an empty, truncated or foreign file, missing or malformed arrays)."""
        import zipfile

        try:
            with np.load(path) as f:
                meta = f["meta"].tolist()
                d_l, e_in, rg = meta[:3]
                physics = PHYSICS[int(meta[3])] if len(meta) > 3 else "paper"  # older: paper
                return cls(
                    f["settings"],
                    f["log_k_g"],
                    f["log_d_g"],
                    f["apex_m"],
                    f["ok"],
                    d_l,
                    e_in,
                    rg > 0,
                    physics,
                )
        except FileNotFoundError:
            raise
        except (OSError, EOFError, zipfile.BadZipFile, KeyError, TypeError, IndexError) as exc:
            raise ValueError(f"cannot read {path} ({type(exc).__name__}: {exc})") from None

    def evaluate(self, settings, log_k_g, log_d_g):
        """``(apex_m, ok)`` of shape ``(len(settings), len(points))``; ``ok`` is the
        interpolated ok-fraction (0 outside the grid); settings must be the table's."""
        settings = np.asarray(settings, dtype=float)
        rows = []
        for k in settings:
            hit = np.flatnonzero(np.abs(self.settings - k) <= 1e-9 * max(abs(k), 1.0))
            if hit.size == 0:
                raise ValueError(
                    f"k_l = {k:g} N/m is not in this apex table (settings "
                    f"{', '.join(f'{s:g}' for s in self.settings)})"
                )
            rows.append(int(hit[0]))
        u, v = self.log_k_g, self.log_d_g
        x, y = np.asarray(log_k_g, dtype=float), np.asarray(log_d_g, dtype=float)
        inside = (x >= u[0]) & (x <= u[-1]) & (y >= v[0]) & (y <= v[-1])
        fx = np.clip((x - u[0]) / (u[1] - u[0]), 0, len(u) - 1 - 1e-9)
        fy = np.clip((y - v[0]) / (v[1] - v[0]), 0, len(v) - 1 - 1e-9)
        i, j = fx.astype(int), fy.astype(int)
        a, b = fx - i, fy - j
        corners = ((i, j, (1 - a) * (1 - b)), (i + 1, j, a * (1 - b)), (i, j + 1, (1 - a) * b))
        corners += ((i + 1, j + 1, a * b),)
        apex = np.zeros((len(rows), len(x)))
        wsum = np.zeros((len(rows), len(x)))
        okf = np.zeros((len(rows), len(x)))
        r = np.asarray(rows)[:, None]
        for ci, cj, w in corners:
            o = self.ok[r, ci[None, :], cj[None, :]]
            ap = self.apex_m[r, ci[None, :], cj[None, :]]
            okf += w * o
            apex += np.where(o > 0, w * np.nan_to_num(ap), 0.0)
            wsum += np.where(o > 0, w, 0.0)
        with np.errstate(invalid="ignore", divide="ignore"):
            apex = np.where(wsum > 0, apex / wsum, np.nan)
        okf = np.where(inside[None, :], okf, 0.0)
        return apex, okf


@dataclass(frozen=True)
class SettingScore:
    """One candidate: ``k_l`` [N/m], ``expected_apex_m`` (``E[apex | ok]``, NaN if it never
    hops) and ``failure_prob`` (``P(status != ok)``)."""

    k_l: float
    expected_apex_m: float
    failure_prob: float


def score_settings(log_mean, log_cov, settings, model, *, n_points: int = 256) -> list:
    """Score every setting on the posterior (see the module docstring)."""
    pts = posterior_points(log_mean, log_cov, n_points)
    apex, ok = model.evaluate(np.asarray(settings, dtype=float), pts[:, 0], pts[:, 1])
    gain = np.where(ok > 0, np.nan_to_num(apex) * ok, 0.0)
    out = []
    for i, k in enumerate(np.asarray(settings, dtype=float)):
        p_ok = float(ok[i].mean())
        e = float(gain[i].mean()) / p_ok if p_ok > 0 else math.nan
        out.append(SettingScore(float(k), e, 1.0 - p_ok))
    return out


@dataclass(frozen=True)
class Choice:
    """The outcome of :func:`choose`: the chosen ``k_l``, the best one by expected apex, the
    ties, whether any setting met the failure bound, and every setting's score."""

    k_l: float
    best_k_l: float
    ties: tuple
    admissible: bool
    scores: tuple

    def score(self, k_l: float) -> SettingScore:
        return next(s for s in self.scores if abs(s.k_l - k_l) <= 1e-9 * max(abs(k_l), 1.0))


def choose(
    scores, *, current: float | None = None, tie_m: float = 1e-3, max_failure_prob: float = 0.01
) -> Choice:
    """The pure decision rule on scored settings (see the module docstring)."""
    scores = tuple(scores)
    if not scores:
        raise ValueError("no settings to choose from")
    allowed = [
        s for s in scores if s.failure_prob <= max_failure_prob and math.isfinite(s.expected_apex_m)
    ]
    if not allowed:
        safest = min(scores, key=lambda s: (s.failure_prob, -s.expected_apex_m))
        return Choice(safest.k_l, safest.k_l, (safest.k_l,), False, scores)
    best = max(allowed, key=lambda s: s.expected_apex_m)
    ties = tuple(s.k_l for s in allowed if s.expected_apex_m >= best.expected_apex_m - tie_m)
    if current is None:
        pick = best.k_l
    elif any(abs(k - current) <= 1e-9 * max(abs(current), 1.0) for k in ties):
        pick = next(k for k in ties if abs(k - current) <= 1e-9 * max(abs(current), 1.0))
    else:
        pick = min(ties, key=lambda k: (abs(k - current), -k))
    return Choice(pick, best.k_l, ties, True, scores)


@dataclass(frozen=True)
class SelectorConfig:
    """Settings of :class:`StiffnessSelector` (SI units): the candidate ``settings`` [N/m]
    (hardware settings by default; pass a fine list for a continuous range), the rule's
    ``tie_m`` and ``max_failure_prob``, the bellows' ``min_dwell_s``, ``hysteresis_m`` (how far
    inside the tie band a new setting must be) and ``confirm``, and ``n_points`` of the
    posterior cloud."""

    settings: tuple = HARDWARE_SETTINGS
    tie_m: float = 1e-3
    max_failure_prob: float = 0.01
    min_dwell_s: float = 3.0
    hysteresis_m: float = 0.5e-3
    confirm: int = 2
    n_points: int = 256

    def __post_init__(self):
        k = np.asarray(self.settings, dtype=float)
        if k.ndim != 1 or k.size == 0 or not np.isfinite(k).all() or (k <= 0).any():
            raise ValueError(f"settings must be positive leg stiffnesses, got {self.settings!r}")
        object.__setattr__(self, "settings", tuple(float(x) for x in k))
        for name in ("tie_m", "min_dwell_s", "hysteresis_m"):
            require_number("SelectorConfig", name, getattr(self, name), allow_zero=True)
        if not (0.0 <= self.max_failure_prob <= 1.0):
            raise ValueError(
                f"SelectorConfig.max_failure_prob must be in [0, 1], got {self.max_failure_prob!r}"
            )
        for name in ("confirm", "n_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"SelectorConfig.{name} must be a positive integer, got {v!r}")


@dataclass(frozen=True)
class Decision:
    """What :meth:`StiffnessSelector.step` returns: the commanded ``k_l``, whether it changed,
    why (``reason``), and the rule's :class:`Choice`."""

    t_s: float
    k_l: float
    changed: bool
    reason: str
    choice: Choice


@dataclass
class StiffnessSelector:
    """The online selector: the current setting, the time of its last change and the winner
    streak. ``step(log_mean, log_cov, t_s)`` after every stance returns a :class:`Decision`.
    ``model`` is an apex model (an :class:`ApexTable` for online use)."""

    config: SelectorConfig
    model: object
    current: float | None = None
    t_changed_s: float = -math.inf
    _streak_k: float | None = field(default=None, repr=False)
    _streak: int = field(default=0, repr=False)

    def step(self, log_mean, log_cov, t_s: float) -> Decision:
        cfg = self.config
        scores = score_settings(log_mean, log_cov, cfg.settings, self.model, n_points=cfg.n_points)
        ch = choose(
            scores, current=self.current, tie_m=cfg.tie_m, max_failure_prob=cfg.max_failure_prob
        )
        if self.current is None:
            return self._change(t_s, ch, "first decision")
        cur = ch.score(self.current) if self._known(self.current) else None
        if ch.k_l == self.current:
            self._streak_k, self._streak = None, 0
            return Decision(t_s, self.current, False, "current setting is best or tied", ch)
        # the current setting is outside the tie band (or not allowed): go to the setting
        # nearest to it among those well inside the band (the hysteresis)
        inner = choose(
            scores,
            current=self.current,
            tie_m=max(cfg.tie_m - cfg.hysteresis_m, 0.0),
            max_failure_prob=cfg.max_failure_prob,
        )
        dest = Choice(inner.k_l, ch.best_k_l, ch.ties, ch.admissible, ch.scores)
        if cur is None or cur.failure_prob > cfg.max_failure_prob:
            return self._change(
                t_s, dest, "current setting not a candidate or breaks the failure bound"
            )
        if self._streak_k == dest.k_l:
            self._streak += 1
        else:
            self._streak_k, self._streak = dest.k_l, 1
        if t_s - self.t_changed_s < cfg.min_dwell_s:
            return Decision(t_s, self.current, False, "minimum dwell not over", ch)
        if self._streak < cfg.confirm:
            return Decision(t_s, self.current, False, "waiting for confirmation", ch)
        return self._change(t_s, dest, "current setting not tied with the best")

    def _known(self, k: float) -> bool:
        return any(abs(k - s) <= 1e-9 * max(abs(k), 1.0) for s in self.config.settings)

    def _change(self, t_s, ch: Choice, reason: str) -> Decision:
        changed = self.current is None or ch.k_l != self.current
        self.current = ch.k_l
        self.t_changed_s = t_s
        self._streak_k, self._streak = None, 0
        return Decision(t_s, ch.k_l, changed, reason, ch)
