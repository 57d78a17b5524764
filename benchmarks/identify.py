"""Benchmark: identification of d_l, k_g, d_g from synthetic hopping trials (issue 7's targets).

    python benchmarks/identify.py [--trials 20] [--baseline-trials 2] [--seed 7] [--max-nfev 40]

Trials come from the project's exact simulator (``identification.synthetic``): 240 Hz, 0.35 mm
noise, about 20 hops after a mid-run start, 2 % dropped marks, 20 us time jitter, random marker
offsets and Tracker origin; parameters drawn over the paper's ranges (``k_l`` one of the
hardware's three legs, ``d_l`` 20-40, ``k_g`` 2400-5400, ``d_g`` 15-75, ``E_in`` 1.0-2.0; runs
that stop hopping are redrawn).

Per trial the multiple-shooting identification (``identification.identify``) runs from a
moderate start (each parameter off by a random factor in [0.85, 1.15]) and from two poor starts
(``k_g`` off by a factor 1.4 or 0.6, ``d_g`` and ``d_l`` by 1.5 or 0.5, random signs); on the
baseline's trials also from the true parameters (the baseline's best case). Printed:
the median |relative error| per parameter and the 95 % coverage (moderate starts), the wall
time per trial, and the success rate from all starts. A run succeeds when it returns an answer
with every parameter within 5 % of the truth (a wrong local minimum is a failure).

Side by side, in the same process and from the same starting guesses (the segmentation's
offsets and first-frame state, the same parameter starts), on the first ``--baseline-trials``
trials: what a user would write instead, scipy ``least_squares`` single shooting through
``solve_ivp`` (RK45, rtol 1e-8) with touchdown and lift-off events, the model's matrices from
``hasta_ctrl.model``, finite-difference Jacobians, at most ``--max-nfev`` least-squares
iterations' evaluations (each finite-difference Jacobian costs one simulation per unknown
more). Its success uses the same 5 % rule; "equal accuracy" pairs are the runs where it
converged to the multiple-shooting optimum (all three parameters within 1e-3). The last lines
are the summary figures.

Timings are wall-clock on whatever machine runs this; compare the ratio, not the seconds.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from hasta_ctrl.model import affine_matrices, theta_from_params
from hasta_ctrl.params import HopParams
from identification.identify import IdentificationError, IdentifyOptions, TrialSpec, identify
from identification.initial import initial_offsets, initial_values
from identification.segment import TRACK_KEYS, segment, trial_from_frame
from identification.synthetic import synthetic_trial

NAMES = ("d_l", "k_g", "d_g")
SUCCESS_TOL = 0.05


def draw_trials(n: int, seed: int):
    """``n`` (params, trial) pairs that keep hopping for the whole record."""
    rng = np.random.default_rng(seed)
    out = []
    k = 0
    while len(out) < n:
        k += 1
        hp = HopParams.from_values(
            k_l=float(rng.choice([3351.0, 4279.0, 5341.0])),
            d_l=rng.uniform(20, 40),
            k_g=rng.uniform(2400, 5400),
            d_g=rng.uniform(15, 75),
            E_in=rng.uniform(1.0, 2.0),
        )
        try:
            tr = synthetic_trial(hp, n_hops=20, skip_hops=3, noise_m=0.35e-3, seed=seed * 1000 + k)
        except ValueError:
            continue
        out.append((hp, tr))
    return out


def starts(hp: HopParams, rng, n_poor: int = 2):
    truth = np.array([hp.leg.d_l, hp.ground.k_g, hp.ground.d_g])
    moderate = truth * rng.uniform(0.85, 1.15, 3)
    poor = []
    for _ in range(n_poor):
        s = rng.choice([-1.0, 1.0], 3)
        poor.append(truth * (1 + s * np.array([0.5, 0.4, 0.5])))
    return moderate, poor


# ------------------------------------------------------------------------ multiple shooting
def run_ms(hp, tr, start):
    t0 = time.perf_counter()
    try:
        res = identify(
            [TrialSpec(tr.frame, hp.leg.k_l, hp.E_in, name="synthetic")],
            IdentifyOptions(guess=dict(zip(NAMES, map(float, start), strict=True))),
        )
    except IdentificationError as exc:
        return {"ok": False, "seconds": time.perf_counter() - t0, "error": str(exc)}
    est = {n: res.estimate(n) for n in NAMES}
    return {
        "ok": True,
        "seconds": time.perf_counter() - t0,
        "value": np.array([est[n].value for n in NAMES]),
        "ci": np.array([est[n].ci95 for n in NAMES]),
        "iterations": res.solver["iterations"],
    }


# ------------------------------------------------------------------------ single shooting
class SingleShooting:
    """scipy ``least_squares`` over ``(d_l, k_g, d_g, offsets, first-frame state[, plate])``,
    each residual evaluation one ``solve_ivp`` run through every phase with events."""

    def __init__(self, hp: HopParams, frame):
        self.hp = hp
        self.trial = trial_from_frame(frame, name="synthetic")
        self.seg = segment(self.trial, l=hp.robot.l)
        p = hp.precompression_m
        self.offsets0 = initial_offsets(self.trial, self.seg, l=hp.robot.l, p=p)
        self.sigma = {k: max(float(v), 1e-6) for k, v in self.seg.noise.items()}
        self.theta0 = theta_from_params(hp)
        self.first_mode = 1 if self.seg.modes[0] == "stance" else 0
        self.nfev = 0

    def x0(self, start):
        v = initial_values(self.trial, self.seg, self.offsets0, np.asarray(start))
        z0 = v.states[0][0]
        extra = [v.plate0[0]] if self.first_mode == 0 else []
        return np.concatenate([start, self.offsets0, z0, extra])

    def simulate(self, x):
        """Markers at the frame times for unknowns ``x`` (NaN past a failed integration)."""
        from scipy.integrate import solve_ivp

        self.nfev += 1
        d_l, k_g, d_g = x[:3]
        theta = self.theta0.copy()
        theta[5], theta[6], theta[7] = d_l, k_g, d_g
        A_f, b_f, A_s, b_s = affine_matrices(theta[None, :])
        mats = {0: (A_f[0], b_f[0]), 1: (A_s[0], b_s[0])}
        lam = (A_s[0] - A_f[0])[3, 2] / (A_s[0] - A_f[0])[3, 3]
        l = self.hp.robot.l  # noqa: E741
        t = self.trial.t
        out = np.full((len(t), 3), np.nan)
        z = np.array(x[6:10], float)
        mode = self.first_mode
        r_lo, t_lo = (x[10], t[0]) if mode == 0 else (0.0, t[0])
        t_now = t[0]

        def touchdown(_t, y):
            return y[2]

        touchdown.terminal, touchdown.direction = True, -1.0

        def liftoff(_t, y):
            return y[0] - y[2] - l

        liftoff.terminal, liftoff.direction = True, 1.0

        while t_now < t[-1]:
            A, b = mats[mode]
            ev = touchdown if mode == 0 else liftoff
            sel = (t >= t_now) & (t <= t[-1])
            sol = solve_ivp(
                lambda _t, y, A=A, b=b: A @ y + b,
                (t_now, t[-1]),
                z,
                events=ev,
                t_eval=t[sel],
                rtol=1e-8,
                atol=1e-10,
            )
            if sol.status == -1:
                break
            idx = np.flatnonzero(sel)[: sol.t.size]
            if idx.size:
                xb, xt = sol.y[0], sol.y[2]
                out[idx, 0] = xb
                out[idx, 1] = xt
                out[idx, 2] = r_lo * np.exp(-lam * (sol.t - t_lo)) if mode == 0 else xt
            if sol.status != 1:
                break
            t_ev, z_ev = float(sol.t_events[0][0]), sol.y_events[0][0]
            if t_ev <= t_now + 1e-9:  # an event at the start: step over it
                t_ev = t_now + 1e-9
            if mode == 1:
                r_lo, t_lo = z_ev[2], t_ev
            mode, z, t_now = 1 - mode, z_ev, t_ev
        return out + x[3:6]

    def residuals(self, x):
        pred = self.simulate(x)
        res = []
        for j, k in enumerate(TRACK_KEYS):
            y = self.trial.y[k]
            ok = np.isfinite(y)
            r = (pred[ok, j] - y[ok]) / self.sigma[k]
            res.append(np.where(np.isfinite(r), r, 1e3))
        return np.concatenate(res)

    def fit(self, start, max_nfev: int = 40):
        from scipy.optimize import least_squares

        x0 = self.x0(np.asarray(start, float))
        scale = np.concatenate(
            [x0[:3], [0.01] * 3, [0.01, 0.1, 0.01, 0.1], [0.01] * (len(x0) - 10)]
        )
        lb = np.full(len(x0), -np.inf)
        ub = np.full(len(x0), np.inf)
        lb[:3] = [0.0, 0.25 * x0[1], 0.25 * x0[2]]
        ub[:3] = 3 * x0[:3]
        t0 = time.perf_counter()
        self.nfev = 0
        try:
            sol = least_squares(
                self.residuals,
                x0,
                x_scale=scale,
                bounds=(lb, ub),
                max_nfev=max_nfev,
                method="trf",
            )
            ok = sol.status >= 0  # an answer, converged (status > 0) or out of budget (0)
            value = sol.x[:3]
        except (ValueError, FloatingPointError) as exc:  # pragma: no cover
            return {"ok": False, "seconds": time.perf_counter() - t0, "error": str(exc)}
        return {
            "ok": bool(ok),
            "seconds": time.perf_counter() - t0,
            "value": value,
            "nfev": self.nfev,
            "status": int(sol.status),
        }


# ------------------------------------------------------------------------------------ main
def success(run, truth) -> bool:
    return bool(run["ok"]) and bool(np.all(np.abs(run["value"] / truth - 1) <= SUCCESS_TOL))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--baseline-trials", type=int, default=2)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--poor-starts", type=int, default=2, help="poor starts per trial")
    ap.add_argument(
        "--max-nfev",
        type=int,
        default=25,
        help="baseline: least_squares max_nfev (Jacobians extra)",
    )
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed + 1)
    trials = draw_trials(args.trials, args.seed)
    print(f"{len(trials)} synthetic trials (240 Hz, 0.35 mm noise, ~20 hops); multiple shooting:")
    rows = []
    all_ms, all_ss = [], []
    for i, (hp, tr) in enumerate(trials):
        truth = np.array([hp.leg.d_l, hp.ground.k_g, hp.ground.d_g])
        moderate, poor = starts(hp, rng, args.poor_starts)
        m = run_ms(hp, tr, moderate)
        p_runs = [run_ms(hp, tr, s) for s in poor]
        used = [("moderate", moderate)] + [(f"poor {j + 1}", s) for j, s in enumerate(poor)]
        rows.append((hp, truth, m, p_runs, used))
        all_ms += [("moderate", success(m, truth))] + [("poor", success(r, truth)) for r in p_runs]
        err = (m["value"] / truth - 1) if m["ok"] else np.full(3, np.nan)
        print(
            f"  {i:2d} k_l={hp.leg.k_l:.0f} d_l={truth[0]:5.1f} k_g={truth[1]:6.0f} "
            f"d_g={truth[2]:5.1f} E_in={hp.E_in:.2f}: err "
            + " ".join(f"{n} {100 * e:+.2f}%" for n, e in zip(NAMES, err, strict=True))
            + f"  {m['seconds']:.2f} s; poor starts "
            + " ".join("ok" if success(r, truth) else "FAIL" for r in p_runs)
            + " ("
            + ", ".join(f"{r['seconds']:.1f}" for r in p_runs)
            + " s)",
            flush=True,
        )
    ok = [r for r in rows if r[2]["ok"]]
    errs = np.array([np.abs(r[2]["value"] / r[1] - 1) for r in ok])
    cover = np.array([(r[2]["ci"][:, 0] <= r[1]) & (r[1] <= r[2]["ci"][:, 1]) for r in ok])
    ms_times = np.array([r[2]["seconds"] for r in rows])
    print(f"baseline (single shooting) on the first {args.baseline_trials} trials:")
    base = []
    for i, (hp, truth, m, p_runs, used) in enumerate(rows[: args.baseline_trials]):
        ss = SingleShooting(hp, trials[i][1].frame)
        # also from the true parameters: the baseline's best case (multiple shooting too)
        at_truth = run_ms(hp, trials[i][1], truth)
        for j, (kind, s) in enumerate([*used, ("at truth", truth)]):
            r = ss.fit(s, max_nfev=args.max_nfev)
            r["status"] = r.get("status", -1)
            ms_run = at_truth if kind == "at truth" else (m if j == 0 else p_runs[j - 1])
            base.append((kind, truth, r, ms_run))
            all_ss.append((kind, success(r, truth)))
            err = (r["value"] / truth - 1) if r.get("ok") else np.full(3, np.nan)
            print(
                f"  {i:2d} {kind:9s}: {'ok  ' if success(r, truth) else 'FAIL'} "
                f"(status {r['status']}) err "
                + " ".join(f"{n} {100 * e:+.2f}%" for n, e in zip(NAMES, err, strict=True))
                + f"  {r['seconds']:.1f} s, {r.get('nfev', 0)} simulations"
                + f" (multiple shooting {ms_run['seconds']:.2f} s)",
                flush=True,
            )
    # ---- summary
    print("\nsummary")
    for j, n in enumerate(NAMES):
        print(f"median |error| {n}: {100 * np.median(errs[:, j]):.3f} %")
    print(
        f"95 % coverage: {100 * cover.mean():.1f} % of {cover.size} intervals "
        + "("
        + ", ".join(f"{n} {100 * cover[:, j].mean():.0f} %" for j, n in enumerate(NAMES))
        + ")"
    )
    for label, runs in (("multiple shooting", all_ms), ("single shooting:  ", all_ss)):
        mod = [s for k, s in runs if k == "moderate"]
        poor = [s for k, s in runs if k.startswith("poor")]
        print(f"{label} success: moderate starts {_rate(mod)}, poor starts {_rate(poor)}")
    print(
        f"time per trial (multiple shooting, moderate start): median {np.median(ms_times):.2f} s, "
        f"max {ms_times.max():.2f} s"
    )
    # equal accuracy: the baseline converged to the multiple-shooting optimum (1e-3 relative)
    same = [
        (b, m)
        for _, truth, b, m in base
        if b.get("ok")
        and m["ok"]
        and b.get("status", 0) > 0
        and np.all(np.abs(b["value"] / m["value"] - 1) < 1e-3)
    ]
    if same:
        tb = np.array([b["seconds"] for b, _ in same])
        tm = np.array([m["seconds"] for _, m in same])
        print(
            f"same optimum reached by both ({len(same)} runs): single shooting median "
            f"{np.median(tb):.1f} s, multiple shooting {np.median(tm):.2f} s, ratio "
            f"{np.median(tb / tm):.0f}x"
        )
    else:
        print("the baseline reached the multiple-shooting optimum in no run")
    tb_all = np.array([b["seconds"] for _, _, b, _ in base])
    tm_all = np.array([m["seconds"] for _, _, _, m in base])
    if tb_all.size:
        print(
            f"all baseline runs: median {np.median(tb_all):.1f} s vs multiple shooting "
            f"{np.median(tm_all):.2f} s on the same trials and starts, ratio "
            f"{np.median(tb_all / tm_all):.0f}x"
        )
    print("(wall-clock on this machine; run the baseline and this side by side, compare ratios)")


def _rate(flags) -> str:
    if not flags:
        return "n/a"
    return f"{100 * np.mean(flags):.0f} % ({sum(flags)}/{len(flags)})"


if __name__ == "__main__":
    main()
