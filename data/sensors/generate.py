"""Regenerate the example sensor log ``example_log.csv`` (and its truth, ``example_truth.csv``).

A synthetic log, not a measurement: the project's robot physics (``docs/model.md``; contact and
tendon as separate modes, a massless relaxing plate) as the robot runs it, the exact plant
driven by the robot's controller on the 1 kHz sample grid (released at the touch-onset sample,
retracted at the first sample 150 ms later; ``hasta_ctrl.synthlog.RobotPhysics``); leg
``k_l = 4279 N/m`` (a hardware setting), ``d_l = 35 N s/m``, ``E_in = 0.97 J`` (Table I's robot
values), released from 0.05 m; 8 stances on the ground ``(4420 N/m, 17.1 N s/m)``, then 8 on
``(3410.8 N/m, 53.3 N s/m)`` (the emulator's settings; the change right after the 8th stance's
retraction, the toe in the air); compression noise 0.3 mm, seed 0. Run from the repository
root: ``python data/sensors/generate.py``.
"""

from pathlib import Path

from hasta_ctrl.sensorlog import write_sensor_log
from hasta_ctrl.synthlog import GroundSpell, RobotPhysics, synthetic_log

HERE = Path(__file__).resolve().parent


def main() -> None:
    log = synthetic_log(
        [GroundSpell(4420.0, 17.1, 8), GroundSpell(3410.8, 53.3, 8)],
        k_l=4279.0,
        d_l=35.0,
        E_in=0.97,
        physics=RobotPhysics(),
        seed=0,
    )
    if log.status != "ok":
        raise SystemExit(f"the example run failed: {log.status}")
    write_sensor_log(log.to_frame(), HERE / "example_log.csv")
    log.truth_frame().to_csv(HERE / "example_truth.csv", index=False, float_format="%.9g")
    print(f"wrote {len(log.t_s)} samples ({log.t_s[-1]:.3f} s), {len(log.hops)} stances")


if __name__ == "__main__":
    main()
