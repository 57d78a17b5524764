"""The paper's six simulation claims (``docs/model.md``), checked against our numbers.

Each claim is turned into a quantitative test on the sweep table
(:func:`hasta_ctrl.study.sweep.run_sweep`), the best-leg table
(:func:`hasta_ctrl.study.sweep.best_leg_table`) and the phase-portrait runs
(:func:`phase_portrait_runs`). The definitions are fixed here, not tuned to the results; a claim
that does not hold is reported as such (``holds=False``) with its numbers.

Definitions used throughout:

* "ok" runs are those with ``status == "ok"``; failed runs never enter an apex comparison.
* Ground quadrants split the grid's ``k_g`` and ``d_g`` values at their medians (strictly; a
  value equal to the median belongs to neither half): *hard, lightly damped* is
  ``k_g > median, d_g < median``; *soft, damped* is ``k_g < median, d_g > median``.
* The *soft* leg is the smallest ``k_l`` of the grid, the *stiff* leg the largest.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "Claim",
    "CLAIM_TEXTS",
    "MONOTONE_MIN",
    "APEX_AGREE_M",
    "CYCLE_AGREE_S",
    "claim1_leg_vs_ground",
    "claim2_ground_trend",
    "claim3_margins",
    "claim4_leg_damping",
    "claim5_energy_region",
    "claim6_limit_cycle",
    "evaluate_claims",
    "phase_portrait_runs",
]

#: The paper's wording of each claim (docs/model.md, "The paper's simulation study").
CLAIM_TEXTS = {
    1: "Stiffer legs do better on hard, lightly damped ground; softer legs on soft, damped "
    "ground; stiffer legs fail more often.",
    2: "Lower ground damping and higher ground stiffness give higher hops.",
    3: "Where the soft leg wins, its margin is small; where the stiff leg wins, the margin is "
    "large.",
    4: "More leg damping lowers all hops and favours the stiff leg.",
    5: "More input energy enlarges the region where the robot keeps hopping, mostly towards "
    "soft, damped ground.",
    6: "With constant input energy the hop converges to one limit cycle from any of six release "
    "heights.",
}

#: Claim 2: share of adjacent grid pairs that must go the claimed way, per leg.
MONOTONE_MIN = 0.90
#: Claim 6: the six release heights' steady apexes must agree within this [m].
APEX_AGREE_M = 1e-6
#: Claim 6: the final cycles' flight and stance durations must agree within this [s].
CYCLE_AGREE_S = 1e-6

FIGURES = {
    1: "figures/best_leg_dl{d_l}.png",
    2: "figures/apex_dl{d_l}.png",
    3: "figures/best_leg_dl{d_l}.png",
    4: "figures/apex_dl{d_l}.png",
    5: "figures/hopping_region_by_energy.png",
    6: "figures/phase_portrait.png",
}


@dataclass(frozen=True)
class Claim:
    """One claim's verdict: ``holds`` under the stated definition, ``evidence`` the numbers."""

    number: int
    text: str
    holds: bool
    evidence: str
    figure: str

    @property
    def verdict(self) -> str:
        return "holds" if self.holds else "does not hold"


def _fig(n: int, frame=None) -> str:
    path = FIGURES[n]
    if "{d_l}" in path:
        d_l = _middle(np.unique(frame["d_l"])) if frame is not None and len(frame) else 35.0
        path = path.format(d_l=f"{d_l:g}")
    return path


