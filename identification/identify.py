"""Identify leg damping ``d_l`` and the ground ``(k_g, d_g)`` from tracked hopping videos.

The problem (docs/identification.md): every trial's three marker tracks are fitted by the
hybrid model of docs/model.md with multiple shooting (:mod:`identification.shooting`); the
unknowns are the parameters, the marker offsets, the node states and the switch times. Trials
share parameters as their manifest says: the same ``ground`` shares ``(k_g, d_g)``, the same
``k_l`` shares ``d_l``.

Steps of :func:`identify`:

1. read and segment every trial (:mod:`identification.segment`), start values from the data
   (:mod:`identification.initial`);
2. solve (video only), re-estimate each track's noise level from its residuals and re-solve
   while a level changes by more than 2 % (at most twice); the intervals use the re-estimated
   levels;
3. 95 % intervals from the Gauss-Newton covariance (:mod:`identification.intervals`), and on
   request profile-likelihood intervals for ``d_l`` and ``d_g``;
4. with an emulator calibration (``mapping.json`` and the trial's gains): priors on ``k_g`` and
   ``d_g`` from :func:`identification.calibration.ground_from_gains` with the map's uncertainty,
   a combined solve, and each parameter's video-only estimate, prior and combined estimate side
   by side, flagged when video and prior disagree (``|difference| > 1.96`` combined standard
   deviations).

Bad input raises ``ValueError`` subclasses naming the trial (:class:`TrialError`, a missing
track, too few hops, no contact) or :class:`IdentificationError` (a solve that does not converge,
a parameter on its search bound, an inconsistent manifest).
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from identification.segment import TRACK_KEYS, TrialData, TrialError

__all__ = [
    "IdentificationError",
    "TrialSpec",
    "IdentifyOptions",
    "Estimate",
    "TrialResult",
    "Identification",
    "identify",
    "read_manifest",
    "prior_from_mapping",
    "DEFAULT_GUESS",
    "SCHEMA",
]

SCHEMA = "hasta-identified/1"
#: Start values when none are given and no prior is used (Table I's defaults).
DEFAULT_GUESS = {"d_l": 35.0, "k_g": 4400.0, "d_g": 35.0}
#: Smallest noise level used to weight a track [m] (10 um: below any video's resolution; keeps
#: noise-free synthetic data well scaled).
SIGMA_FLOOR = 1e-5
#: Re-solve after re-estimating the noise levels only if one changed by more than this.
REWEIGHT_TOL = 0.02
#: Search range of each parameter, as factors of its start value (E_in: of its nominal value).
SEARCH = {"d_l": (0.0, 3.0), "k_g": (0.25, 3.0), "d_g": (0.25, 3.0), "E_in": (0.8, 1.2)}
_UNITS = {"d_l": "N s/m", "k_g": "N/m", "d_g": "N s/m", "E_in": "J"}


class IdentificationError(ValueError):
    """The identification cannot give an answer (the message says why)."""


@dataclass(frozen=True)
class TrialSpec:
    """One trial: ``source`` (a Tracker file, or a frame as ``read_tracker`` returns it), its
    leg stiffness ``k_l`` [N/m] and nominal energy input ``E_in`` [J], the ``ground`` it shares
    with other trials (a name), the emulator gains ``K_p``, ``K_d`` if known, and a ``name``."""

    source: object
    k_l: float
    E_in: float
    ground: str = "ground"
    K_p: float | None = None
    K_d: float | None = None
    name: str | None = None

    def label(self) -> str:
        if self.name:
            return self.name
        return Path(str(self.source)).name if isinstance(self.source, str | Path) else "trial"


@dataclass(frozen=True)
class IdentifyOptions:
    """Settings of :func:`identify`.

    ``robot_guards``: the robot's lift-off (a timer ``liftoff_delay_s`` after touchdown)
    instead of the model's (leg length ``l``). ``fit_E_in``: estimate each trial's ``E_in``
    (within +-20 % of its nominal value). ``time_offsets``: estimate the toe's and plate's time
    offsets against the body track. ``profile``: profile-likelihood intervals for ``d_l`` and
    ``d_g``. ``guess``: start values (``d_l``, ``k_g``, ``d_g``). ``robot``: masses and rest
    length (a ``RobotParams``; Table I by default). ``tracks``: track names
    ``{"body", "toe", "ground"}``. ``reweight``: re-estimate the noise level per track.
    """

    robot_guards: bool = False
    liftoff_delay_s: float = 0.150
    fit_E_in: bool = False
    time_offsets: bool = False
    profile: bool = False
    guess: dict | None = None
    robot: object = None
    tracks: dict | None = None
    reweight: bool = True
    max_iter: int = 150


@dataclass(frozen=True)
class Estimate:
    """One parameter of one group: ``value``, standard error ``se`` and 95 % interval ``ci95``
    (Gauss-Newton); ``profile_ci95`` when asked for."""

    name: str
    group: str
    value: float
    se: float
    ci95: tuple[float, float]
    profile_ci95: tuple[float, float] | None = None

    def to_dict(self) -> dict:
        out = {
            "value": self.value,
            "ci95": [self.ci95[0], self.ci95[1]],
            "se": self.se,
            "unit": _UNITS[self.name],
        }
        if self.profile_ci95 is not None:
            out["profile_ci95"] = [_num(self.profile_ci95[0]), _num(self.profile_ci95[1])]
        return out


@dataclass
class TrialResult:
    """Per-trial outcome: offsets [m], time offsets [s], ``E_in`` used or estimated, the noise
    level and RMS residual per track [m], the phases and switches found, and the measured and
    fitted tracks on the frame grid."""

    name: str
    k_l: float
    ground: str
    E_in: float
    E_in_se: float | None
    offsets: dict
    time_offsets: dict | None
    sigma: dict
    rms: dict
    phases: list
    switches: list
    t: np.ndarray
    measured: dict
    fitted: dict
    modes: np.ndarray
    n_marked: dict

    def to_dict(self) -> dict:
        out = {
            "name": self.name,
            "k_l": self.k_l,
            "ground": self.ground,
            "E_in": {"value": self.E_in, "se": self.E_in_se, "fitted": self.E_in_se is not None},
            "offsets_m": self.offsets,
            "noise_m": self.sigma,
            "rms_residual_m": self.rms,
            "marked_frames": self.n_marked,
            "n_frames": int(len(self.t)),
            "phases": self.phases,
            "switches": self.switches,
        }
        if self.time_offsets is not None:
            out["time_offsets_s"] = self.time_offsets
        return out


@dataclass
class Identification:
    """The result of :func:`identify` (see :meth:`to_json` for the schema)."""

    kind: str
    model: str
    estimates: list
    video_only: list | None
    priors: dict | None
    agreement: dict | None
    trials: list
    solver: dict
    problem: object = field(repr=False, default=None)

    def estimate(self, name: str, group: str | None = None) -> Estimate:
        for e in self.estimates:
            if e.name == name and (group is None or e.group == group):
                return e
        raise KeyError(f"{name}[{group}]")

    def _block(self, ests: list) -> dict:
        """``{name: {...}}`` for a single trial, ``{name: {group: {...}}}`` for a manifest."""
        out: dict = {}
        for e in ests:
            if e.name == "E_in":
                continue
            if self.kind == "trial":
                out[e.name] = e.to_dict()
            else:
                out.setdefault(e.name, {})[e.group] = e.to_dict()
        return out

    def to_json(self) -> dict:
        """The ``identified.json`` document (docs/identification.md, "Outputs")."""
        out = {"schema": SCHEMA, "kind": self.kind, "model": self.model}
        out.update(self._block(self.estimates))
        out["estimate"] = "combined" if self.priors else "video_only"
        if self.priors:
            out["video_only"] = self._block(self.video_only)
            out["prior"] = self.priors
            out["agreement"] = self.agreement
        out["trials"] = [t.to_dict() for t in self.trials]
        out["solver"] = self.solver
        return out

    def residual_rows(self) -> list[dict]:
        """One row per marked sample: trial, frame, t_s, track, measured, fitted, residual [m],
        mode."""
        rows = []
        for tr in self.trials:
            for key in TRACK_KEYS:
                meas, fit = tr.measured[key], tr.fitted[key]
                for k in np.flatnonzero(np.isfinite(meas)):
                    rows.append(
                        {
                            "trial": tr.name,
                            "frame": int(k),
                            "t_s": float(tr.t[k]),
                            "track": key,
                            "measured_m": float(meas[k]),
                            "fitted_m": float(fit[k]),
                            "residual_m": float(meas[k] - fit[k]),
                            "mode": str(tr.modes[k]),
                        }
                    )
        return rows

    def summary(self) -> str:
        """A few lines for the terminal."""
        lines = []
        width = max(len(_label(e)) for e in self.estimates)
        head = "video + prior" if self.priors else "estimate"
        lines.append(f"{'':{width}}  {head:>12}  {'95 % interval':>27}")
        for e in self.estimates:
            unit = _UNITS[e.name]
            lo, hi = e.ci95
            line = f"{_label(e):{width}}  {e.value:12.5g}  [{lo:11.5g}, {hi:11.5g}] {unit}"
            if e.profile_ci95 is not None:
                plo, phi = e.profile_ci95
                line += f"  profile [{plo:.5g}, {phi:.5g}]"
            lines.append(line)
        if self.priors:
            lines.append("video only vs emulator calibration:")
            for e in self.video_only:
                key = _label(e)
                if key not in self.priors:
                    continue
                pr = self.priors[key]
                ag = self.agreement[key]
                flag = "agree" if ag["agree"] else "DISAGREE"
                lines.append(
                    f"  {key:{width}}  video {e.value:.5g} +- {e.se:.2g}   calibration "
                    f"{pr['value']:.5g} +- {pr['sd']:.2g}   z = {ag['z']:+.2f}  {flag}"
                )
        for tr in self.trials:
            rms = ", ".join(f"{k} {1e3 * v:.3f}" for k, v in tr.rms.items())
            n_st = sum(1 for p in tr.phases if p["mode"] == "stance")
            lines.append(f"{tr.name}: {n_st} stances, RMS residual [mm] {rms}")
        s = self.solver
        lines.append(
            f"solver: {s['status']}, {s['nlps']} NLPs, {s['iterations']} IPOPT iterations, "
            f"{s['seconds']:.2f} s"
        )
        return "\n".join(lines)


def _label(e: Estimate) -> str:
    return e.name if e.group in ("", "trial") else f"{e.name}[{e.group}]"


def _num(x: float):
    return None if x is None or not math.isfinite(x) else float(x)


# --------------------------------------------------------------------------------- manifest
def read_manifest(path) -> list[TrialSpec]:
    """A manifest CSV ``file,k_l,E_in,ground[,K_p,K_d]`` (paths relative to it) as trials.
    Bad columns or values raise ``ValueError`` naming the manifest, row and column."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise FileNotFoundError(2, "manifest not found", str(path)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot read manifest {path}: {exc}") from None
    reader = csv.DictReader(text.splitlines())
    cols = [c.strip() for c in (reader.fieldnames or [])]
    missing = [c for c in ("file", "k_l", "E_in", "ground") if c not in cols]
    if missing:
        raise ValueError(f"manifest {path}: missing column(s) {', '.join(missing)}")
    specs = []
    seen: dict[str, int] = {}
    for row_no, raw in enumerate(reader, start=2):
        row = {(k or "").strip(): (v or "").strip() for k, v in raw.items()}
        if not any(row.values()):
            continue

        def number(col, required=True, row=row, row_no=row_no):
            v = row.get(col, "")
            if v == "":
                if required:
                    raise ValueError(f"manifest {path}: row {row_no}: {col} is empty")
                return None
            try:
                x = float(v)
            except ValueError:
                raise ValueError(
                    f"manifest {path}: row {row_no}: {col} = {v!r} is not a number"
                ) from None
            if not math.isfinite(x) or x <= 0:
                raise ValueError(
                    f"manifest {path}: row {row_no}: {col} must be a finite number > 0, got "
                    f"{v if len(v) <= 30 else v[:20] + '...'!r}"
                )
            return x

        if not row["file"]:
            raise ValueError(f"manifest {path}: row {row_no}: file is empty")
        if not row["ground"]:
            raise ValueError(f"manifest {path}: row {row_no}: ground is empty")
        file = (path.parent / row["file"]).resolve()
        if not file.is_file():
            raise FileNotFoundError(2, f"manifest {path}: row {row_no}: file not found", str(file))
        if str(file) in seen:  # counted twice, the same data would narrow every interval
            raise ValueError(
                f"manifest {path}: row {row_no}: {row['file']} is the trial of row "
                f"{seen[str(file)]} again; list each trial once"
            )
        seen[str(file)] = row_no
        K_p, K_d = number("K_p", False), number("K_d", False)
        if (K_p is None) != (K_d is None):
            raise ValueError(f"manifest {path}: row {row_no}: give both K_p and K_d or neither")
        specs.append(
            TrialSpec(
                source=str(file),
                k_l=number("k_l"),
                E_in=number("E_in"),
                ground=row["ground"],
                K_p=K_p,
                K_d=K_d,
                name=row["file"],
            )
        )
    if not specs:
        raise ValueError(f"manifest {path}: no trials")
    return specs


