"""Benchmark: the ground estimator's targets (issue 8), on synthetic logs.

Monte Carlo over ``--runs`` (50) runs. Each run draws a leg from the paper's grid (``k_l`` in
{3000, 4000, 5000}, ``d_l`` in {30, 35, 40}, ``E_in`` in {1, 1.56, 2.25}), two grounds from the
paper's grid (``k_g`` = 2400:200:5400, ``d_g`` = 15:5:75, the second different from the first)
and a switch after 6-15 hops on the first ground, then 10 hops on the second; a draw whose leg
cannot hop on one of its grounds (``no_liftoff``) is drawn again (there is nothing to estimate).
Logs: the exact simulator sampled at 1 kHz, compression noise 0.3 mm (``hasta_ctrl.synthlog``).

Prints, for the paper schedule and for the robot's guards (``--robot-guards`` physics and
estimator):

* accuracy after 5 stances on the new ground: the median over runs of ``|k_g_est/k_g - 1|``
  (target 3 %) and ``|d_g_est/d_g - 1|`` (target 10 %); the same on the first ground;
* consistency: NEES of ``(log k_g, log d_g)`` (2 dof) averaged over all runs and stances, with
  the two-sided 95 % chi-square band for that many samples; the share of stance indices whose
  50-run average lies in its own band; the same from the 2nd stance on each ground;
* coverage of the 95 % intervals (``+-1.96 sd`` in log space) for ``k_g`` and ``d_g`` (90-98 %);
* speed: mean wall time of ``update(sample)`` for samples that do not end a stance (vs the 1 ms
  sample period) and of the ones that end a stance (the per-stance summary, vs the mean hop
  period), and the CPU time of the whole stream vs the logs' duration; beside it, the baseline
  in the same process: every sample also fed to an estimator with the NumPy episode map
  (``map_backend="numpy"``), its stance-ending updates timed right after the compiled one's,
  and the largest relative difference of their estimates.

The closed-loop targets (``hasta adapt``, robot physics, ``hasta_ctrl.adapt``): ``--loops``
(8) scenarios, each two grounds (the first two: (5400, 15) and (4800, 65), where the best
setting differs, in both orders; the others drawn from the paper's grid), the switch at hop 35
of 70 (long enough for the bellows' 1.5 s lag to settle after a change), d_l 35, E_in 0.97, the
hardware
settings, the robot starting at 4279 N/m; per ground spell: the hops until the commanded setting
is the simulator's best or tied and stays so (target 8 after the switch), the number of changes
(at most 1), the mean apex of the last 5 hops against the best fixed setting on the same
scenario and seed (target: at most 0.5 mm below), whether the bellows had stopped; and the apex
regret after the switch against every fixed setting.

    python benchmarks/estimate.py [--runs 50] [--seed 0] [--sets paper,robot_guards,robot]
                                  [--loops 8]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time

import numpy as np
from scipy.stats import chi2

from hasta_ctrl.estimator import EstimatorConfig, GroundEstimator
from hasta_ctrl.process_model import compiled_episode_map
from hasta_ctrl.synthlog import GroundSpell, PaperPhysics, RobotPhysics, synthetic_log

K_G = np.arange(2400.0, 5400.0 + 1, 200.0)
D_G = np.arange(15.0, 75.0 + 1, 5.0)


MODES = {
    "paper": ("paper schedule", dict(physics="paper")),
    "robot_guards": ("robot guards (paper physics)", dict(physics="paper", robot_guards=True)),
    "robot": ("robot physics", dict(physics="robot")),
}


def draw_run(rng, mode: str):
    physics = RobotPhysics() if mode == "robot" else PaperPhysics(robot_guards=mode != "paper")
    while True:
        k_l = float(rng.choice([3000.0, 4000.0, 5000.0]))
        d_l = float(rng.choice([30.0, 35.0, 40.0]))
        e_in = float(rng.choice([1.0, 1.56, 2.25]))
        g1 = (float(rng.choice(K_G)), float(rng.choice(D_G)))
        g2 = g1
        while g2 == g1:
            g2 = (float(rng.choice(K_G)), float(rng.choice(D_G)))
        n1 = int(rng.integers(6, 16))
        log = synthetic_log(
            [GroundSpell(*g1, n1), GroundSpell(*g2, 10)],
            k_l=k_l,
            d_l=d_l,
            E_in=e_in,
            physics=physics,
            seed=int(rng.integers(2**31)),
        )
        if log.status == "ok":
            return log, (k_l, d_l, e_in), n1


def run_set(runs: int, seed: int, mode: str) -> None:
    rng = np.random.default_rng(seed)
    label, options = MODES[mode]
    err_new, err_first = [], []
    nees_by_index: dict[int, list] = {}
    nees_all, nees_settled = [], []
    cover = {"k_g": [], "d_g": []}
    t_sample, t_summary, cpu, duration, hop_periods = [], [], 0.0, 0.0, []
    cpu_summary, cpu_new, cpu_known = [], [], []
    compare = compiled_episode_map()
    cpu_base, base_diff = [], []
    changes_detected, missed = 0, 0
    for _ in range(runs):
        log, (k_l, d_l, e_in), n1 = draw_run(rng, mode)
        cfg = EstimatorConfig(k_l=k_l, d_l=d_l, E_in=e_in, **options)
        est = GroundEstimator(cfg)
        # the baseline side by side: the same samples through the NumPy episode map, each
        # stance-ending sample timed right after the compiled estimator's
        base = GroundEstimator(dataclasses.replace(cfg, map_backend="numpy")) if compare else None
        samples = list(
            zip(log.t_s.tolist(), log.touch.tolist(), log.leg_compression_m.tolist(), strict=True)
        )
        c0, base_cpu = time.process_time(), 0.0
        for s in samples:
            t0, c1 = time.perf_counter(), time.process_time()
            r = est.update(s)
            dt = time.perf_counter() - t0
            if r is None:
                t_sample.append(dt)
            else:
                t_summary.append(dt)
                cpu_summary.append(time.process_time() - c1)
                (cpu_new if (r.change or r.hop == 0) else cpu_known).append(cpu_summary[-1])
            if base is not None:
                c2 = time.process_time()
                rb = base.update(s)
                base_cpu += time.process_time() - c2
                if rb is not None:
                    cpu_base.append((cpu_summary[-1], time.process_time() - c2))
                    if r is not None and math.isfinite(r.k_g) and math.isfinite(rb.k_g):
                        base_diff.append(max(abs(r.k_g / rb.k_g - 1), abs(r.d_g / rb.d_g - 1)))
        cpu += time.process_time() - c0 - base_cpu
        duration += log.t_s[-1] - log.t_s[0]
        td = np.array([h.t_touchdown_s for h in log.hops])
        hop_periods += list(np.diff(td[np.isfinite(td)]))
        stances = [s for s in est.estimates if s.status == "ok"]
        # match each estimate to the true hop by its touchdown time
        for s in stances:
            i = int(np.nanargmin(np.abs(td - s.t_touchdown_s)))
            truth = log.hops[i]
            on_new = i >= n1
            k_on_ground = i - n1 if on_new else i  # 0 = first stance on this ground
            lt = np.log([truth.k_g, truth.d_g])
            d = np.array(s.log_mean) - lt
            C = np.array(s.log_cov)
            nees = float(d @ np.linalg.solve(C, d))
            nees_all.append(nees)
            if k_on_ground >= 1:
                nees_settled.append(nees)
            nees_by_index.setdefault(i, []).append(nees)
            for j, name in enumerate(("k_g", "d_g")):
                cover[name].append(abs(d[j]) <= 1.96 * math.sqrt(C[j, j]))
            if k_on_ground == 4:
                rel = (abs(s.k_g / truth.k_g - 1), abs(s.d_g / truth.d_g - 1))
                (err_new if on_new else err_first).append(rel)
            if on_new and k_on_ground == 0:
                changes_detected += int(s.change)
                missed += int(not s.change)
    err_new, err_first = np.array(err_new), np.array(err_first)
    print(f"--- {label}: {runs} runs, {len(nees_all)} stances")
    med_new = 100 * np.median(err_new, axis=0)
    p90_new = 100 * np.quantile(err_new, 0.9, axis=0)
    med_first = 100 * np.median(err_first, axis=0)
    print(
        f"after 5 stances on the new ground: median |k_g err| {med_new[0]:.3f} % (target 3 %), "
        f"median |d_g err| {med_new[1]:.3f} % (target 10 %); 90th percentile "
        f"{p90_new[0]:.3f} % / {p90_new[1]:.3f} %"
    )
    print(
        f"after 5 stances on the first ground: median |k_g err| {med_first[0]:.3f} %, "
        f"median |d_g err| {med_first[1]:.3f} %"
    )
    print(
        f"terrain changes detected at the first stance on the new ground: {changes_detected}/{runs}"
    )

    def band(n):
        return chi2.ppf(0.025, 2 * n) / n, chi2.ppf(0.975, 2 * n) / n

    for name, values in (
        ("all stances", nees_all),
        ("from the 2nd stance on each ground", nees_settled),
    ):
        lo, hi = band(len(values))
        m = float(np.mean(values))
        print(
            f"NEES ({name}): mean {m:.3f} over {len(values)} stances, 95 % band "
            f"[{lo:.3f}, {hi:.3f}] -> {'inside' if lo <= m <= hi else 'OUTSIDE'}"
        )
    inside = 0
    counted = 0
    for _i, vals in nees_by_index.items():
        if len(vals) < 10:
            continue
        lo, hi = band(len(vals))
        counted += 1
        inside += lo <= np.mean(vals) <= hi
    print(f"per-stance-index MC-average NEES inside its 95 % band: {inside}/{counted} indices")
    print(
        f"95 % interval coverage: k_g {100 * np.mean(cover['k_g']):.1f} %, d_g "
        f"{100 * np.mean(cover['d_g']):.1f} % (target 90-98 %)"
    )
    per_sample = float(np.mean(t_sample))
    per_summary = float(np.mean(t_summary))
    cpu_per_summary = float(np.mean(cpu_summary))
    hop = float(np.mean(hop_periods))
    print(
        f"speed (shared machine): update(sample) {per_sample * 1e6:.2f} us mean wall vs 1000 us "
        f"sample period -> {1e-3 / per_sample:.0f}x real time; per-stance summary "
        f"{per_summary * 1e3:.2f} ms mean wall (max {np.max(t_summary) * 1e3:.2f} ms), "
        f"{cpu_per_summary * 1e3:.2f} ms CPU, vs {hop * 1e3:.0f} ms mean hop -> "
        f"{hop / per_summary:.0f}x (wall), {hop / cpu_per_summary:.0f}x (CPU); whole stream "
        f"{cpu:.2f} s CPU for {duration:.1f} s of logs -> {duration / cpu:.0f}x"
    )
    print(
        f"per-stance summary CPU: on a known ground {np.mean(cpu_known) * 1e3:.2f} ms mean, "
        f"{np.median(cpu_known) * 1e3:.2f} ms median ({len(cpu_known)} stances) -> "
        f"{hop / np.mean(cpu_known):.0f}x; first stance on a new ground "
        f"{np.mean(cpu_new) * 1e3:.2f} ms mean ({len(cpu_new)} stances)"
    )
    if not compiled_episode_map():
        print("episode map: NumPy (the compiled kernel is not built)")
    elif cpu_base:
        pairs = np.array(cpu_base)
        print(
            f"episode map compiled vs NumPy (baseline), side by side on the same "
            f"{len(pairs)} stances: per-stance summary CPU {pairs[:, 0].mean() * 1e3:.2f} ms vs "
            f"{pairs[:, 1].mean() * 1e3:.2f} ms -> {hop / pairs[:, 0].mean():.0f}x vs "
            f"{hop / pairs[:, 1].mean():.0f}x real time, ratio "
            f"{pairs[:, 1].mean() / pairs[:, 0].mean():.2f}; estimates differ by at most "
            f"{max(base_diff, default=0.0):.1e} (relative)"
        )


def selector_set(seed: int) -> None:
    """The online selector: the interpolant's build time, its decision time against the hop
    period, and its choices against the exact simulator's on random posteriors."""
    from hasta_ctrl.selector import (
        HARDWARE_SETTINGS,
        ApexTable,
        SimulatedApex,
        choose,
        score_settings,
    )

    t0 = time.perf_counter()
    table = ApexTable.build(HARDWARE_SETTINGS, d_l=35.0, E_in=1.5)
    build = time.perf_counter() - t0
    rng = np.random.default_rng(seed)
    posts = []
    for _ in range(30):
        mean = [math.log(rng.choice(K_G)), math.log(rng.choice(D_G))]
        sd = rng.uniform([0.001, 0.002], [0.03, 0.08])
        posts.append((mean, np.diag(sd**2)))
    score_settings(*posts[0], HARDWARE_SETTINGS, table)  # warm-up (the point cloud)
    t0 = time.perf_counter()
    for mean, cov in posts * 10:
        choose(score_settings(mean, cov, HARDWARE_SETTINGS, table))
    decision = (time.perf_counter() - t0) / (10 * len(posts))
    sim = SimulatedApex(35.0, 1.5)
    agree = 0
    for mean, cov in posts:
        a = choose(score_settings(mean, cov, HARDWARE_SETTINGS, table, n_points=64))
        b = choose(score_settings(mean, cov, HARDWARE_SETTINGS, sim, n_points=64))
        agree += a.k_l == b.k_l or (a.k_l in b.ties and b.k_l in a.ties)
    print(
        f"--- selector (hardware settings, d_l 35, E_in 1.5): table of 3 x 49 x 49 runs built in "
        f"{build:.2f} s; one decision (256 posterior points) {decision * 1e3:.3f} ms mean vs "
        f"~250 ms hop -> {0.25 / decision:.0f}x; choices equal to (or tied with) the exact "
        f"simulator's on {agree}/{len(posts)} random grid posteriors"
    )


