"""Run the simulated robot in its own process, on a ``hasta_ipc`` bus (real time).

    python -m firmware_bridge.sim.serve --socket /tmp/hasta.sock [--seconds 10] [--n-hops 40]

It starts the bus hub at ``--socket``, the simulated robot (a played-back run of the exact
simulator for the robot's defaults: k_l 4279 N/m, d_l 35, ground (4420, 35.2), E_in 0.97 J),
prints ``READY`` and runs until ``--seconds`` have passed or it gets SIGTERM/SIGINT. A
controller in another process reaches it with ``interface="hasta_ipc", channel=<socket>``.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading


def main(argv=None) -> int:
    from firmware_bridge.sim.ipcbus import IpcHub
    from firmware_bridge.sim.physics import TrajectoryPhysics
    from firmware_bridge.sim.robot import SimRobot
    from hasta_ctrl.params import HopParams

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--socket", required=True, help="path of the bus socket to create")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--n-hops", type=int, default=40, help="hops of the played-back run")
    args = ap.parse_args(argv)
    hp = HopParams.from_values(k_l=4279, d_l=35, k_g=4420, d_g=35.2, E_in=0.97)
    physics = TrajectoryPhysics.from_params(hp, n_hops=args.n_hops)
    hub = IpcHub(args.socket)
    robot = SimRobot(physics, args.socket, interface="hasta_ipc")
    done = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    robot.start()
    print("READY", flush=True)
    done.wait(args.seconds)
    robot.close()
    hub.close()
    if robot.error is not None:
        print(f"robot stopped: {robot.error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