# ------------------------------------------------------------------------------------ priors
def prior_from_mapping(mapping, K_p: float, K_d: float) -> dict:
    """Priors ``{"k_g": (mean, sd), "d_g": (mean, sd)}`` from a calibration's maps at the gains.

    The mean is the map's value (:func:`identification.calibration.ground_from_gains`); the
    variance is the map line's own (from its coefficient covariance at that gain) plus the
    between-trial scatter about it (``between_trial_sd``; else the map's residual scatter), so
    the prior describes the ground of one session, not only the mean line.
    """
    from identification.calibration import GroundMapping, ground_from_gains, load_mapping

    m = mapping if isinstance(mapping, GroundMapping) else load_mapping(mapping)
    k_g, d_g = ground_from_gains(K_p, K_d, m)
    out = {}
    for name, lin, x, mean in (("k_g", m.k_g, K_p, k_g), ("d_g", m.d_g, K_d, d_g)):
        if lin.cov is not None:
            c = np.asarray(lin.cov, float)
            var = float(c[0, 0] * x * x + 2 * c[0, 1] * x + c[1, 1])
        else:  # no covariance stored: the interval of the slope and intercept, as 1.96 sd
            s_sd = (lin.slope_ci95[1] - lin.slope_ci95[0]) / (2 * 1.96)
            i_sd = (lin.intercept_ci95[1] - lin.intercept_ci95[0]) / (2 * 1.96)
            var = (s_sd * x) ** 2 + i_sd**2
        scatter = lin.between_trial_sd
        if scatter is None or not math.isfinite(scatter):
            scatter = lin.residual_std if math.isfinite(lin.residual_std) else 0.0
        sd = math.sqrt(max(var, 0.0) + scatter**2)
        if not (math.isfinite(mean) and mean > 0 and sd > 0):
            raise IdentificationError(
                f"the calibration gives no usable prior for {name} at K_p = {K_p:g}, "
                f"K_d = {K_d:g} ({name} = {mean:.6g} +- {sd:.3g})"
            )
        out[name] = (float(mean), float(sd))
    out["warnings"] = m.extrapolation(K_p, K_d)
    return out