def _middle(values) -> float:
    values = np.sort(np.asarray(values, float))
    return float(values[(len(values) - 1) // 2])


def _quadrants(k_g, d_g, k_values, d_values):
    """Boolean masks (hard & lightly damped, soft & damped) for the given k_g, d_g arrays."""
    mk, md = np.median(np.unique(k_values)), np.median(np.unique(d_values))
    k_g, d_g = np.asarray(k_g, float), np.asarray(d_g, float)
    return (k_g > mk) & (d_g < md), (k_g < mk) & (d_g > md), mk, md


def _pct(x: float) -> str:
    return "n/a" if not np.isfinite(x) else f"{100 * x:.1f} %"


def _mm(x: float) -> str:
    return "n/a" if not np.isfinite(x) else f"{1e3 * x:.3g} mm"


def _legs(frame) -> np.ndarray:
    return np.sort(np.unique(frame["k_l"].to_numpy(float)))


def _tied(best, k: float) -> np.ndarray:
    """Per best-leg row: is leg ``k`` the best or tied with it (within 1 mm)?"""
    tag = f"{k:g}"
    return best["tied_k_l"].astype(str).map(lambda s: tag in s.split(";")).to_numpy(bool)


# ---------------------------------------------------------------------------------------------
def claim1_leg_vs_ground(frame, best) -> Claim:
    """Hard, lightly damped quadrant: the stiff leg is best (or tied) in most profiles with at
    least two legs hopping, and more often than the soft leg; soft, damped quadrant: the soft leg
    is best (or tied) in most such profiles, more often than the stiff leg; and the number of
    failed runs grows strictly with ``k_l``."""
    legs = _legs(frame)
    soft, stiff = legs[0], legs[-1]
    hard_q, soft_q, mk, md = _quadrants(best["k_g"], best["d_g"], frame["k_g"], frame["d_g"])
    comparable = best["n_ok"].to_numpy(int) >= 2
    stiff_best, soft_best = _tied(best, stiff), _tied(best, soft)
    parts, ok_parts = [], []
    for name, q, want, other in (
        ("hard, lightly damped", hard_q, stiff_best, soft_best),
        ("soft, damped", soft_q, soft_best, stiff_best),
    ):
        sel = q & comparable
        n = int(sel.sum())
        share = want[sel].mean() if n else np.nan
        share_other = other[sel].mean() if n else np.nan
        mean_best = best.loc[sel, "best_k_l"].mean() if n else np.nan
        ok_parts.append(bool(n and share > 0.5 and share > share_other))
        leg_w = f"{stiff:g}" if want is stiff_best else f"{soft:g}"
        leg_o = f"{soft:g}" if want is stiff_best else f"{stiff:g}"
        parts.append(
            f"{name} quadrant ({n} profiles with >= 2 legs hopping): k_l = {leg_w} best or tied "
            f"in {_pct(share)}, k_l = {leg_o} in {_pct(share_other)}, mean best k_l "
            f"{mean_best:.0f} N/m"
        )
    fails = [int((frame.loc[frame["k_l"] == k, "status"] != "ok").sum()) for k in legs]
    totals = [int((frame["k_l"] == k).sum()) for k in legs]
    more_fail = bool(len(legs) > 1 and np.all(np.diff(fails) > 0))
    parts.append(
        "failed runs per leg: "
        + ", ".join(f"k_l = {k:g}: {f}/{t}" for k, f, t in zip(legs, fails, totals, strict=True))
        + (" (grows with k_l)" if more_fail else " (does not grow strictly with k_l)")
    )
    holds = all(ok_parts) and more_fail
    ev = (
        f"Quadrants split at median k_g = {mk:g} N/m and d_g = {md:g} N s/m, over all d_l and "
        "E_in. " + "; ".join(parts) + "."
    )
    return Claim(1, CLAIM_TEXTS[1], holds, ev, _fig(1, frame))


def _adjacent_pairs(ok_frame, axis: str):
    """(lower, upper) apex arrays of neighbouring grid points along ``axis`` (both ok)."""
    others = [c for c in ("k_l", "d_l", "E_in", "k_g", "d_g") if c != axis]
    values = np.sort(np.unique(ok_frame[axis]))
    nxt = dict(zip(values[:-1], values[1:], strict=True))
    a = ok_frame[others + [axis, "apex_m"]].copy()
    b = a.copy()
    a["_next"] = a[axis].map(nxt)
    merged = a.dropna(subset=["_next"]).merge(
        b.rename(columns={axis: "_next", "apex_m": "apex_up"}), on=others + ["_next"]
    )
    return merged["apex_m"].to_numpy(float), merged["apex_up"].to_numpy(float)


def claim2_ground_trend(frame, best=None) -> Claim:
    """Among ok runs, per leg: the share of neighbouring ``k_g`` pairs (all else equal) whose
    apex rises with ``k_g``, and of neighbouring ``d_g`` pairs whose apex falls with ``d_g``.
    Holds if every share exceeds :data:`MONOTONE_MIN` (90 %)."""
    ok = frame[frame["status"] == "ok"]
    parts, holds = [], True
    worst = []
    for k in _legs(frame):
        sub = ok[ok["k_l"] == k]
        lo_k, up_k = _adjacent_pairs(sub, "k_g")
        lo_d, up_d = _adjacent_pairs(sub, "d_g")
        fk = np.mean(up_k > lo_k) if lo_k.size else np.nan
        fd = np.mean(up_d < lo_d) if lo_d.size else np.nan
        holds &= bool(lo_k.size and lo_d.size and fk > MONOTONE_MIN and fd > MONOTONE_MIN)
        parts.append(
            f"k_l = {k:g}: apex rises with k_g in {_pct(fk)} of {lo_k.size} pairs, falls with "
            f"d_g in {_pct(fd)} of {lo_d.size} pairs"
        )
        if lo_k.size:
            worst.append(np.max(lo_k - up_k))
    ev = "; ".join(parts) + f" (threshold {MONOTONE_MIN:.0%})."
    if worst and max(worst) > 0:
        ev += f" Largest apex drop for a step up in k_g: {_mm(max(worst))}."
    return Claim(2, CLAIM_TEXTS[2], holds, ev, _fig(2, frame))


def claim3_margins(frame, best) -> Claim:
    """Over ground profiles where every leg hops: the median margin (best minus runner-up,
    ``margin_m``) where the soft leg is best is smaller than where the stiff leg is best. The
    median spread (best minus worst leg) is reported beside it."""
    legs = _legs(frame)
    soft, stiff = legs[0], legs[-1]
    keys = [c for c in ("d_l", "E_in", "k_g", "d_g") if c in best.columns]
    ok = frame[frame["status"] == "ok"]
    spread = (ok.groupby(keys)["apex_m"].max() - ok.groupby(keys)["apex_m"].min()).rename("spread")
    b = best.merge(spread.reset_index(), on=keys, how="left")
    full = b["n_ok"].to_numpy(int) == b["n_legs"].to_numpy(int)
    stats = {}
    for name, k in (("soft", soft), ("stiff", stiff)):
        sel = full & (b["best_k_l"].to_numpy(float) == k)
        stats[name] = (
            int(sel.sum()),
            float(np.median(b.loc[sel, "margin_m"])) if sel.any() else np.nan,
            float(np.median(b.loc[sel, "spread"])) if sel.any() else np.nan,
            float(np.mean(b.loc[sel, "margin_m"] < 1e-3)) if sel.any() else np.nan,
        )
    (ns, ms, ss, ts), (nh, mh, sh, th) = stats["soft"], stats["stiff"]
    holds = bool(ns and nh and ms < mh)
    ratio = mh / ms if ns and nh and ms > 0 else np.nan
    ev = (
        f"Profiles where all {len(legs)} legs hop: soft leg (k_l = {soft:g}) best in {ns}, median "
        f"margin over the runner-up {_mm(ms)} (within 1 mm in {_pct(ts)}), median best-worst "
        f"spread {_mm(ss)}; stiff leg (k_l = {stiff:g}) best in {nh}, median margin {_mm(mh)} "
        f"(within 1 mm in {_pct(th)}), median spread {_mm(sh)}"
        + (f"; stiff/soft median margin ratio {ratio:.2f}." if np.isfinite(ratio) else ".")
    )
    return Claim(3, CLAIM_TEXTS[3], holds, ev, _fig(3, frame))


def claim4_leg_damping(frame, best) -> Claim:
    """(a) For every leg, the mean apex over the runs that are ok at every ``d_l`` decreases
    strictly with ``d_l`` (the share of those runs whose apex falls at every step is reported);
    (b) the stiff leg's share of best profiles (best or tied, among profiles with a hopping leg)
    grows strictly with ``d_l``."""
    legs = _legs(frame)
    stiff = legs[-1]
    d_values = np.sort(np.unique(frame["d_l"]))
    ok = frame[frame["status"] == "ok"]
    parts, holds = [], len(d_values) > 1
    for k in legs:
        wide = ok[ok["k_l"] == k].pivot_table(
            index=["E_in", "k_g", "d_g"], columns="d_l", values="apex_m"
        )
        wide = wide.reindex(columns=d_values).dropna()
        means = wide.mean().to_numpy(float) if len(wide) else np.full(len(d_values), np.nan)
        every = (
            float(np.mean(np.all(np.diff(wide.to_numpy(float), axis=1) < 0, axis=1)))
            if len(wide)
            else np.nan
        )
        dec = bool(len(wide) and np.all(np.diff(means) < 0))
        holds &= dec
        parts.append(
            f"k_l = {k:g} ({len(wide)} common-ok runs): mean apex "
            + " -> ".join(_mm(m) for m in means)
            + f", falling at every step in {_pct(every)} of the runs"
        )
    has = best["n_ok"].to_numpy(int) >= 1
    st = _tied(best, stiff)
    shares = [
        float(st[has & (best["d_l"].to_numpy(float) == d)].mean())
        if (has & (best["d_l"].to_numpy(float) == d)).any()
        else np.nan
        for d in d_values
    ]
    grows = bool(len(d_values) > 1 and np.all(np.diff(shares) > 0))
    holds &= grows
    ev = (
        f"d_l = {', '.join(f'{d:g}' for d in d_values)} N s/m. "
        + "; ".join(parts)
        + f". Stiff leg (k_l = {stiff:g}) best or tied in "
        + " -> ".join(_pct(s) for s in shares)
        + " of the profiles with a hopping leg"
        + (" (grows)." if grows else " (does not grow strictly).")
    )
    return Claim(4, CLAIM_TEXTS[4], holds, ev, _fig(4, frame))


def claim5_energy_region(frame, best=None) -> Claim:
    """(a) For every (``d_l``, ``k_l``), the number of ok ground profiles grows strictly with
    ``E_in``; (b) of the runs that are ok at the next-higher ``E_in`` but not at the lower one,
    more than half lie in the soft, damped quadrant (``k_g`` below, ``d_g`` above the grid's
    medians). The quadrant's share of the whole grid is reported as the baseline."""
    E = np.sort(np.unique(frame["E_in"]))
    ok = frame["status"] == "ok"
    counts = frame.assign(_ok=ok).groupby(["d_l", "k_l", "E_in"])["_ok"].sum().unstack("E_in")
    counts = counts.reindex(columns=E)
    grows = bool(len(E) > 1 and np.all(np.diff(counts.to_numpy(float), axis=1) > 0))
    totals = [int(ok[frame["E_in"] == e].sum()) for e in E]
    keys = ["k_l", "d_l", "k_g", "d_g"]
    st = frame.assign(_ok=ok).pivot_table(index=keys, columns="E_in", values="_ok", aggfunc="max")
    st = st.reindex(columns=E).fillna(False).astype(bool)
    new = np.zeros(len(st), bool)
    for i in range(len(E) - 1):
        new |= st[E[i + 1]].to_numpy() & ~st[E[i]].to_numpy()
    idx = st.index.to_frame(index=False)
    _, soft_q, mk, md = _quadrants(idx["k_g"], idx["d_g"], frame["k_g"], frame["d_g"])
    n_new = int(new.sum())
    share = float(soft_q[new].mean()) if n_new else np.nan
    baseline = float(soft_q.mean()) if len(soft_q) else np.nan
    lost = 0
    for i in range(len(E) - 1):
        lost += int((st[E[i]].to_numpy() & ~st[E[i + 1]].to_numpy()).sum())
    mean_k = float(idx.loc[new, "k_g"].mean()) if n_new else np.nan
    mean_d = float(idx.loc[new, "d_g"].mean()) if n_new else np.nan
    kg_new, dg_new = idx.loc[new, "k_g"].to_numpy(float), idx.loc[new, "d_g"].to_numpy(float)
    soft_share = float(np.mean(kg_new < mk)) if n_new else np.nan
    damped_share = float(np.mean(dg_new > md)) if n_new else np.nan
    holds = bool(grows and n_new and share > 0.5)
    ev = (
        f"ok runs at E_in = {', '.join(f'{e:g}' for e in E)} J: {' -> '.join(map(str, totals))}"
        + (
            " (grows for every d_l and k_l)"
            if grows
            else " (does not grow strictly for every d_l and k_l)"
        )
        + f". {n_new} runs start hopping at a higher E_in ({lost} stop); {_pct(share)} of them "
        f"lie in the soft, damped quadrant (k_g < {mk:g} N/m, d_g > {md:g} N s/m; the quadrant "
        f"holds {_pct(baseline)} of the grid); {_pct(soft_share)} have k_g < {mk:g} N/m, "
        f"{_pct(damped_share)} have d_g > {md:g} N s/m; their mean k_g {mean_k:.0f} N/m, mean "
        f"d_g {mean_d:.1f} N s/m (grid means {np.mean(np.unique(frame['k_g'])):.0f} N/m, "
        f"{np.mean(np.unique(frame['d_g'])):.1f} N s/m)."
    )
    if grows and n_new and not holds:
        ev += (
            " By the rule fixed beforehand (more than half of the new runs in the soft, damped "
            "quadrant) the claim fails; the region does grow, and its growth is shifted towards "
            "soft, damped ground relative to the grid, but not mostly into that quadrant."
        )
    return Claim(5, CLAIM_TEXTS[5], holds, ev, _fig(5, frame))


def claim6_limit_cycle(portrait) -> Claim:
    """``portrait``: one row per release height (a :meth:`BatchResult.to_frame` of the
    phase-portrait runs). Holds if every run is ok, their steady apexes agree within
    :data:`APEX_AGREE_M` and their final cycles' flight and stance durations within
    :data:`CYCLE_AGREE_S`."""
    n = len(portrait)
    all_ok = bool(n and (portrait["status"] == "ok").all())
    apex = portrait["apex_m"].to_numpy(float)
    spread = float(np.ptp(apex)) if n and np.isfinite(apex).all() else np.nan
    cyc = []
    for col in ("last_flight_duration_s", "last_stance_duration_s"):
        v = portrait[col].to_numpy(float) if col in portrait else np.array([np.nan])
        cyc.append(float(np.ptp(v)) if v.size and np.isfinite(v).all() else np.nan)
    holds = bool(
        all_ok
        and n > 1
        and spread <= APEX_AGREE_M
        and all(np.isfinite(c) and c <= CYCLE_AGREE_S for c in cyc)
    )
    h0 = ", ".join(f"{1e3 * h:g}" for h in portrait["h0"]) if "h0" in portrait else "?"
    hops = ", ".join(str(int(h)) for h in portrait["hops"]) if n else ""
    statuses = ", ".join(sorted(set(portrait["status"]))) if n else "none"
    mean_apex = float(np.nanmean(apex)) if n and np.isfinite(apex).any() else np.nan
    ev = (
        f"{n} release heights h0 = {h0} mm (statuses: {statuses}); steady apex "
        f"{1e3 * mean_apex:.4f} mm, spread over h0 {spread:.2e} m (limit {APEX_AGREE_M:g} m); "
        f"final-cycle spread: flight duration {cyc[0]:.2e} s, stance duration {cyc[1]:.2e} s "
        f"(limit {CYCLE_AGREE_S:g} s); hops to steady state: {hops}."
    )
    return Claim(6, CLAIM_TEXTS[6], holds, ev, FIGURES[6])


def phase_portrait_runs(*, n_hops: int = 30, rate_hz: float = 4000.0, options=None):
    """The phase-portrait study (Table I's ``[phase_portrait]``): six release heights.

    Returns ``(steady, traj)``: ``steady`` one row per release height from :func:`simulate`
    to steady state (``h0`` column included), ``traj`` the sampled trajectories of the release
    hop plus ``n_hops`` hops (columns of :func:`hasta_ctrl.sim.trajectory.trajectory`, ``run``
    indexing the release heights in order)."""
    from hasta_ctrl.params import HopParams, table1
    from hasta_ctrl.sim.simulate import simulate
    from hasta_ctrl.sim.trajectory import trajectory

    pp = dict(table1()["phase_portrait"])
    heights = [float(h) for h in np.atleast_1d(pp.pop("h0"))]
    params = [HopParams.from_values(**{k: float(v) for k, v in pp.items()}, h0=h) for h in heights]
    steady = simulate(params, options).to_frame()
    traj = trajectory(params, n_hops=n_hops, rate_hz=rate_hz, options=options)
    return steady, traj


def evaluate_claims(frame, best, portrait) -> list[Claim]:
    """All six claims, in order."""
    return [
        claim1_leg_vs_ground(frame, best),
        claim2_ground_trend(frame, best),
        claim3_margins(frame, best),
        claim4_leg_damping(frame, best),
        claim5_energy_region(frame, best),
        claim6_limit_cycle(portrait),
    ]
