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
- :class:`ThreadedEstimator` runs any such estimator in a worker thread (real time: a stance's
  fit takes milliseconds, longer than a control period); summaries come back through ``poll()``
  in order, the rest at ``close()``.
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
import queue
import threading

from firmware_bridge.hooks import GroundEstimate

__all__ = [
    "EstimatorAdapter",
    "SelectorAdapter",
    "ThreadedEstimator",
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


class ThreadedEstimator:
    """Run ``inner`` (an estimator with ``update(sample) -> GroundEstimate | None``) in a worker
    thread: :meth:`update` queues the sample and returns None; :meth:`poll` returns the
    summaries finished so far, in order; :meth:`close` waits for the queue and returns the
    rest. An exception in the worker is raised again by the next :meth:`poll`."""

    def __init__(self, inner):
        self.inner = inner
        self._in: queue.Queue = queue.Queue()
        self._out: queue.Queue = queue.Queue()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._work, name="estimator", daemon=True)
        self._thread.start()

    def _work(self) -> None:
        while True:
            sample = self._in.get()
            if sample is None:
                return
            if self._error is not None:
                continue
            try:
                r = self.inner.update(sample)
            except BaseException as exc:  # noqa: BLE001 - handed to the controller's thread
                self._error = exc
                continue
            if r is not None:
                self._out.put(r)

    def update(self, sample) -> None:
        self._in.put(sample)

    def poll(self) -> list[GroundEstimate]:
        if self._error is not None:
            raise RuntimeError(f"the estimator failed: {self._error}") from self._error
        out = []
        while True:
            try:
                out.append(self._out.get_nowait())
            except queue.Empty:
                return out

    def close(self, timeout_s: float = 30.0) -> list[GroundEstimate]:
        if self._thread.is_alive():
            self._in.put(None)
            self._thread.join(timeout_s)
        return self.poll()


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
