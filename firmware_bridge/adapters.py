"""The project's ground estimator and stiffness selector behind the controller's seams.

Small adapters over the public APIs of ``hasta_ctrl.estimator`` and ``hasta_ctrl.selector``
(nothing of them is copied; ``docs/estimator.md`` describes them):

- :class:`EstimatorAdapter` is a :class:`~firmware_bridge.hooks.GroundEstimator`: every
  :class:`~firmware_bridge.hooks.SensorSample` goes to ``GroundEstimator.update((t, touch,
  leg_compression_m))`` in order; a returned ``StanceEstimate`` becomes a
  :class:`~firmware_bridge.hooks.GroundEstimate` (its log-space posterior kept for the
  selector). The leg the estimator assumes follows the stiffness the Arduino reports
  (``SensorSample.k_l``): ``leg_update="tick"`` (default; ``hasta adapt``'s rule,
  ``docs/closed-loop.md`` step 2) calls ``set_leg(k_l=<the sample's k_l>, t_s=<its time>)``
  just before each sample whose reported stiffness differs from the estimator's, so the leg
  changes at that time, inside a stance or a flight alike (the bellows moving during a hop);
  ``"touchdown"`` takes it constant over a hop: ``set_leg(k_l=<the touch sample's k_l>)`` just
  before the sample that opens a stance (the flight in progress and that stance are then
  processed with it); ``"summary"`` calls it right after the update that returned a stance's
  summary, with that sample's ``k_l``. Samples whose time does not increase (a rebooted Pico)
  are not given to it (counted in ``skipped``).
- :class:`ProcessEstimator` runs such an estimator in its own process
  (:class:`~firmware_bridge.worker.WorkerProcess`) for the real-time loop: a stance's fit takes
  milliseconds of Python, which in a thread of the controller's process would hold the
  interpreter the 1 kHz loop needs. Samples leave in batches; summaries come back through
  ``poll()`` in order, the rest at ``close()``.
- :class:`SelectorAdapter` is a :class:`~firmware_bridge.hooks.StiffnessSelector`: each usable
  estimate's ``(log_mean, log_cov, t_s)`` goes to ``StiffnessSelector.step``; the decision's
  ``k_l`` is the answer (the selector keeps its own current setting, dwell and hysteresis).
- :func:`apex_table`: the selector's interpolant (``ApexTable.build``) for the robot physics or
  the paper physics with the robot's schedule.

The adapters are deterministic: the same samples give the same estimates and choices, which is
what ``hasta replay`` relies on.
"""

from __future__ import annotations

import math

from firmware_bridge.canlog import TendonSwitch
from firmware_bridge.hooks import GroundEstimate

__all__ = [
    "EstimatorAdapter",
    "ProcessEstimator",
    "SelectorAdapter",
    "apex_table",
    "apex_table_digest",
]

LEG_UPDATES = ("tick", "touchdown", "summary")