# ---------------------------------------------------------------------------------- identify
def identify(
    trials: list[TrialSpec],
    options: IdentifyOptions | None = None,
    *,
    mapping=None,
    kind: str | None = None,
) -> Identification:
    """Identify ``d_l``, ``k_g``, ``d_g`` from ``trials`` (module docstring). ``mapping``: a
    calibration's ``mapping.json`` (path or ``GroundMapping``) for priors; every trial of a
    ground with a prior needs ``K_p`` and ``K_d``. ``kind``: ``"trial"`` or ``"manifest"``
    (the JSON layout; default: ``"trial"`` for one trial)."""
    from hasta_ctrl.params import ParameterError, RobotParams
    from identification.hybrid import check_transitions, paper_spec
    from identification.initial import initial_offsets, initial_values
    from identification.intervals import gn_covariance, profile_interval
    from identification.segment import load_trial, segment, trial_from_frame
    from identification.shooting import (
        ConvergenceError,
        ParamEntry,
        Problem,
        TrialSetup,
        Values,
        solve,
    )

    options = options or IdentifyOptions()
    if not trials:
        raise IdentificationError("no trials to identify")
    kind = kind or ("trial" if len(trials) == 1 else "manifest")
    robot = options.robot or RobotParams()
    spec = paper_spec(options.robot_guards, options.liftoff_delay_s)
    for tr in trials:
        for name in ("k_l", "E_in"):
            v = getattr(tr, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise IdentificationError(f"{tr.label()}: {name} must be a positive number")
        p = math.sqrt(2 * tr.E_in / tr.k_l)
        if p >= robot.l:
            raise ParameterError(
                f"{tr.label()}: pre-compression sqrt(2 E_in / k_l) = {p:.4g} m is not smaller "
                f"than the leg rest length l = {robot.l:g} m"
            )

    # -- priors per ground
    priors_by_ground: dict = {}
    warnings = []
    if mapping is not None:
        for ground in dict.fromkeys(tr.ground for tr in trials):
            gains = {(tr.K_p, tr.K_d) for tr in trials if tr.ground == ground}
            if len(gains) != 1 or None in next(iter(gains)):
                raise IdentificationError(
                    f"ground {ground!r}: a prior needs one pair of gains K_p, K_d for all of its "
                    f"trials (found {sorted(gains, key=str)})"
                )
            K_p, K_d = next(iter(gains))
            pr = prior_from_mapping(mapping, K_p, K_d)
            warnings += [f"ground {ground!r}: {w}" for w in pr.pop("warnings")]
            priors_by_ground[ground] = {**pr, "K_p": K_p, "K_d": K_d}

    # -- parameter entries: d_l per leg, (k_g, d_g) per ground, E_in per trial if fitted
    guess = dict(DEFAULT_GUESS)
    for k, v in (options.guess or {}).items():
        if k not in DEFAULT_GUESS:
            raise ValueError(f"unknown start value {k!r} (known: d_l, k_g, d_g)")
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"start value {k} must be positive, got {v!r}")
        guess[k] = float(v)
    entries: list = []
    index: dict = {}

    def entry(name, group, start, prior=None):
        key = (name, group)
        if key not in index:
            lo, hi = SEARCH[name]
            index[key] = len(entries)
            entries.append(ParamEntry(name, group, start, lo * start, hi * start, prior))
        return index[key]

    single = kind == "trial"
    setups, loaded = [], []
    for n_tr, tr in enumerate(trials):
        name = tr.label()
        if isinstance(tr.source, str | os.PathLike):
            data = load_trial(tr.source, options.tracks)
            data = TrialData(name, data.t, data.y, data.dt, data.uniform)
        else:
            data = trial_from_frame(tr.source, options.tracks, name=name)
        seg = segment(
            data,
            l=robot.l,
            robot_guards=options.robot_guards,
            liftoff_delay_s=options.liftoff_delay_s,
        )
        leg_group = "trial" if single else f"k_l={tr.k_l:g}"
        ground_group = "trial" if single else tr.ground
        pr = priors_by_ground.get(tr.ground)
        g_start = {
            k: (options.guess or {}).get(k, pr[k][0] if pr else guess[k]) for k in ("k_g", "d_g")
        }
        param_index = {
            "d_l": entry("d_l", leg_group, guess["d_l"]),
            "k_g": entry("k_g", ground_group, g_start["k_g"]),
            "d_g": entry("d_g", ground_group, g_start["d_g"]),
        }
        if options.fit_E_in:
            param_index["E_in"] = entry("E_in", "trial" if single else f"{n_tr}:{name}", tr.E_in)
        fixed = {
            "m_b": robot.m_b,
            "m_t": robot.m_t,
            "l": robot.l,
            "g": robot.g,
            "k_l": float(tr.k_l),
            "E_in": float(tr.E_in),
        }
        sigma = {
            k: max(float(seg.noise[k]) if math.isfinite(seg.noise[k]) else 1e-3, SIGMA_FLOOR)
            for k in TRACK_KEYS
        }
        setups.append(TrialSetup(data, seg, fixed, param_index, sigma, options.time_offsets))
        loaded.append(tr)

    offset0 = [
        initial_offsets(
            st.trial, st.seg, l=robot.l, p=math.sqrt(2 * st.fixed["E_in"] / st.fixed["k_l"])
        )
        for st in setups
    ]
    start_params = np.array([e.guess for e in entries])
    per_trial = [
        initial_values(st.trial, st.seg, off, start_params)
        for st, off in zip(setups, offset0, strict=True)
    ]
    values = Values(
        params=start_params,
        offsets=[v.offsets[0] for v in per_trial],
        deltas=[v.deltas[0] for v in per_trial],
        plate0=[v.plate0[0] for v in per_trial],
        states=[v.states[0] for v in per_trial],
        switch_states=[v.switch_states[0] for v in per_trial],
        tau=[v.tau[0] for v in per_trial],
    )

    def rebuild(new_setups):
        return Problem(new_setups, entries, spec, offset0=offset0)

    solver_opts = {
        "max_iter": options.max_iter,
        "print_time": bool(os.environ.get("HASTA_IPOPT_TIME")),
    }
    no_priors = [None] * len(entries)
    try:
        problem = rebuild(setups)
        res = solve(
            problem,
            values,
            rebuild=rebuild,
            options=solver_opts,
            priors=no_priors,
        )
        totals = {"nlps": res.nlps, "iterations": res.iterations, "seconds": res.seconds}
        sigmas = res.sigmas
        for _ in range(2 if options.reweight else 0):
            new = _noise_levels(res.problem, res.w, sigmas)
            change = max(
                abs(new[i][k] / sigmas[i][k] - 1) for i in range(len(new)) for k in TRACK_KEYS
            )
            sigmas = new
            res.solver.par = res.problem.parameters(sigmas, no_priors)
            if change <= REWEIGHT_TOL:
                break
            res = solve(
                res.problem,
                res.values,
                rebuild=rebuild,
                sigmas=sigmas,
                priors=no_priors,
                options={**solver_opts, "two_stage": False},
                solver=res.solver,
            )
            _add(totals, res)
        res_video = res
        cov_video = gn_covariance(res.solver, res.w)
        res_final, cov_final = res_video, cov_video
        if priors_by_ground:
            prior_list = []
            for k, e in enumerate(entries):
                g = next(
                    (
                        tr.ground
                        for st, tr in zip(res.problem.setups, loaded, strict=True)
                        if st.param_index.get(e.name) == k
                    ),
                    None,
                )
                pr = priors_by_ground.get(g) if e.name in ("k_g", "d_g") else None
                prior_list.append(pr[e.name] if pr else None)
            res_final = solve(
                res_video.problem,
                res_video.values,
                rebuild=rebuild,
                sigmas=sigmas,
                priors=prior_list,
                options={**solver_opts, "two_stage": False},
                solver=res_video.solver,
            )
            _add(totals, res_final)
            cov_final = gn_covariance(res_final.solver, res_final.w)
    except ConvergenceError as exc:
        raise IdentificationError(str(exc)) from None

    problem = res_final.problem
    params = problem.params_of(res_final.w)
    for k, e in enumerate(entries):
        span = e.upper - e.lower
        if (params[k] - e.lower < 1e-6 * span and e.lower > 0) or e.upper - params[k] < 1e-6 * span:
            raise IdentificationError(
                f"{_label_of(e, single)} ended on the bound of its search range "
                f"[{e.lower:.4g}, {e.upper:.4g}] at {params[k]:.6g}: no optimum inside it "
                "(start closer with --guess, or check k_l, E_in and the tracks)"
            )
    worst = 0.0
    for st, lay in zip(problem.setups, problem.layouts, strict=True):
        theta = np.array(
            [
                params[st.param_index[n]] if n in st.param_index else st.fixed[n]
                for n in ("m_b", "m_t", "l", "g", "k_l", "d_l", "k_g", "d_g", "E_in")
            ]
        )
        worst = max(worst, check_transitions(theta, lay.plan))
    if worst > 1e-9:  # pragma: no cover - guards the Taylor plan
        raise IdentificationError(f"internal: exact transitions off by {worst:.2e} (relative)")

    estimates = _estimates(entries, params, cov_final, single)
    video_estimates = _estimates(entries, problem.params_of(res_video.w), cov_video, single)
    if options.profile:
        # the objective at the optimum under the noise levels in use (re-weighting may have
        # changed them after the solve)
        f_opt = 0.5 * float(np.sum(problem.residual_values(res_final.w, res_final.solver.par) ** 2))
        out = []
        for k, e in enumerate(estimates):
            if e.name in ("d_l", "d_g"):
                lo, hi = profile_interval(
                    res_final.solver, res_final.w, k, e.se, f_opt, cov_final.s2
                )
                e = Estimate(e.name, e.group, e.value, e.se, e.ci95, (lo, hi))
            out.append(e)
        estimates = out

    priors_out = agreement = None
    if priors_by_ground:
        priors_out, agreement = {}, {}
        for e in video_estimates:
            if e.name not in ("k_g", "d_g"):
                continue
            g = e.group if not single else loaded[0].ground
            pr = priors_by_ground[g if not single else loaded[0].ground]
            mean, sd = pr[e.name]
            key = _label(e)
            priors_out[key] = {
                "value": mean,
                "sd": sd,
                "ci95": [mean - 1.96 * sd, mean + 1.96 * sd],
                "K_p": pr["K_p"],
                "K_d": pr["K_d"],
                "source": str(mapping) if isinstance(mapping, str | os.PathLike) else "mapping",
            }
            z = (e.value - mean) / math.sqrt(e.se**2 + sd**2)
            agreement[key] = {"z": z, "agree": bool(abs(z) <= 1.96), "difference": e.value - mean}

    trial_results = _trial_results(res_final, loaded, params, cov_final, entries)
    solver_info = {
        "status": res_final.status,
        "solver": "ipopt (casadi), generalized Gauss-Newton Hessian",
        "nlps": totals["nlps"],
        "iterations": totals["iterations"],
        "seconds": totals["seconds"],
        "dof": cov_final.dof,
        "s2": cov_final.s2,
        "warnings": warnings,
    }
    return Identification(
        kind=kind,
        model=spec.name,
        estimates=estimates,
        video_only=video_estimates if priors_by_ground else None,
        priors=priors_out,
        agreement=agreement,
        trials=trial_results,
        solver=solver_info,
        problem=problem,
    )