def closed_loop_set(n: int, seed: int, *, switch_at: int = 35, hops: int = 70) -> None:
    """The closed-loop targets on ``n`` scenarios (see the module docstring)."""
    from hasta_ctrl.adapt import TARGETS, AdaptScenario, run_adapt
    from hasta_ctrl.selector import HARDWARE_SETTINGS, ApexTable

    rng = np.random.default_rng(seed + 1)
    t0 = time.process_time()
    table = ApexTable.build(HARDWARE_SETTINGS, d_l=35.0, E_in=0.97, physics="robot")
    build = time.process_time() - t0
    print(
        f"--- closed loop (robot physics, d_l 35, E_in 0.97, hardware settings, from 4279 N/m; "
        f"bellows 1.5 s; {n} scenarios, switch at hop {switch_at} of {hops}; apex table "
        f"{build:.1f} s CPU)"
    )
    spells, regrets, cpu, sim_s = [], [], 0.0, 0.0
    # two scenarios where the best setting changes with the ground (5341 alone on the hard,
    # lightly damped ground; 3351 or the tied 4279 on the damped one), then random draws
    pairs = [((5400.0, 15.0), (4800.0, 65.0)), ((4800.0, 65.0), (5400.0, 15.0))]
    while len(pairs) < n:
        g1 = (float(rng.choice(K_G)), float(rng.choice(D_G)))
        g2 = g1
        while g2 == g1:
            g2 = (float(rng.choice(K_G)), float(rng.choice(D_G)))
        pairs.append((g1, g2))
    for i, (g1, g2) in enumerate(pairs[:n]):
        sc = AdaptScenario(ground=g1, switch_to=g2, at_hop=switch_at, hops=hops, seed=seed + i)
        rep = run_adapt(sc, table=table)
        cpu += rep.timings["adaptive_cpu"]
        sim_s += rep.adaptive.hops[-1]["t_end_s"] if rep.adaptive.hops else 0.0
        line = []
        for j, sp in enumerate(rep.spells()):
            spells.append((j, sp))
            m = sp.met()
            line.append(
                f"({sp.ground[0]:g}, {sp.ground[1]:g}) best {sp.best_k_l:g} ties "
                f"{'/'.join(f'{k:g}' for k in sp.ties)}: choice after "
                f"{'never' if sp.hops_to_choice is None else sp.hops_to_choice} hops, "
                f"{sp.changes} change(s), shortfall {sp.shortfall_m * 1e3:+.3f} mm"
                + ("" if sp.bellows_settled else " (bellows moving)")
                + ("" if all(v is not False for v in m.values()) else " <- NOT met")
            )
        reg = rep.regret()
        regrets.append(reg)
        print(f"  {i}: {rep.adaptive.status}; " + "; ".join(line))
    after = [sp for j, sp in spells if j == 1]
    every = [sp for _, sp in spells]
    choice = sum(1 for sp in after if sp.met()["choice"])
    first = sum(1 for j, sp in spells if j == 0 and sp.met()["choice"])
    changes = sum(1 for sp in every if sp.met()["changes"])
    settled = [sp for sp in every if sp.bellows_settled]
    apex_ok = sum(1 for sp in settled if sp.met()["settled_apex"])
    worst = max((sp.shortfall_m for sp in every), default=math.nan)
    to_choice = sorted(sp.hops_to_choice for sp in after if sp.hops_to_choice is not None)
    print(
        f"after the switch, best-or-tied within {TARGETS['choice_hops']} hops and held: "
        f"{choice}/{len(after)} (the first ground, from the start: {first}/{len(after)}); hops "
        f"to the choice after the switch: {to_choice}"
    )
    print(
        f"at most one change per ground: {changes}/{len(every)} spells; settled apex within "
        f"0.5 mm of the best fixed setting: {apex_ok}/{len(settled)} spells with the bellows "
        f"stopped ({len(every) - len(settled)} still moving); largest shortfall "
        f"{worst * 1e3:.3f} mm"
    )
    for k in HARDWARE_SETTINGS:
        r = [g["fixed"][k]["regret_m"] for g in regrets]
        print(
            f"apex regret after the switch against fixed {k:g}: mean {np.mean(r) * 1e3:+.3f} mm, "
            f"max {np.max(r) * 1e3:+.3f} mm (positive: the fixed setting hopped higher)"
        )
    best_fixed = [max(v["regret_m"] for v in g["fixed"].values()) for g in regrets]
    print(
        f"regret against the best fixed setting of each scenario: mean "
        f"{np.mean(best_fixed) * 1e3:+.3f} mm, max {np.max(best_fixed) * 1e3:+.3f} mm; "
        f"adaptive runs {cpu:.0f} s CPU for {sim_s:.0f} s simulated ({sim_s / cpu:.2f}x real "
        "time; the plant re-solves its modes at every tick while the bellows move)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--sets",
        default="paper,robot_guards,robot",
        help="which estimator sets to run (comma-separated: paper, robot_guards, robot)",
    )
    ap.add_argument("--loops", type=int, default=8, help="closed-loop scenarios (0: none)")
    args = ap.parse_args()
    GroundEstimator(EstimatorConfig(k_l=4000.0, d_l=35.0, E_in=1.0))  # warm-up (imports, model)
    for mode in args.sets.split(","):
        if mode not in MODES:
            raise SystemExit(f"unknown set {mode!r}; known: {', '.join(MODES)}")
        run_set(args.runs, args.seed, mode)
    selector_set(args.seed)
    if args.loops:
        closed_loop_set(args.loops, args.seed)


if __name__ == "__main__":
    main()
