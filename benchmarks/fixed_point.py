"""Benchmark: the paper's grid (5616 runs) by return-map fixed points vs the simulated steady state.

Prints, in one process, alternating the two methods ``--repeats`` times (best of each):

* the simulation as ``hasta sweep`` runs it (``simulate`` with the sweep options, then the
  table) and the fixed-point method (``find_orbits``, then its table), wall and CPU seconds;
* their agreement: status mismatches, the largest steady-apex difference where both are ``ok``,
  how many runs the fixed-point method decided itself, and its predicted hop counts;
* the exact return-map Jacobians against central differences (Richardson-extrapolated) at the
  fixed points of ``--jacobian-sample`` runs: state Jacobian and parameter Jacobian.

The last lines are ``speedup_vs_simulation: <wall-time ratio>``, ``max_apex_diff_m: <m>``,
``status_mismatches: <n>`` and ``jacobian_max_rel_error: <largest of both Jacobians>``.

    python benchmarks/fixed_point.py [--repeats 5] [--jacobian-sample 40] [--seed 0]
"""

from __future__ import annotations

import argparse
import time
from collections import Counter

import numpy as np

from hasta_ctrl.model import PARAM_NAMES
from hasta_ctrl.params import RUN_FIELDS, ParamBatch
from hasta_ctrl.sim.events import compiled_available
from hasta_ctrl.sim.return_map import HopMap
from hasta_ctrl.sim.simulate import simulate
from hasta_ctrl.study.fixed_point import find_orbits
from hasta_ctrl.study.sweep import SWEEP_OPTIONS, default_grid, grid_batch


def _timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def _central(f, x, h):
    """Richardson-extrapolated central differences of f (n, k) along the columns of x (n, d)."""
    cols = []
    for j in range(x.shape[1]):
        est = []
        for step in (h[:, j], h[:, j] / 2):
            e = np.zeros_like(x)
            e[:, j] = step
            est.append((f(x + e) - f(x - e)) / (2 * step)[:, None])
        cols.append((4 * est[1] - est[0]) / 3)
    return np.stack(cols, axis=2)