class EstimatorAdapter:
    """``hasta_ctrl.estimator.GroundEstimator`` as the controller's estimator (module
    docstring). ``config``: an ``EstimatorConfig`` (its ``k_l`` the starting leg)."""

    def __init__(self, config, *, leg_update: str = "tick"):
        from hasta_ctrl.estimator import GroundEstimator

        if leg_update not in LEG_UPDATES:
            raise ValueError(f"leg_update must be one of {LEG_UPDATES}, got {leg_update!r}")
        self.leg_update = leg_update
        self.estimator = GroundEstimator(config)
        self._t_prev = -math.inf
        self._airborne = False  # the estimator has seen a flight sample since its last stance
        self._open_touch = math.nan  # Pico time of the sample that opened the stance
        self.skipped = 0
        self.leg_changes: list[tuple[float, float]] = []  # (t, k_l) given to set_leg

    @property
    def k_l(self) -> float:
        """The leg stiffness the estimator assumes now [N/m]."""
        return float(self.estimator.config.k_l)

    def _set_leg(self, k_l: float, t: float, *, at_t: bool = False) -> None:
        if math.isfinite(k_l) and k_l != self.k_l:
            self.estimator.set_leg(k_l=k_l, t_s=t if at_t else None)
            self.leg_changes.append((t, float(k_l)))

    def tendon(self, switch: TendonSwitch) -> None:
        """A tendon switch the controller reported (``canlog.TendonSwitch``): to the
        estimator where it models reported switches (``EstimatorConfig.tendon_reports``),
        else ignored (the estimator keeps the robot's schedule)."""
        if self.estimator.config.tendon_reports:
            self.estimator.tendon(switch.kind, switch.t)

    def update(self, sample) -> GroundEstimate | None:
        t = float(sample.t)
        if not t > self._t_prev:
            self.skipped += 1
            return None
        self._t_prev = t
        touch = int(sample.touch)
        if self.leg_update == "tick":
            self._set_leg(float(sample.k_l), t, at_t=True)
        if touch and self._airborne and math.isnan(self._open_touch):
            # this sample opens a stance (the estimator's own rule: a touch after flight)
            if self.leg_update == "touchdown":
                self._set_leg(float(sample.k_l), t)
            self._open_touch = t
        elif not touch and math.isnan(self._open_touch):
            self._airborne = True
        k_model = self.k_l
        r = self.estimator.update((t, touch, float(sample.leg_compression_m)))
        if r is None:
            return None
        t_touch, self._open_touch = self._open_touch, math.nan
        self._airborne = True
        if self.leg_update == "summary":
            self._set_leg(float(sample.k_l), t)
        return GroundEstimate(
            hop=int(r.hop),
            t_s=float(r.t_s),
            k_g=float(r.k_g),
            d_g=float(r.d_g),
            k_g_sd=float(r.k_g_sd),
            d_g_sd=float(r.d_g_sd),
            t_touch_s=t_touch,
            log_mean=tuple(float(v) for v in r.log_mean),
            log_cov=tuple(tuple(float(v) for v in row) for row in r.log_cov),
            status=str(r.status),
            detail={
                "nis": float(r.nis),
                "change": int(bool(r.change)),
                "iterations": int(r.iterations),
                "samples": int(r.samples),
                "residual_rms_m": float(r.residual_rms_m),
                "k_l_model": k_model,
            },
        )

    def warm(self) -> int:
        """Run a throwaway estimator with this one's settings over a synthetic log (3 hops on
        the prior's ground, ``hasta_ctrl.synthlog``), so that what the first stance would load
        or build (modules, compiled functions, caches) is there before a real-time run starts;
        this estimator is not touched. Returns the stances the throwaway one summarized."""
        from hasta_ctrl.estimator import estimate
        from hasta_ctrl.synthlog import PaperPhysics, RobotPhysics, synthetic_log

        cfg = self.estimator.config
        physics = (
            RobotPhysics(liftoff_delay_s=cfg.liftoff_delay_s)
            if cfg.physics == "robot"
            else PaperPhysics(robot_guards=cfg.robot_guards, liftoff_delay_s=cfg.liftoff_delay_s)
        )
        log = synthetic_log(
            [(cfg.prior_k_g, cfg.prior_d_g, 3)],
            k_l=cfg.k_l,
            d_l=cfg.d_l,
            E_in=cfg.E_in,
            noise_m=cfg.noise_m,
            physics=physics,
        )
        return len(estimate(log, cfg).stances)

    def update_many(self, samples) -> list[GroundEstimate] | None:
        """:meth:`update` of each sample in order (:meth:`tendon` of each tendon switch among
        them); the summaries (None if there were none)."""
        out = []
        for s in samples:
            if isinstance(s, TendonSwitch):
                self.tendon(s)
            elif (r := self.update(s)) is not None:
                out.append(r)
        return out or None

    def counts(self) -> tuple[int, list[tuple[float, float]]]:
        """``(skipped, leg_changes)``."""
        return self.skipped, list(self.leg_changes)


