"""Benchmark: the plant's work per tick of the simulated robot (``PlantPhysics.advance_to`` and
``PlantPhysics.state``, every 1 ms), the plain path and the current one side by side in one
process.

A plant (robot or paper physics) hops for ``--seconds`` of robot time, driven as the simulated
robot drives it (the tendon held at the start, released at the first tick in contact, retracted
150 ms later; robot physics) with a new leg every 20 ms for a second (the bellows moving) and a
ground switch at the third hop. Paths, interleaved:

- ``plain``: each tick's state evaluated at that time alone (``Plant.z``) and each advance
  through the cores' whole loop (``advance_to`` with an empty list of sample times);
- ``current``: ``PlantPhysics`` as it is: the states of the next ``LOOKAHEAD_TICKS`` ticks of
  a phase evaluated at once and kept while the phase lasts, an advance before the phase's
  planned end only moving the time.

Both must give the same states at every tick, bit for bit (checked). Timed: the thread CPU of
the two calls per tick (warm caches: in real time, beside the controller, the same work costs
about four times as much, docs/firmware-bridge.md). Prints per physics and path the best of
``--repeats`` in microseconds per tick and the ratio.

    python benchmarks/plant_tick.py [--seconds 3] [--repeats 3]
"""

from __future__ import annotations

import argparse
import time

from firmware_bridge.sim.plant_physics import GroundSwitch, PlantPhysics
from hasta_ctrl.params import HopParams
from hasta_ctrl.sim.plant import Plant

HP = HopParams.from_values(k_l=4279, d_l=35, k_g=4420, d_g=35.2, E_in=0.97, h0=0.05)


class _Plain(PlantPhysics):
    """Every state at its own time, every advance through the cores' whole loop."""

    def _plant_state(self, pl):
        return pl.z.tolist()

    def retract(self) -> None:
        first = self.plant is None
        super().retract()
        if first:  # the plant exists from the drop on: its advances with an empty sample list
            pl = self.plant
            pl.advance_to = lambda t, sample_times=None, *, until=None: Plant.advance_to(
                pl, t, [] if sample_times is None else sample_times, until=until
            )


def run(physics: str, plain: bool, seconds: float):
    """One driven run; ``(cpu_s, ticks, states)``."""
    cls = _Plain if plain else PlantPhysics
    phys = cls(HP, physics=physics, switches=(GroundSwitch(3, 2401.7, 53.3),))
    cpu, states, t_rel = 0.0, [], None
    n_end = round(seconds * 1000)
    for n in range(1, n_end + 1):
        t = n / 1000
        c0 = time.thread_time()
        phys.advance_to(t)
        st = phys.state()
        cpu += time.thread_time() - c0
        states.append((st.x_b, st.v_b, st.x_t, st.v_t, st.r, st.contact))
        if n == 3:
            phys.retract()
        elif physics == "robot" and t_rel is None and st.contact and n > 3:
            phys.release()
            t_rel = n
        elif t_rel is not None and n == t_rel + 150:
            phys.retract()
            t_rel = None
        if 1000 <= n < 2000 and n % 20 == 0:
            phys.set_leg(k_l=4279.0 + (n - 1000))
    return cpu, n_end, states


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    print(
        f"the plant's advance and state per 1 ms tick, {args.seconds:g} s of hopping, best of "
        f"{args.repeats} (lookahead {PlantPhysics.LOOKAHEAD_TICKS} ticks)"
    )
    for physics in ("robot", "paper"):
        run(physics, True, 0.5)  # warm-up: imports, the first plants
        best = {"plain": float("inf"), "current": float("inf")}
        ref = None
        for _ in range(args.repeats):
            for name in best:
                cpu, ticks, states = run(physics, name == "plain", args.seconds)
                best[name] = min(best[name], cpu / ticks)
                if ref is None:
                    ref = states
                elif states != ref:
                    raise SystemExit(f"{physics}: the {name} path gave other states")
        ratio = best["plain"] / best["current"]
        print(
            f"{physics:>5} physics: plain {best['plain'] * 1e6:6.1f} us/tick, current "
            f"{best['current'] * 1e6:6.1f} us/tick ({ratio:.2f}x); the same states: True"
        )


if __name__ == "__main__":
    main()
