"""Benchmark: the plant's leg changes while the bellows move, the way the real-time simulated
robot makes them, side by side in one process.

A plant (``hasta_ctrl.sim.plant.Plant``, robot or paper physics) hops while the bellows ramp
5341 -> 3351 N/m (first-order lag, 1.5 s) for ``--seconds``; every 20 ms (the robot's leg
update, ``RobotConfig.leg_update_s``) ``set_leg`` brings the new stiffness and the energy of a
hold angle that changes with it, as the controller keeps ``E_in``. Paths, interleaved:

- ``before`` (the baseline: the robot's schedule before this change): a leg update every 10 ms
  and each new hold angle (every 20 ms, the Arduino's status period) a change of its own,
  each building the plant's constants anew (a different schedule, so a different motion);
- ``fresh``: the updates of the paths below, every change building the constants anew;
- ``reuse``: the plant's default: a change of ``E_in`` alone reuses the eigendecompositions;
- ``forecast``: as the robot does it, the next 12 stiffnesses prepared as one batch
  (``Plant.prepare``, its cost counted) with the energy of the hold angle of the moment,
  which has changed by the time they come (so they are rebased), and again when used up.

Timed: the thread CPU time of the ``set_leg`` and ``prepare`` calls (the ``advance_to``
between them is not counted). Every path but ``before`` must give the same motion, bit for bit
(checked). Prints per physics and path the mean and the 99th percentile per leg update in
milliseconds, the share of one core and the ratio to ``before``.

    python benchmarks/set_leg.py [--seconds 4] [--repeats 3]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from hasta_ctrl.params import HopParams
from hasta_ctrl.sim.plant import Plant, TouchTendon

UPDATE_S = 0.020
FORECAST = 12


def _bellows(k: float, dt: float) -> float:
    return k + (3351.0 - k) * (1.0 - math.exp(-dt / 1.5))


def _energy(k: float) -> float:
    """A hold angle's energy: ``E_in`` 0.97 J, off by the lookup table's error (a little
    different at each stiffness)."""
    return 0.97 * (1.0 + 0.004 * math.sin(k / 37.0))


def run(physics: str, path: str, seconds: float):
    hp = HopParams.from_values(k_l=5341.0, d_l=35.0, k_g=4420.0, d_g=35.2, E_in=0.97)
    external = physics == "robot"
    plant = Plant(hp, physics=physics, controller="external" if external else "builtin")
    if path in ("fresh", "before"):
        plant._constants = lambda new: None
    costs, states, tendon = [], [], TouchTendon()
    k, ahead = 5341.0, []
    every = round(UPDATE_S / 1e-3)
    if path == "before":  # a stiffness every 10 ms, a hold angle's energy every 20 ms
        every //= 2
    for n in range(1, round(seconds * 1000) + 1):
        t = n * 1e-3
        plant.advance_to(t)
        states.append(plant.z)
        if external:  # the controller's tendon: release at the touch, retract 150 ms later
            tendon.step(plant, t)
        if n % every:
            continue
        for _ in range(every):
            k = _bellows(k, 1e-3)
        c0 = time.thread_time()
        if path == "forecast":
            if ahead and ahead[0] == k:
                ahead.pop(0)
            else:
                ahead, kk = [], k
                for _ in range(FORECAST):
                    for _ in range(every):
                        kk = _bellows(kk, 1e-3)
                    ahead.append(kk)
                e_now = _energy(k) * 1.001  # the hold angle of the moment
                plant.prepare(plant.leg_params(k_l=x, E_in=e_now) for x in [k, *ahead])
        if path == "before":
            plant.set_leg(k_l=k)
            if n % (2 * every) == 0:
                plant.set_leg(E_in=_energy(k))
        else:
            plant.set_leg(k_l=k, E_in=_energy(k))
        costs.append(time.thread_time() - c0)
    if path == "before":  # per 20 ms: two stiffnesses and a hold angle
        costs = np.asarray(costs).reshape(-1, 2).sum(axis=1)
    return np.array(costs), np.array(states)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    paths = ("before", "fresh", "reuse", "forecast")
    print(f"leg updates every {1e3 * UPDATE_S:.0f} ms over {args.seconds:g} s of hopping")
    for physics in ("robot", "paper"):
        best: dict[str, np.ndarray] = {}
        reference = None
        for _ in range(args.repeats):
            for path in paths:
                costs, states = run(physics, path, args.seconds)
                if path == "before":
                    pass
                elif reference is None:
                    reference = states
                elif not np.array_equal(states, reference):
                    raise SystemExit(f"{physics}/{path}: the motion differs from 'fresh'")
                if path not in best or costs.mean() < best[path].mean():
                    best[path] = costs
        print(
            f"{physics} physics ({len(best['fresh'])} leg updates of 20 ms; the same motion on "
            "every path but 'before'):"
        )
        base = best["before"].mean()
        for path in paths:
            c = best[path]
            print(
                f"  {path:8s}: mean {1e3 * c.mean():.3f} ms, p99 {1e3 * np.quantile(c, 0.99):.3f} "
                f"ms per update, {100 * c.mean() / UPDATE_S:.1f} % of a core; "
                f"{base / c.mean():.2f}x"
            )


if __name__ == "__main__":
    main()