class ProcessEstimator:
    """An :class:`EstimatorAdapter` (``config``, ``leg_update``) run in its own process, at
    ``nice`` lower priority (on a busy machine the control loop comes first and the estimate a
    little later); the controller's estimator seam.

    :meth:`update` queues the sample and returns None; samples leave in batches, at every change
    of the touch sensor (the sample that ends a stance leaves at once) and every ``batch``
    samples. :meth:`poll` returns the summaries received so far, in order (an error in the
    estimator, or its process ending, raises ``RuntimeError`` there); :meth:`close` sends the
    rest, waits for the estimator to finish them and returns the summaries not yet polled;
    then :attr:`skipped` and :attr:`leg_changes` are the estimator's own. The estimator sees
    the same samples in the same order as in this process, so its summaries are the same
    numbers; only when they arrive depends on the machine."""

    def __init__(self, config, *, leg_update: str = "tick", batch: int = 16, nice: int = 10):
        from firmware_bridge.worker import WorkerProcess

        if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
            raise ValueError(f"batch must be an integer >= 1, got {batch!r}")
        if leg_update not in LEG_UPDATES:  # here, not in the worker: a clear error at once
            raise ValueError(f"leg_update must be one of {LEG_UPDATES}, got {leg_update!r}")
        self.batch = batch
        self._buf: list = []
        self._last_touch: int | None = None
        self.skipped = 0
        self.leg_changes: list[tuple[float, float]] = []
        self._worker = WorkerProcess(EstimatorAdapter, config, leg_update=leg_update, nice=nice)
        # what the first stance would load or build, now: a real-time run's first stance must
        # not spend a second importing (CPU the control loop and the robot need)
        self._call(self._worker.call_wait, "warm")
        self._call(self._worker.mark_cpu)  # cpu_s: the run's, not the warm-up's

    @property
    def cpu_s(self) -> float:
        """The CPU seconds the estimator's process used while running (NaN until closed)."""
        return self._worker.cpu_s

    @property
    def backlog_peak_bytes(self) -> int:
        """The most of the samples that ever waited for the estimator's process to take them
        [bytes] (:class:`~firmware_bridge.worker.WorkerProcess`: 0 when it always kept up)."""
        return self._worker.backlog_peak_bytes

    def tendon(self, switch: TendonSwitch) -> None:
        """Sent at once, in its place among the samples (:meth:`EstimatorAdapter.tendon`)."""
        self._buf.append(switch)
        self._flush()

    def update(self, sample) -> None:
        touch = int(sample.touch)
        edge = self._last_touch is not None and touch != self._last_touch
        self._last_touch = touch
        self._buf.append(sample)
        if edge or len(self._buf) >= self.batch:
            self._flush()

    def _flush(self) -> None:
        if self._buf:
            batch, self._buf = self._buf, []
            self._call(self._worker.call, "update_many", batch)

    def _call(self, fn, *args, **kwargs):
        from firmware_bridge.worker import WorkerError

        try:
            return fn(*args, **kwargs)
        except WorkerError as exc:
            raise RuntimeError(f"the estimator failed: {exc}") from exc

    def _summaries(self) -> list[GroundEstimate]:
        """The summaries of the ``update_many`` results received, in order."""
        return [est for _, ests in self._call(self._worker.results) for est in ests]

    def poll(self) -> list[GroundEstimate]:
        return [] if self._worker.closed else self._summaries()

    def close(self, timeout_s: float = 30.0) -> list[GroundEstimate]:
        if self._worker.closed:
            return []
        self._flush()
        final = self._call(self._worker.close, "counts", timeout_s)
        if final is not None:
            self.skipped, self.leg_changes = final
        return self._summaries()