def jacobian_errors(batch: ParamBatch, orbits, sample: np.ndarray) -> tuple[float, float]:
    """Largest relative errors (per run: max |exact - FD| / max |exact|; per parameter column for
    dP/dtheta) of the state and parameter Jacobians of P at the fixed points of ``sample``."""
    sub = ParamBatch(values={k: v[sample] for k, v in batch.values.items()})
    m = HopMap(sub)
    idx = np.arange(sample.size)
    u = orbits.u[sample]
    h = m.hop(idx, m.embed(idx, u), jacobian=True)
    J = m.reduce_jacobian(h.jac)
    fd = _central(
        lambda v: m.reduce(m.hop(idx, m.embed(idx, v)).z_lo),
        u,
        np.broadcast_to([1e-6, 1e-5, 1e-5], u.shape),
    )
    state = (np.abs(J - fd).max(axis=(1, 2)) / np.abs(J).max(axis=(1, 2))).max()
    exact = (m.param_jacobian(h) + h.jac @ m.embed_theta(idx))[:, [2, 1, 3], :]
    worst = 0.0
    for j, name in enumerate(PARAM_NAMES):
        if name == "l":  # exactly 0: the motion is translation invariant (see the tests)
            continue
        base = sub[name]
        est = []
        for step in (1e-5 * base, 0.5e-5 * base):
            out = []
            for sign in (1, -1):
                vals = {k: sub[k].copy() for k in RUN_FIELDS}
                vals[name] = base + sign * step
                mm = HopMap(ParamBatch.from_arrays(**vals))
                out.append(mm.reduce(mm.hop(idx, mm.embed(idx, u)).z_lo))
            est.append((out[0] - out[1]) / (2 * step)[:, None])
        fd_p = (4 * est[1] - est[0]) / 3
        col = exact[:, :, j]
        worst = max(worst, (np.abs(col - fd_p).max(axis=1) / np.abs(col).max(axis=1)).max())
    return float(state), float(worst)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5, help="timed repeats of each method")
    ap.add_argument("--jacobian-sample", type=int, default=40, help="runs for the FD check")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    batch = grid_batch(default_grid())
    n = len(batch)
    warm = grid_batch({k: v[:2] for k, v in default_grid().items()})
    simulate(warm, SWEEP_OPTIONS)
    find_orbits(warm, SWEEP_OPTIONS)  # model and derivative functions built once, outside
    sims, fps = [], []
    for _ in range(args.repeats):
        sims.append(_timed(lambda: simulate(batch, SWEEP_OPTIONS).to_frame()))
        fps.append(_timed(lambda: find_orbits(batch, SWEEP_OPTIONS).to_frame()))
    sim_frame = sims[-1][0]
    fp_frame = fps[-1][0]
    t_sim, c_sim = min(t for _, t, _ in sims), min(c for _, _, c in sims)
    t_fp, c_fp = min(t for _, t, _ in fps), min(c for _, _, c in fps)
    kernel = "compiled" if compiled_available() else "NumPy"
    print(f"paper grid: {n} runs ({kernel} event search); best of {args.repeats}, alternating")
    print(
        f"simulation (hasta sweep: simulate + table): {t_sim:.3f} s wall, {c_sim:.3f} s CPU "
        f"-> {n / t_sim:.0f} runs/s  (all: {', '.join(f'{t:.3f}' for _, t, _ in sims)})"
    )
    print(
        f"fixed points (find_orbits + table):        {t_fp:.3f} s wall, {c_fp:.3f} s CPU "
        f"-> {n / t_fp:.0f} runs/s  (all: {', '.join(f'{t:.3f}' for _, t, _ in fps)})"
    )

    s_sim, s_fp = sim_frame["status"].to_numpy(), fp_frame["status"].to_numpy()
    mismatches = int((s_sim != s_fp).sum())
    both = (s_sim == "ok") & (s_fp == "ok")
    diff = np.abs(sim_frame["apex_m"].to_numpy() - fp_frame["apex_m"].to_numpy())[both]
    decided = Counter(fp_frame["decided_by"])
    hops = Counter(
        (fp_frame["hops"].to_numpy() - sim_frame["hops"].to_numpy())[
            both & (fp_frame["decided_by"].to_numpy() == "fixed_point")
        ]
    )
    print(f"statuses: simulation {dict(Counter(s_sim))}, fixed points {dict(Counter(s_fp))}")
    print(
        f"orbits: {dict(Counter(fp_frame['orbit']))}; decided by {dict(decided)}; "
        f"Newton iterations median {np.median(fp_frame['newton_iterations']):.0f}"
    )
    print(
        "predicted hop of the steady state minus the simulation's (runs decided by fixed "
        f"points): {dict(sorted(hops.items()))}"
    )

    rng = np.random.default_rng(args.seed)
    ok = np.flatnonzero(fp_frame["orbit"].to_numpy() == "stable")
    sample = np.sort(rng.choice(ok, min(args.jacobian_sample, ok.size), replace=False))
    orbits = find_orbits(ParamBatch(values={k: v for k, v in batch.values.items()}))
    e_state, e_param = jacobian_errors(batch, orbits, sample)
    print(
        f"return-map Jacobians at {sample.size} fixed points vs central differences: state "
        f"{e_state:.2e}, parameters {e_param:.2e} (largest relative error)"
    )
    print("(the machine may be shared: timings are noisy; the ratio is of the best repeats)")
    print(f"speedup_vs_simulation: {t_sim / t_fp:.2f}")
    print(f"max_apex_diff_m: {diff.max() if diff.size else float('nan'):.3e}")
    print(f"status_mismatches: {mismatches}")
    print(f"jacobian_max_rel_error: {max(e_state, e_param):.2e}")


if __name__ == "__main__":
    main()
