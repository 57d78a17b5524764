"""The multiple-shooting identification problem: one NLP over a trial (or several trials).

Unknowns (one vector ``w``, each block scaled to order one):

* the identified parameters (``d_l``, ``k_g``, ``d_g``, optionally ``E_in``), shared between
  trials as the caller groups them (:class:`ParamEntry`), with optional Gaussian priors;
* per trial: the three marker offsets ``o_body, o_toe, o_ground`` [m] (Tracker's origin and
  where each marker sits); optionally the toe's and the plate's time offsets ``delta`` [s]
  against the body track (rolling shutter, ``y(t) = x(t + delta) ~ x + delta x'``; a common
  offset is absorbed by the free initial state); the plate's height at the first frame when
  the record starts in flight;
* a shooting node ``z = [x_b, v_b, x_t, v_t]`` at every frame (the classic multiple shooting of
  CasADi's system-identification example) and one at every switch, and the switch times
  ``tau``, each bounded to the frame interval its segmentation gives it.

Constraints:

* continuity within each phase: the node of frame ``k + 1`` is the exact transition of the node
  of frame ``k`` in that phase's mode (:mod:`identification.hybrid`: ``Phi z + c``, the same
  matrix for every frame of a uniform record);
* at each switch: the last frame's node carried to ``tau`` equals the switch node, which carried
  on in the next mode gives the next phase's first frame; the guard of the table holds at the
  switch node (``x_t = 0`` at touchdown, ``x_b - x_t - l = 0`` at lift-off; or the timer
  ``tau_lo - tau_td = 150 ms``) and is crossed in its direction (``direction dg/dt >= 0``). The
  rest-length switch is the change of the mode's vector field at ``tau``.

Objective: ``1/2 sum (residual / sigma_track)^2`` over every marked frame with the measurement
model ``y_body = x_b + o_body``, ``y_toe = x_t + o_toe``, ``y_ground = r + o_ground`` (the plate
``r = x_t`` in stance and ``r_lo exp(-lambda_g (t - tau_lo))`` after lift-off, ``r_lo`` the toe
height at lift-off), plus ``1/2 ((p - mu) / s)^2`` per prior.

The problem is built with CasADi MX from small SX Functions (one transition, one step, one
guard), vectorized over frames and switches, so building it costs the same for 100 or 10000
frames. Derivatives are CasADi's exact ones (gradient, constraint Jacobian and the Hessian of the
Lagrangian); the solver is IPOPT from the casadi wheel.

The frame-to-phase assignment is fixed within one NLP; a switch time that ends on one of its
bounds means the guard lies in the neighbouring frame interval, so :func:`solve` moves that frame
to the other phase and solves again from the solution (:class:`Values` carries a point across
layouts).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from functools import cache

import casadi as ca
import numpy as np

from hasta_ctrl.model import PARAM_NAMES
from identification.hybrid import (
    HybridSpec,
    TaylorPlan,
    affine_sym,
    frame_transition,
    state_step,
    taylor_plan,
)
from identification.segment import TRACK_KEYS, Segmentation, TrialData

__all__ = [
    "ParamEntry",
    "TrialSetup",
    "Values",
    "Problem",
    "SolveResult",
    "ConvergenceError",
    "solve",
    "FIT_NAMES",
    "STATE_SCALE",
]

#: Parameters that can be identified.
FIT_NAMES = ("d_l", "k_g", "d_g", "E_in")
#: Scale of the node states ``[x_b, v_b, x_t, v_t]`` in the decision vector (m, m/s).
STATE_SCALE = np.array([0.01, 0.1, 0.01, 0.1])
_OFFSET_SCALE = 0.01
_DELTA_SCALE = 1e-3
_AT_BOUND = 1e-4


class ConvergenceError(ValueError):
    """The optimizer did not converge (the message says how it stopped)."""


@dataclass
class ParamEntry:
    """One identified parameter: ``name`` (of :data:`FIT_NAMES`), the ``group`` that shares
    it (e.g. ``"k_l=4279"`` or a ground's name), its start ``guess``, bounds, and an optional
    Gaussian prior ``(mean, sd)``."""

    name: str
    group: str
    guess: float
    lower: float
    upper: float
    prior: tuple[float, float] | None = None

    @property
    def label(self) -> str:
        return f"{self.name}[{self.group}]"


@dataclass(eq=False)
class TrialSetup:
    """A trial, its segmentation, its fixed model values (``m_b, m_t, l, g, k_l, E_in``), the
    index of the :class:`ParamEntry` each identified parameter of this trial uses, its noise
    weights ``sigma`` per track [m] and whether its time offsets are estimated."""

    trial: TrialData
    seg: Segmentation
    fixed: dict
    param_index: dict
    sigma: dict
    time_offsets: bool = False


@dataclass
class Values:
    """A point of the problem, independent of the frame-to-phase assignment: the parameters and,
    per trial, offsets (3,), time offsets (2,), the plate at the first frame, the states at every
    frame ``(n, 4)``, the switch states ``(P-1, 4)`` and the switch times ``(P-1,)``."""

    params: np.ndarray
    offsets: list
    deltas: list
    plate0: list
    states: list
    switch_states: list
    tau: list


class _Alloc:
    """Consecutive slices of the decision vector with their bounds."""

    def __init__(self):
        self.n = 0
        self.lower, self.upper = [], []

    def take(self, size: int, lower=-np.inf, upper=np.inf) -> slice:
        s = slice(self.n, self.n + size)
        self.lower.append(np.broadcast_to(np.asarray(lower, float), (size,)))
        self.upper.append(np.broadcast_to(np.asarray(upper, float), (size,)))
        self.n += size
        return s


@dataclass
class _Layout:
    offsets: slice
    deltas: slice | None
    plate0: slice | None
    nodes: slice  # 4 * n, column-major (4, n)
    switch: slice  # 4 * (P - 1)
    tau: slice  # P - 1, scaled to [0, 1] within the frame interval
    tau_lo: np.ndarray
    tau_span: np.ndarray
    offset0: np.ndarray
    res_rows: slice = field(default_factory=lambda: slice(0, 0))
    res_track: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    res_frame: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    exprs: dict = field(default_factory=dict)


@cache
def _mode_functions(spec: HybridSpec, plan: TaylorPlan):
    """SX Functions per mode name: ``frame`` ((theta, dt) -> [Phi, c]), ``short`` and ``long``
    ((z, theta, h) -> z(h) for ``|h|`` up to one and two frames); per guard name: ``guard``
    ((z, theta) -> g) and ``rate`` ((z, theta) -> direction dg/dt in the guard's source mode);
    ``plate_rate`` (theta -> k_g/d_g)."""
    theta = ca.SX.sym("theta", len(PARAM_NAMES))
    z = ca.SX.sym("z", 4)
    h = ca.SX.sym("h")
    modes = affine_sym(theta)
    out = {"plate_rate": ca.Function("plate_rate", [theta], [modes["plate_rate"]])}
    for m in spec.modes:
        A, b = modes[m.model_mode]
        Phi, c = frame_transition(A, b, h, plan)
        out[("frame", m.name)] = ca.Function(f"frame_{m.name}", [theta, h], [Phi, c])
        for kind, n_sub in (("short", plan.n_short), ("long", plan.n_long)):
            out[(kind, m.name)] = ca.Function(
                f"{kind}_{m.name}", [z, theta, h], [state_step(A, b, z, h, n_sub)]
            )
    for gd in spec.guards:
        if gd.kind != "state":
            continue
        A, b = modes[spec.mode(gd.source).model_mode]
        gval = gd.function(z, theta)
        rate = gd.direction * ca.jtimes(gval, z, ca.mtimes(A, z) + b)
        out[("guard", gd.name)] = ca.Function(f"guard_{gd.name}", [z, theta], [gval])
        out[("rate", gd.name)] = ca.Function(f"rate_{gd.name}", [z, theta], [rate])
    return out


class Problem:
    """The NLP for ``setups`` sharing ``entries`` (module docstring). ``offset0`` per trial is
    the offsets' reference (their start), about which they are scaled."""

    def __init__(
        self,
        setups: list[TrialSetup],
        entries: list[ParamEntry],
        spec: HybridSpec,
        *,
        offset0: list | None = None,
    ):
        self.setups = list(setups)
        self.entries = list(entries)
        self.spec = spec
        alloc = _Alloc()
        self.p_scale = np.array([e.guess for e in entries], float)
        self.p_slice = alloc.take(
            len(entries),
            [e.lower / e.guess for e in entries],
            [e.upper / e.guess for e in entries],
        )
        self.layouts = []
        for i, st in enumerate(self.setups):
            ref = np.zeros(3) if offset0 is None else np.asarray(offset0[i], float)
            self.layouts.append(self._allocate(alloc, st, ref))
        self.n_w = alloc.n
        self.lbw = np.concatenate(alloc.lower)
        self.ubw = np.concatenate(alloc.upper)
        self.w = ca.MX.sym("w", self.n_w)
        # Numeric parameters of the NLP (changed without rebuilding): per trial the inverse noise
        # levels of the three tracks, per entry a prior mean and inverse prior sd (0: none).
        # ... and a weight per residual (1, or 0 to leave a sample out for a stage).
        n_tr = len(self.setups)
        self._frames = [self._residual_frames(st) for st in self.setups]
        n_res = sum(sum(len(k) for k in fr.values()) for fr in self._frames)
        n_head = 3 * n_tr + 2 * len(self.entries)
        self.par = ca.MX.sym("par", n_head + n_res)
        self._inv_sigma = [self.par[3 * i : 3 * i + 3] for i in range(n_tr)]
        self._prior_mean = self.par[3 * n_tr : n_head : 2]
        self._prior_weight = self.par[3 * n_tr + 1 : n_head : 2]
        self._weights = self.par[n_head:]
        self._build()

    def _allocate(self, alloc: _Alloc, st: TrialSetup, offset0) -> _Layout:
        seg, t = st.seg, st.trial.t
        P = seg.n_phases
        return _Layout(
            offsets=alloc.take(3),
            deltas=alloc.take(2) if st.time_offsets else None,
            plate0=alloc.take(1) if self.spec.mode(seg.modes[0]).plate == "relax" else None,
            nodes=alloc.take(4 * st.trial.n),
            switch=alloc.take(4 * (P - 1)),
            tau=alloc.take(P - 1, 0.0, 1.0),
            tau_lo=t[seg.last[:-1]],
            tau_span=t[seg.first[1:]] - t[seg.last[:-1]],
            offset0=offset0,
        )

    # ---------------------------------------------------------------------------- building
    def _theta(self, st: TrialSetup):
        p = self.w[self.p_slice] * self.p_scale
        parts = [
            p[st.param_index[name]] if name in st.param_index else ca.MX(float(st.fixed[name]))
            for name in PARAM_NAMES
        ]
        return ca.vertcat(*parts)

    def _plan(self, st: TrialSetup) -> TaylorPlan:
        """Taylor plan for the trial's steps over the corners of the parameters' bounds."""
        corners = []
        fit = [n for n in FIT_NAMES if n in st.param_index]
        for choice in range(2 ** len(fit)):
            th = {name: st.fixed[name] for name in PARAM_NAMES if name in st.fixed}
            for bit, name in enumerate(fit):
                e = self.entries[st.param_index[name]]
                th[name] = e.upper if (choice >> bit) & 1 else max(e.lower, 1e-9)
            corners.append([th[name] for name in PARAM_NAMES])
        return taylor_plan(np.array(corners), float(np.diff(st.trial.t).max()))

    def _build(self):
        res, g, lbg, ubg = [], [], [], []
        n_res = 0
        for i, (st, lay) in enumerate(zip(self.setups, self.layouts, strict=True)):
            size = sum(len(k) for k in self._frames[i].values())
            weights = self._weights[n_res : n_res + size]
            r, gi, lo, hi = self._build_trial(st, lay, self._inv_sigma[i], weights, self._frames[i])
            lay.res_rows = slice(n_res, n_res + r.shape[0])
            n_res += r.shape[0]
            res.append(r)
            g += gi
            lbg += lo
            ubg += hi
        self.residuals = ca.vertcat(*res)
        params = self.w[self.p_slice] * self.p_scale
        self.prior_residuals = (params - self._prior_mean) * self._prior_weight
        self.all_residuals = ca.vertcat(self.residuals, self.prior_residuals)
        self.g = ca.vertcat(*[ca.vec(x) for x in g])
        self.lbg = np.concatenate([np.ravel(x) for x in lbg])
        self.ubg = np.concatenate([np.ravel(x) for x in ubg])
        self.row_kind = np.concatenate([np.concatenate(lay.row_kinds) for lay in self.layouts])
        self.f = 0.5 * ca.sumsqr(self.all_residuals)
        self.n_res = n_res

    @staticmethod
    def _residual_frames(st: TrialSetup) -> dict:
        """Per track the frames whose marks enter the objective. The straddle frames' plate
        mark (and, with time offsets, toe mark) is left out: the massless plate's velocity jumps
        at a switch (as does v_t), so that sample would make the objective kinked in tau where
        tau crosses the frame time (the body's and toe's positions are continuously
        differentiable there), and IPOPT can cycle on a kink."""
        n = st.trial.n
        straddle = np.zeros(n, dtype=bool)
        straddle[st.seg.last[:-1] + 1] = True
        out = {}
        for key in TRACK_KEYS:
            marked = np.isfinite(st.trial.y[key])
            if key == "ground" or (key == "toe" and st.time_offsets):
                marked &= ~straddle
            out[key] = np.flatnonzero(marked)
        return out

    def _build_trial(self, st: TrialSetup, lay: _Layout, inv_sigma, weights, frames_of):
        w, spec, seg, trial = self.w, self.spec, st.seg, st.trial
        t, n, P = trial.t, trial.n, st.seg.n_phases
        theta = self._theta(st)
        plan = self._plan(st)
        fns = _mode_functions(spec, plan)
        scale = ca.DM(STATE_SCALE)
        X = ca.reshape(w[lay.nodes], 4, n) * ca.repmat(scale, 1, n)
        Z = ca.reshape(w[lay.switch], 4, P - 1) * ca.repmat(scale, 1, P - 1)
        tau = lay.tau_lo + lay.tau_span * w[lay.tau]
        offsets = lay.offset0 + _OFFSET_SCALE * w[lay.offsets]
        phase_of = seg.phase_of(n)
        mode_of = np.array([seg.modes[p] if p >= 0 else "" for p in phase_of])
        g, lbg, ubg = [], [], []
        kinds = lay.row_kinds = []

        def equal(expr, rows, kind="continuity"):
            g.append(expr)
            lbg.append(np.zeros(rows))
            ubg.append(np.zeros(rows))
            kinds.append(np.full(rows, kind))

        def unscale(expr, cnt):
            return expr * ca.repmat(ca.DM(1.0 / STATE_SCALE), 1, cnt)

        # Continuity within each phase, per mode, all frame pairs at once.
        same = (phase_of[1:] == phase_of[:-1]) & (phase_of[1:] >= 0)
        for m in spec.modes:
            k = np.flatnonzero(same & (mode_of[:-1] == m.name))
            if k.size == 0:
                continue
            Xa, Xb = X[:, list(k)], X[:, list(k + 1)]
            if trial.uniform:
                Phi, c = fns[("frame", m.name)](theta, trial.dt)
                pred = ca.mtimes(Phi, Xa) + ca.repmat(c, 1, k.size)
            else:
                h = ca.DM(np.diff(t)[k]).T
                pred = fns[("short", m.name)].map(k.size)(Xa, ca.repmat(theta, 1, k.size), h)
            equal(unscale(Xb - pred, k.size), 4 * k.size)
        # The plate's relaxation: per phase its start height and time.
        lam = fns["plate_rate"](theta)
        if lay.plate0 is not None:
            r_first = w[lay.plate0][0] * _OFFSET_SCALE
        else:
            r_first = ca.MX(0.0)
        R = ca.vertcat(r_first, Z[2, :].T) if P > 1 else ca.vertcat(r_first)
        T0 = ca.vertcat(ca.MX(float(t[0])), tau) if P > 1 else ca.vertcat(ca.MX(float(t[0])))
        relax = np.array([spec.mode(m).plate == "relax" for m in seg.modes])

        def plate_in(phases, frames):
            """Plate and its rate at ``frames`` as phases ``phases`` (one each) have it."""
            phases, frames = np.asarray(phases), np.asarray(frames)
            r = X[2, list(frames)].T
            rdot = X[3, list(frames)].T
            rel = relax[phases]
            if rel.any():
                ph, fr = list(phases[rel]), frames[rel]
                rr = R[ph] * ca.exp(-lam * (ca.DM(t[fr]) - T0[ph]))
                r = _scatter(r, np.flatnonzero(rel), rr, len(frames))
                rdot = _scatter(rdot, np.flatnonzero(rel), -lam * rr, len(frames))
            return r, rdot

        inside = np.flatnonzero(phase_of >= 0)
        plate_v, rate_v = plate_in(phase_of[inside], inside)
        plate = _scatter(ca.MX.zeros(n, 1), inside, plate_v, n)
        plate_rate = _scatter(ca.MX.zeros(n, 1), inside, rate_v, n)
        # Switches: the last frame of a phase carried to tau is the switch node; the switch node
        # carried on in the next mode is the next phase's first frame; the straddle frame between
        # them is on whichever side of tau it lies. Then the guard.
        for p_list, src in self._switch_groups(seg):
            idx = list(p_list)
            cnt = len(idx)
            nxt = spec.next_mode(src)
            last = seg.last[p_list]
            first = seg.first[p_list + 1]
            mid = last + 1
            thetas = ca.repmat(theta, 1, cnt)
            Zs = Z[:, idx]
            taus = tau[idx].T
            long_src = fns[("long", src)].map(cnt)
            long_nxt = fns[("long", nxt)].map(cnt)
            into = long_src(X[:, list(last)], thetas, taus - ca.DM(t[last]).T)
            equal(unscale(Zs - into, cnt), 4 * cnt)
            out = long_nxt(Zs, thetas, ca.DM(t[first]).T - taus)
            equal(unscale(X[:, list(first)] - out, cnt), 4 * cnt)
            after = taus <= ca.DM(t[mid]).T  # the straddle frame is in the next mode
            x_after = fns[("short", nxt)].map(cnt)(Zs, thetas, ca.DM(t[mid]).T - taus)
            x_before = fns[("short", src)].map(cnt)(Zs, thetas, ca.DM(t[mid]).T - taus)
            x_mid = ca.if_else(ca.repmat(after, 4, 1), x_after, x_before)
            equal(unscale(X[:, list(mid)] - x_mid, cnt), 4 * cnt)
            r_b, rd_b = plate_in(p_list, mid)
            r_a, rd_a = plate_in(p_list + 1, mid)
            plate = _scatter(plate, mid, ca.if_else(after.T, r_a, r_b), n)
            plate_rate = _scatter(plate_rate, mid, ca.if_else(after.T, rd_a, rd_b), n)
            gd = spec.guard_from(src)
            if gd.kind == "state":
                equal(fns[("guard", gd.name)].map(cnt)(Zs, thetas), cnt, "guard")
                g.append(fns[("rate", gd.name)].map(cnt)(Zs, thetas))
                lbg.append(np.zeros(cnt))
                ubg.append(np.full(cnt, np.inf))
                kinds.append(np.full(cnt, "direction"))
            else:  # a timer after the switch that entered this mode, when recorded
                timed = [
                    p for p in idx if p >= 1 and spec.guard_from(seg.modes[p - 1]).name == gd.after
                ]
                if timed:
                    before = [p - 1 for p in timed]
                    equal(tau[timed] - tau[before] - gd.delay_s, len(timed), "guard")
        # Residuals, track by track.
        res, tracks, frames = [], [], []
        deltas = w[lay.deltas] * _DELTA_SCALE if lay.deltas is not None else None
        preds = {
            "body": X[0, :].T,
            "toe": X[2, :].T + (deltas[0] * X[3, :].T if deltas is not None else 0),
            "ground": plate + (deltas[1] * plate_rate if deltas is not None else 0),
        }
        start = 0
        for j, key in enumerate(TRACK_KEYS):
            k = frames_of[key]
            wk = weights[start : start + k.size]
            start += k.size
            raw = preds[key][list(k)] + offsets[j] - ca.DM(trial.y[key][k])
            res.append(raw * inv_sigma[j] * wk)
            tracks.append(np.full(k.size, j))
            frames.append(k)
        lay.res_track = np.concatenate(tracks)
        lay.res_frame = np.concatenate(frames)
        lay.exprs = {
            "states": X.T,
            "plate": plate,
            "offsets": offsets,
            "tau": tau,
            "theta": theta,
            "predicted": ca.horzcat(*[preds[k] + offsets[j] for j, k in enumerate(TRACK_KEYS)]),
        }
        lay.plan = plan
        return ca.vertcat(*res), g, lbg, ubg

    @staticmethod
    def _switch_groups(seg: Segmentation):
        """Switch indices grouped by the mode they leave."""
        groups = {}
        for p in range(seg.n_phases - 1):
            groups.setdefault(seg.modes[p], []).append(p)
        return [(np.array(v), k) for k, v in groups.items()]

    # ---------------------------------------------------------------------------- numbers
    def functions(self) -> ca.Function:
        """``w ->`` per trial ``states (n, 4), plate (n,), offsets, tau, predicted (n, 3)``."""
        if not hasattr(self, "_fns"):
            outs = []
            for lay in self.layouts:
                e = lay.exprs
                outs += [e["states"], e["plate"], e["offsets"], e["tau"], e["predicted"]]
            self._fns = ca.Function("outputs", [self.w], outs)
        return self._fns

    def evaluate(self, w: np.ndarray) -> list[dict]:
        out = self.functions()(np.asarray(w, float))
        out = out if isinstance(out, list | tuple) else [out]
        keys = ("states", "plate", "offsets", "tau", "predicted")
        res = []
        for i in range(len(self.layouts)):
            vals = [np.array(o) for o in out[5 * i : 5 * i + 5]]
            d = dict(zip(keys, vals, strict=True))
            for k in ("plate", "offsets", "tau"):
                d[k] = d[k].ravel()
            res.append(d)
        return res

    def parameters(
        self, sigmas: list | None = None, priors: list | None = None, weights=None
    ) -> np.ndarray:
        """The NLP's parameter vector: ``sigmas`` per trial ``{track: sigma [m]}`` (default: the
        setups'), ``priors`` per entry ``(mean, sd)`` or None (default: the entries'),
        ``weights`` one per residual (default 1)."""
        sigmas = sigmas if sigmas is not None else [st.sigma for st in self.setups]
        priors = priors if priors is not None else [e.prior for e in self.entries]
        out = []
        for sig in sigmas:
            out += [1.0 / float(sig[k]) for k in TRACK_KEYS]
        for prior in priors:
            out += [0.0, 0.0] if prior is None else [float(prior[0]), 1.0 / float(prior[1])]
        w = np.ones(self.n_res) if weights is None else np.asarray(weights, float)
        return np.concatenate([np.array(out), w])

    def near_switch_weights(self, margin: int = 2) -> np.ndarray:
        """Residual weights that leave out every mark within ``margin`` frames of a switch
        window (its straddle frame and the frames around it), 1 elsewhere."""
        out = []
        for st, lay in zip(self.setups, self.layouts, strict=True):
            near = np.zeros(st.trial.n, dtype=bool)
            for mid in st.seg.last[:-1] + 1:
                near[max(0, mid - 1 - margin) : mid + 2 + margin] = True
            out.append(np.where(near[lay.res_frame], 0.0, 1.0))
        return np.concatenate(out)

    def constraint_values(self, w: np.ndarray) -> np.ndarray:
        if not hasattr(self, "_gfn"):
            self._gfn = ca.Function("g", [self.w], [self.g])
        return np.array(self._gfn(np.asarray(w, float))).ravel()

    def residual_values(self, w: np.ndarray, par: np.ndarray | None = None) -> np.ndarray:
        """Weighted data residuals then prior residuals at ``w``."""
        if not hasattr(self, "_rfn"):
            self._rfn = ca.Function("r", [self.w, self.par], [self.all_residuals])
        par = self.parameters() if par is None else par
        return np.array(self._rfn(np.asarray(w, float), par)).ravel()

    def params_of(self, w: np.ndarray) -> np.ndarray:
        return np.asarray(w, float)[self.p_slice] * self.p_scale

    def pack(self, values: Values) -> np.ndarray:
        """The decision vector of ``values`` (switch times clipped into their intervals)."""
        w = np.zeros(self.n_w)
        w[self.p_slice] = np.asarray(values.params, float) / self.p_scale
        for i, lay in enumerate(self.layouts):
            w[lay.offsets] = (np.asarray(values.offsets[i]) - lay.offset0) / _OFFSET_SCALE
            if lay.deltas is not None:
                w[lay.deltas] = np.asarray(values.deltas[i]) / _DELTA_SCALE
            if lay.plate0 is not None:
                w[lay.plate0] = values.plate0[i] / _OFFSET_SCALE
            w[lay.nodes] = (np.asarray(values.states[i]) / STATE_SCALE).ravel()
            w[lay.switch] = (np.asarray(values.switch_states[i]) / STATE_SCALE).ravel()
            u = (np.asarray(values.tau[i]) - lay.tau_lo) / lay.tau_span
            w[lay.tau] = np.clip(u, 0.0, 1.0)
        return w

    def unpack(self, w: np.ndarray) -> Values:
        """The assignment-free :class:`Values` of a decision vector."""
        w = np.asarray(w, float)
        out = Values(self.params_of(w), [], [], [], [], [], [])
        for lay, e in zip(self.layouts, self.evaluate(w), strict=True):
            out.offsets.append(e["offsets"])
            out.deltas.append(
                w[lay.deltas] * _DELTA_SCALE if lay.deltas is not None else np.zeros(2)
            )
            out.plate0.append(
                float(w[lay.plate0][0]) * _OFFSET_SCALE if lay.plate0 is not None else 0.0
            )
            out.states.append(e["states"])
            out.switch_states.append(w[lay.switch].reshape(-1, 4) * STATE_SCALE)
            out.tau.append(e["tau"])
        return out

    def taus_at_bounds(self, w: np.ndarray) -> list[np.ndarray]:
        """Per trial, ``-1`` / ``+1`` where a switch time sits on its lower / upper bound."""
        w = np.asarray(w, float)
        out = []
        for lay in self.layouts:
            u = w[lay.tau]
            out.append(np.where(u < _AT_BOUND, -1, np.where(u > 1 - _AT_BOUND, 1, 0)))
        return out


def _scatter(base, idx: np.ndarray, values, n: int):
    """``base`` with the entries ``idx`` replaced by ``values`` (MX column vectors)."""
    mask = np.zeros(n)
    mask[idx] = 1.0
    full = ca.MX.zeros(n, 1)
    full[list(idx)] = values
    return base * ca.DM(1.0 - mask) + full


@dataclass
class SolveResult:
    """The solution: ``problem`` (its final frame-to-phase assignment), its ``solver``, ``w``,
    ``values``, IPOPT's ``status``, the NLPs solved, IPOPT ``iterations`` in all, wall
    ``seconds``, the objective, the constraint multipliers ``lam_g``."""

    problem: Problem
    solver: NLPSolver
    sigmas: list
    w: np.ndarray
    values: Values
    status: str
    nlps: int
    iterations: int
    seconds: float
    objective: float
    lam_g: np.ndarray = field(repr=False, default=None)


class NLPSolver:
    """IPOPT on a :class:`Problem` with the generalized Gauss-Newton Hessian ``J^T J`` of the
    residuals (the constraints' curvature left out: Bock's method for multiple shooting, as in
    CasADi's own system-identification example), built once and called with different starts
    and constraint bounds."""

    def __init__(self, problem: Problem, options: dict | None = None):
        self.problem = problem
        self.options = dict(options or {})
        w = problem.w
        par = problem.par
        J = ca.jacobian(problem.all_residuals, w)
        self.jac_res = ca.Function("jac_res", [w, par], [problem.all_residuals, J])
        sigma = ca.MX.sym("sigma")
        lam = ca.MX.sym("lam", problem.g.shape[0])
        hess = ca.Function(
            "nlp_hess_l",
            [w, par, sigma, lam],
            [sigma * (ca.triu(ca.mtimes(J.T, J)) + self._damping(problem))],
            ["x", "p", "lam_f", "lam_g"],
            ["hess_gamma_x_x"],
        )
        self._hess = hess
        self._nlp = {"x": w, "p": par, "f": problem.f, "g": problem.g}
        self._solvers = {}
        self.par = problem.parameters()

    def _damping(self, problem: Problem):
        """A small Levenberg-Marquardt term on the parameters (scaled units), from the option
        ``damping`` (default 0): it shortens the first steps from a poor start."""
        eps = float(self.options.get("damping", 0.0))
        if eps <= 0:
            return ca.DM(problem.n_w, problem.n_w)
        idx = np.arange(problem.n_w)[problem.p_slice]
        out = ca.DM(problem.n_w, problem.n_w)
        for i in idx:
            out[int(i), int(i)] = eps
        return out

    def _solver(self, kind: str):
        """IPOPT instances (created on first use): ``tight`` (the default) and ``loose`` (the
        first stage, where only the switches' places are needed)."""
        if kind not in self._solvers:
            opts = _ipopt_options(self.options)
            opts["hess_lag"] = self._hess
            if kind == "loose":
                opts.update(
                    {"ipopt.tol": 1e-6, "ipopt.acceptable_tol": 1e-4, "ipopt.acceptable_iter": 3}
                )
            elif kind == "warm":
                opts.update(
                    {
                        "ipopt.warm_start_init_point": "yes",
                        "ipopt.mu_init": 1e-6,
                        "ipopt.warm_start_bound_push": 1e-9,
                        "ipopt.warm_start_bound_frac": 1e-9,
                        "ipopt.warm_start_slack_bound_push": 1e-9,
                        "ipopt.warm_start_slack_bound_frac": 1e-9,
                        "ipopt.warm_start_mult_bound_push": 1e-9,
                    }
                )
            self._solvers[kind] = ca.nlpsol(f"identify_{kind}", "ipopt", self._nlp, opts)
        return self._solvers[kind]

    def __call__(
        self,
        w0: np.ndarray,
        *,
        guards: bool = True,
        lbx=None,
        ubx=None,
        par=None,
        kind: str = "tight",
    ):
        """Solve from ``w0``; ``par`` the NLP parameters (default: :attr:`par`, the setups'
        noise levels and the entries' priors); ``lbx``/``ubx`` to fix some unknowns; ``kind``
        ``"tight"`` or ``"loose"``."""
        pb = self.problem
        lbg, ubg = pb.lbg.copy(), pb.ubg.copy()
        if not guards:
            off = np.isin(pb.row_kind, ("guard", "direction"))
            lbg[off], ubg[off] = -np.inf, np.inf
        args = dict(
            x0=w0,
            p=self.par if par is None else par,
            lbx=pb.lbw if lbx is None else lbx,
            ubx=pb.ubw if ubx is None else ubx,
            lbg=lbg,
            ubg=ubg,
        )
        nlp = self._solver(kind)
        sol = nlp(**args)
        stats = nlp.stats()
        return np.array(sol["x"]).ravel(), float(sol["f"]), np.array(sol["lam_g"]).ravel(), stats

    def smooth(self, w0: np.ndarray, *, process_sd: float = 0.1) -> np.ndarray:
        """The start refined by one linear least-squares solve over the node and switch states
        with the parameters, offsets and switch times held: the data residuals plus every
        equality constraint weighted by ``1 / process_sd`` (in scaled state units, a process
        noise: a Kalman smoother of the data with the model at the start parameters). Nodes
        then follow the data and agree with each other and the guards as far as the start
        parameters allow, which is a far better start than positions and finite differences
        (the toe's velocity jumps by ~1 m/s within a frame at lift-off)."""
        import scipy.sparse as sp
        import scipy.sparse.linalg as spl

        pb = self.problem
        free = np.zeros(pb.n_w, dtype=bool)
        for lay in pb.layouts:
            free[lay.nodes] = True
            free[lay.switch] = True
        r, J, G = self.jacobians(w0)
        g = pb.constraint_values(w0)
        eq = pb.lbg == pb.ubg
        weight = 1.0 / process_sd
        A = sp.vstack([J[:, free], weight * G[eq][:, free]]).tocsc()
        b = np.concatenate([r, weight * (g[eq] - pb.lbg[eq])])
        H = (A.T @ A).tocsc() + 1e-10 * sp.identity(int(free.sum()), format="csc")
        dw = spl.spsolve(H, -(A.T @ b), permc_spec="MMD_AT_PLUS_A")
        w = np.array(w0, float)
        w[free] += dw
        return w

    def jacobians(self, w: np.ndarray, par=None):
        """Residuals ``r`` (data then priors), their Jacobian ``J`` and the constraint Jacobian
        ``G`` at ``w`` (scipy CSC matrices)."""
        par = self.par if par is None else par
        r, J = self.jac_res(np.asarray(w, float), par)
        if not hasattr(self, "_jac_g"):
            any_solver = next(iter(self._solvers.values()), None) or self._solver("tight")
            self._jac_g = any_solver.get_function("nlp_jac_g")
        out = self._jac_g(np.asarray(w, float), par)
        G = out[1] if isinstance(out, list | tuple) else out
        return np.array(r).ravel(), J.sparse(), ca.DM(G).sparse()


def _ipopt_options(options: dict) -> dict:
    return {
        "print_time": bool(options.get("print_time", False)),
        "ipopt.print_level": int(options.get("print_level", 0)),
        "ipopt.sb": "yes",
        "ipopt.tol": float(options.get("tol", 1e-9)),
        "ipopt.acceptable_tol": float(options.get("acceptable_tol", 1e-7)),
        "ipopt.acceptable_iter": 5,
        "ipopt.max_iter": int(options.get("max_iter", 150)),
        "ipopt.mu_strategy": "adaptive",
        "ipopt.constr_viol_tol": 1e-10,
    }


def _check(stats, stage: str, problem=None, w=None, fval=None, guards=True) -> tuple[str, int]:
    """IPOPT's status and iterations; raises :class:`ConvergenceError` unless it converged. A
    point IPOPT cannot improve further but that satisfies every constraint to 1e-9 with a
    vanishing objective (below 1e-12 per sample: noise-free data) is a global minimum of the
    sum of squares and is accepted (status ``Zero_Residual``)."""
    status = str(stats.get("return_status", "?"))
    iters = int(stats.get("iter_count", 0))
    if not (stats.get("success") or status == "Solved_To_Acceptable_Level") and w is not None:
        g = problem.constraint_values(w)
        lbg, ubg = problem.lbg, problem.ubg
        check = np.ones(len(g), dtype=bool)
        if not guards:
            check = ~np.isin(problem.row_kind, ("guard", "direction"))
        viol = np.maximum(lbg - g, 0) + np.maximum(g - ubg, 0)
        if viol[check].max(initial=0.0) < 1e-9 and fval < 1e-12 * max(problem.n_res, 1):
            return "Zero_Residual", iters
    if not (stats.get("success") or status == "Solved_To_Acceptable_Level"):
        raise ConvergenceError(
            f"the optimizer did not converge ({stage}: {status.replace('_', ' ').lower()} "
            f"after {iters} iterations)"
        )
    return status, iters


def solve(
    problem: Problem,
    values: Values,
    *,
    rebuild,
    options: dict | None = None,
    max_moves: int = 6,
    sigmas: list | None = None,
    priors: list | None = None,
    solver: NLPSolver | None = None,
) -> SolveResult:
    """Solve in two stages (``rebuild(setups) -> Problem`` makes the problem of a new
    assignment; :class:`ConvergenceError` when IPOPT fails):

    1. From the smoothed start (:meth:`NLPSolver.smooth`), with the guards relaxed and the marks
       within two frames of each switch window left out: nothing forces the switch times and
       the frames a window may put in the wrong mode do not pull the fit. Each switch's window
       is then centred on where the fitted trajectory crosses its guard
       (:func:`guard_crossings`); repeated (at most ``stage1_passes``, 3) until no window moves.
    2. With the guards, from that solution. A switch time that still ends on a window edge means
       the guard lies beyond it: the window moves one frame that way and the NLP is solved again
       (at most ``max_moves`` times).

    ``options["two_stage"] = False`` skips stage 1 (a start that already fits, e.g. to re-weight);
    ``sigmas`` and ``priors`` set the NLP's parameters (:meth:`Problem.parameters`); ``solver``
    an existing :class:`NLPSolver` of ``problem`` to reuse.
    """
    options = dict(options or {})
    start = time.perf_counter()

    def new_solver(pb):
        sv = NLPSolver(pb, options)
        sv.par = pb.parameters(sigmas, priors)
        return sv

    if solver is None or solver.problem is not problem:
        solver = new_solver(problem)
    else:
        solver.par = problem.parameters(sigmas, priors)
    w0 = problem.pack(values)
    if options.get("smooth", True) and options.get("two_stage", True):
        w0 = solver.smooth(w0)
    iterations = nlps = 0
    if options.get("two_stage", True):
        stage1_seen = {_key(problem.setups)}
        for _ in range(int(options.get("stage1_passes", 3))):
            # the marks near the switches are left out: a window that misses its switch puts a
            # frame or two in the wrong mode, which would otherwise pull the whole fit
            stage1 = problem.parameters(sigmas, priors, problem.near_switch_weights())
            w, fval, lam, stats = solver(w0, guards=False, kind="loose", par=stage1)
            _, it = _check(stats, "fit without guards", problem, w, fval, guards=False)
            iterations += it
            nlps += 1
            values = problem.unpack(w)
            moved = []
            for i, st in enumerate(problem.setups):
                crossing = guard_crossings(problem, w, i, values)
                moved.append(_recentred(st, crossing))
                values.tau[i] = np.where(np.isfinite(crossing), crossing, values.tau[i])
            key = _key(moved)
            if key != _key(problem.setups):
                problem = rebuild(moved)
                solver = new_solver(problem)
            w0 = problem.pack(values)
            if key in stage1_seen:  # the windows stay (or return) where they were
                break
            stage1_seen.add(key)
    seen = set()
    for attempt in range(max_moves + 1):
        w, fval, lam, stats = solver(w0)
        status, it = _check(stats, "fit", problem, w, fval)
        iterations += it
        nlps += 1
        values = problem.unpack(w)
        seen.add(_key(problem.setups))
        flags = problem.taus_at_bounds(w)
        if attempt == max_moves or not any(f.any() for f in flags):
            break
        new = [_moved(st, f) for st, f in zip(problem.setups, flags, strict=True)]
        if _key(new) in seen:  # a switch exactly on a window edge: either side is optimal
            break
        problem = rebuild(new)
        solver = new_solver(problem)
        w0 = problem.pack(values)
    return SolveResult(
        problem=problem,
        solver=solver,
        sigmas=sigmas or [st.sigma for st in problem.setups],
        w=w,
        values=values,
        status=status,
        nlps=nlps,
        iterations=iterations,
        seconds=time.perf_counter() - start,
        objective=fval,
        lam_g=lam,
    )


def guard_crossings(problem: Problem, w: np.ndarray, i: int, values: Values, window: int = 6):
    """Per switch of trial ``i`` at ``w``: the time where the mode it leaves, carried on exactly
    (``scipy.linalg.expm``) from the fitted state at that phase's last frame, crosses the guard
    in its direction, searched from ``window`` frames before to ``window`` frames after; NaN if
    none. A timer: the switch before it plus the delay."""
    import scipy.linalg

    from hasta_ctrl.model import affine_matrices

    st = problem.setups[i]
    seg, t, spec = st.seg, st.trial.t, problem.spec
    theta = _theta_values(problem, w, st)
    A_f, b_f, A_s, b_s = affine_matrices(theta[None, :])
    mats = {0: (A_f[0], b_f[0]), 1: (A_s[0], b_s[0])}
    dt = float(np.median(np.diff(t)))
    sub = 8
    h = dt / sub
    steps = {}
    for mode, (A, b) in mats.items():  # one step forward and back per mode
        M = np.zeros((5, 5))
        M[:4, :4], M[:4, 4] = A, b
        steps[mode] = (scipy.linalg.expm(M * h), scipy.linalg.expm(-M * h))
    states = values.states[i]
    out = np.full(seg.n_phases - 1, np.nan)
    for p in range(seg.n_phases - 1):
        gd = spec.guard_from(seg.modes[p])
        if gd.kind == "timer":
            if p >= 1 and spec.guard_from(seg.modes[p - 1]).name == gd.after:
                base = out[p - 1] if np.isfinite(out[p - 1]) else values.tau[i][p - 1]
                out[p] = base + gd.delay_s
            continue
        fwd, bwd = steps[spec.mode(seg.modes[p]).model_mode]
        k = int(seg.last[p])
        back = min(window, k - int(seg.first[p])) * sub
        ahead = window * sub
        zs = np.empty((back + ahead + 1, 4))
        cur = np.append(states[k], 1.0)
        zs[back] = cur[:4]
        for j in range(1, back + 1):
            cur = bwd @ cur
            zs[back - j] = cur[:4]
        cur = np.append(states[k], 1.0)
        for j in range(1, ahead + 1):
            cur = fwd @ cur
            zs[back + j] = cur[:4]
        s = (np.arange(len(zs)) - back) * h
        gv = (
            gd.direction
            * np.array(gd.function.map(len(s))(zs.T, np.tile(theta[:, None], len(s)))).ravel()
        )
        cross = np.flatnonzero((gv[:-1] < 0) & (gv[1:] >= 0))
        if cross.size:
            j = int(cross[0])
            frac = -gv[j] / (gv[j + 1] - gv[j])
            out[p] = t[k] + s[j] + frac * h
    return out


def _theta_values(problem: Problem, w: np.ndarray, st: TrialSetup) -> np.ndarray:
    p = problem.params_of(w)
    return np.array(
        [p[st.param_index[n]] if n in st.param_index else st.fixed[n] for n in PARAM_NAMES]
    )


def _recentred(st: TrialSetup, crossings: np.ndarray) -> TrialSetup:
    """The setup with each switch's straddle frame moved to the frame nearest to its guard
    crossing, unless the crossing is within 3/4 of a frame of the current straddle frame
    (phases keep at least one frame; NaN keeps the window)."""
    t = st.trial.t
    first, last = st.seg.first.copy(), st.seg.last.copy()
    tau = st.seg.tau.copy()
    for p, tc in enumerate(crossings):
        if not np.isfinite(tc):
            continue
        here = int(last[p]) + 1
        if abs(tc - t[here]) <= 0.75 * (t[here + 1] - t[here - 1]) / 2:
            tau[p] = tc  # well inside its window already: keep it (no flip-flopping)
            continue
        mid = int(np.argmin(np.abs(t - tc)))
        mid = int(np.clip(mid, first[p] + 1, last[p + 1] - 1))
        last[p] = mid - 1
        first[p + 1] = mid + 1
        tau[p] = tc
    return replace(st, seg=st.seg.with_bounds(first, last, tau))


def _key(setups) -> tuple:
    return tuple(tuple(int(v) for v in st.seg.last) for st in setups)


def _moved(st: TrialSetup, flags: np.ndarray) -> TrialSetup:
    """The setup with each flagged switch's boundary frame moved to the other phase."""
    first, last = st.seg.first.copy(), st.seg.last.copy()
    for p in np.flatnonzero(flags):
        step = 1 if flags[p] > 0 else -1
        if first[p] <= last[p] + step and first[p + 1] + step <= last[p + 1]:
            last[p] += step
            first[p + 1] += step
    return replace(st, seg=st.seg.with_bounds(first, last, st.seg.tau))