def _label_of(e, single: bool) -> str:
    return e.name if single else f"{e.name}[{e.group}]"


def _add(totals: dict, res) -> None:
    totals["nlps"] += res.nlps
    totals["iterations"] += res.iterations
    totals["seconds"] += res.seconds


def _noise_levels(pb, w, sigmas: list) -> list:
    """Per trial and track ``sqrt(sum r^2 / n_track * n / (n - p))`` [m] (the residuals in
    metres, the degrees of freedom shared in proportion)."""
    r = pb.residual_values(w, pb.parameters(sigmas, [None] * len(pb.entries)))
    n = pb.n_res
    n_free = pb.n_w - int((pb.lbg == pb.ubg).sum())
    inflate = n / max(n - n_free, 1)
    out = []
    for i, lay in enumerate(pb.layouts):
        rr = r[lay.res_rows]
        new = {}
        for j, key in enumerate(TRACK_KEYS):
            sel = lay.res_track == j
            rm = rr[sel] * sigmas[i][key]
            new[key] = max(
                float(np.sqrt(np.mean(rm**2) * inflate)) if sel.any() else sigmas[i][key],
                SIGMA_FLOOR,
            )
        out.append(new)
    return out


def _estimates(entries, params, cov, single: bool) -> list:
    out = []
    for k, e in enumerate(entries):
        v, se = float(params[k]), float(cov.se[k])
        group = "trial" if single else e.group
        out.append(Estimate(e.name, group, v, se, (v - cov.t * se, v + cov.t * se)))
    return out