class SelectorAdapter:
    """``hasta_ctrl.selector.StiffnessSelector`` as the controller's selector. Every decision is
    kept in :attr:`decisions` (``Decision``: ``k_l``, ``changed``, ``reason``, the scores)."""

    def __init__(self, selector):
        self.selector = selector
        self.decisions: list = []

    @classmethod
    def build(cls, model, *, k_l0: float, **config) -> SelectorAdapter:
        """A fresh selector on the apex ``model`` that starts at the setting ``k_l0`` (ties are
        resolved towards it; the dwell has not started); ``config``: ``SelectorConfig``'s
        fields (``settings``, ``tie_m``, ``min_dwell_s``, ...)."""
        from hasta_ctrl.selector import SelectorConfig, StiffnessSelector

        cfg = SelectorConfig(**config)
        if not any(abs(k_l0 - s) <= 1e-9 * k_l0 for s in cfg.settings):
            raise ValueError(
                f"the starting stiffness {k_l0:g} N/m is not one of the selector's settings "
                f"({', '.join(f'{s:g}' for s in cfg.settings)})"
            )
        return cls(StiffnessSelector(cfg, model, current=float(k_l0)))

    def warm(self) -> None:
        """Score the settings once on the middle of the apex model's grounds (the estimator's
        prior ground for a model without a grid), the selector's state untouched, so that what
        the first choice would load or build is there before a real-time run starts."""
        import numpy as np

        from hasta_ctrl.estimator import EstimatorConfig
        from hasta_ctrl.selector import score_settings

        cfg, model = self.selector.config, self.selector.model
        prior = (math.log(EstimatorConfig.prior_k_g), math.log(EstimatorConfig.prior_d_g))
        grid = (getattr(model, "log_k_g", None), getattr(model, "log_d_g", None))
        mean = [float(np.mean(g)) if g is not None else v for g, v in zip(grid, prior, strict=True)]
        score_settings(mean, np.diag([0.01, 0.01]), cfg.settings, model, n_points=cfg.n_points)

    def choose(self, estimate: GroundEstimate, *, k_l_current: float) -> float:
        d = self.selector.step(estimate.log_mean, estimate.log_cov, estimate.t_s)
        self.decisions.append(d)
        return float(d.k_l)


def apex_table(
    settings,
    *,
    physics: str,
    d_l: float,
    E_in: float,
    k_g_range=(1500.0, 8000.0),
    d_g_range=(5.0, 150.0),
    n: int = 49,
):
    """The selector's ``ApexTable`` for ``physics`` (``"robot"`` or ``"paper"``, the latter with
    the robot's schedule): the steady apex and the ok indicator of every setting on an
    ``n x n`` log-spaced grid of grounds: ``ApexTable.build`` (the table ``hasta adapt``
    builds for the robot physics)."""
    from hasta_ctrl.selector import ApexTable

    if physics not in ("robot", "paper"):
        raise ValueError(f"physics must be 'robot' or 'paper', got {physics!r}")
    if isinstance(n, bool) or not isinstance(n, int) or n < 2:
        raise ValueError(f"the apex table's grid size must be an integer >= 2, got {n!r}")
    return ApexTable.build(
        settings,
        d_l=d_l,
        E_in=E_in,
        physics=physics,
        robot_guards=physics == "paper",
        k_g_range=k_g_range,
        d_g_range=d_g_range,
        n=n,
    )


def apex_table_digest(table) -> str:
    """SHA-256 of an ``ApexTable``'s arrays and leg (the identity a replay checks)."""
    import hashlib

    import numpy as np

    h = hashlib.sha256()
    for a in (table.settings, table.log_k_g, table.log_d_g, table.apex_m, table.ok):
        a = np.ascontiguousarray(np.asarray(a, dtype=float))
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    h.update(repr((float(table.d_l), float(table.E_in), bool(table.robot_guards))).encode())
    h.update(str(getattr(table, "physics", "paper")).encode())
    return h.hexdigest()