def _trial_results(res, specs, params, cov, entries) -> list:
    pb = res.problem
    ev = pb.evaluate(res.w)
    out = []
    for i, (st, lay) in enumerate(zip(pb.setups, pb.layouts, strict=True)):
        seg, t = st.seg, st.trial.t
        e = ev[i]
        inv = res.solver.par[3 * i : 3 * i + 3]  # the noise levels of the last solve
        sigma = {k: float(1.0 / inv[j]) for j, k in enumerate(TRACK_KEYS)}
        fitted = {k: e["predicted"][:, j] for j, k in enumerate(TRACK_KEYS)}
        measured = {k: st.trial.y[k] for k in TRACK_KEYS}
        rms, n_marked = {}, {}
        for k in TRACK_KEYS:
            ok = np.isfinite(measured[k])
            n_marked[k] = int(ok.sum())
            rms[k] = float(np.sqrt(np.mean((measured[k][ok] - fitted[k][ok]) ** 2)))
        tau = e["tau"]
        phase_of = seg.phase_of(st.trial.n)
        modes = np.array([seg.modes[p] if p >= 0 else "" for p in phase_of], dtype=object)
        for p in range(seg.n_phases - 1):  # the straddle frame: the side of tau it is on
            mid = seg.last[p] + 1
            modes[mid] = seg.modes[p + 1] if tau[p] <= t[mid] else seg.modes[p]
        phases = []
        bounds = [float(t[0]), *map(float, tau), float(t[-1])]
        for p, m in enumerate(seg.modes):
            phases.append(
                {
                    "mode": m,
                    "t_start_s": bounds[p],
                    "t_end_s": bounds[p + 1],
                    "starts_in_record": p > 0,
                    "ends_in_record": p < seg.n_phases - 1,
                }
            )
        switches = [
            {"kind": pb.spec.guard_from(seg.modes[p]).name, "t_s": float(tau[p])}
            for p in range(seg.n_phases - 1)
        ]
        spec = specs[i]
        k_e = st.param_index.get("E_in")
        E_in = float(params[k_e]) if k_e is not None else float(st.fixed["E_in"])
        E_se = float(cov.se[k_e]) if k_e is not None else None
        deltas = None
        if lay.deltas is not None:
            d = res.values.deltas[i]
            deltas = {"toe": float(d[0]), "ground": float(d[1])}
        out.append(
            TrialResult(
                name=st.trial.name
                if not isinstance(spec.source, str | os.PathLike)
                else spec.label(),
                k_l=float(spec.k_l),
                ground=spec.ground,
                E_in=E_in,
                E_in_se=E_se,
                offsets={k: float(v) for k, v in zip(TRACK_KEYS, e["offsets"], strict=True)},
                time_offsets=deltas,
                sigma=sigma,
                rms=rms,
                phases=phases,
                switches=switches,
                t=t,
                measured=measured,
                fitted=fitted,
                modes=modes,
                n_marked=n_marked,
            )
        )
    return out


__all__ += ["TrialError"]
