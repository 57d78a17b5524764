"""Run the simulated robot in its own process, on a ``hasta_ipc`` bus (real time).

    python -m firmware_bridge.sim.serve --socket /tmp/hasta.sock [--seconds 60]
        [--exit-with-parent [PID]] [--physics robot|paper|playback] [--k-l 4279] [--d-l 35]
        [--E-in 0.97]
        [--ground 4420,35.2] [--switch-to KG,DG --at-hop N] [--seed 0] [--noise 3e-4]
        [--ideal] [--truth truth.json] [--rt-priority 50] [--plant process|inline]

It starts the bus hub at ``--socket`` (relayed by the C relay's thread where
``firmware_bridge/sim/_hubrelay.c`` is built, else by the robot's loop), the simulated robot
(by default the exact plant with the robot physics, ``firmware_bridge.sim.plant_physics``;
``--physics playback`` plays back a recorded run of the paper physics instead, whose motion
does not answer the tendon; ``--plant process``, the default, runs it in a process of its own,
``--plant inline`` in the robot's bus thread, for a machine where the whole arrangement shares
one CPU: ``SimRobot.start(inline_physics=True)``), prints
``READY`` and runs until ``--seconds`` have passed or it gets SIGTERM/SIGINT; then, with
``--truth``, writes what the plant knew (touchdowns, hops and their apexes, events, ground
changes: :class:`~firmware_bridge.sim.plant_physics.PlantTruth`) as JSON. A controller in
another process reaches it with ``interface="hasta_ipc", channel=<socket>`` (``hasta run
--backend sim --clock realtime`` does this).
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading


def _wait(done: threading.Event, seconds: float, *, parent: int | None) -> None:
    """Until ``done`` is set or ``seconds`` have passed; with ``parent``, also until this
    process's parent is no longer ``parent`` (it died: the process was re-parented), checked
    every 0.2 s, so a robot whose controller was killed does not run on for ever."""
    import time

    end = time.monotonic() + seconds
    while not done.is_set():
        left = end - time.monotonic()
        if left <= 0 or (parent is not None and os.getppid() != parent):
            return
        done.wait(min(left, 0.2) if parent is not None else left)


def _pair(text: str) -> tuple[float, float]:
    a, b = (float(t) for t in text.split(","))
    return a, b


def main(argv=None) -> int:
    # the process that started this one, read first: read after READY (as it was), a parent
    # killed as soon as it saw READY could already be gone, and the robot ran on for ever
    parent = os.getppid()
    from firmware_bridge.clock import collector_paused, realtime_scheduling
    from firmware_bridge.sim.ipcbus import IpcHub, native_relay
    from firmware_bridge.sim.physics import TrajectoryPhysics
    from firmware_bridge.sim.plant_physics import GroundSwitch, PlantPhysics
    from firmware_bridge.sim.robot import ProcessPhysics, RobotConfig, SimRobot
    from hasta_ctrl.atomic import atomic_path
    from hasta_ctrl.cli import HastaParser
    from hasta_ctrl.params import HopParams

    ap = HastaParser(
        prog="python -m firmware_bridge.sim.serve", description=__doc__.splitlines()[0]
    )
    ap.add_argument("--socket", required=True, help="path of the bus socket to create")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--physics", choices=("robot", "paper", "playback"), default="robot")
    ap.add_argument("--n-hops", type=int, default=40, help="playback: hops of the recording")
    ap.add_argument("--k-l", type=float, default=4279.0)
    ap.add_argument("--d-l", type=float, default=35.0)
    ap.add_argument("--E-in", type=float, default=0.97)
    ap.add_argument("--ground", type=_pair, default=(4420.0, 35.2))
    ap.add_argument("--switch-to", type=_pair)
    ap.add_argument("--at-hop", type=int)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise", type=float, default=3e-4, help="compression noise sd [m]")
    ap.add_argument("--ideal", action="store_true", help="RobotConfig.ideal (hasta adapt's)")
    ap.add_argument("--truth", help="write the plant's truth here at the end (JSON)")
    ap.add_argument("--counts", help="write the robot's tick counts here at the end (JSON)")
    ap.add_argument(
        "--pipeline-ticks",
        type=int,
        default=1,
        help="how many ticks ahead its plant computes (RobotConfig.pipeline_ticks)",
    )
    ap.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        help="run the robot's bus thread at SCHED_FIFO with this priority where permitted "
        "(it stands for hardware, which is never late), its physics one below; 0: ordinary "
        "scheduling",
    )
    ap.add_argument(
        "--plant",
        choices=("process", "inline"),
        default="process",
        help="where the physics runs: a process of its own (default) or the robot's bus thread",
    )
    ap.add_argument(
        "--exit-with-parent",
        nargs="?",
        type=int,
        const=0,
        default=None,
        metavar="PID",
        help="end (as on SIGTERM) when the process that started this one is gone; with PID "
        "(the starter's own), also when it was gone before this one could look",
    )
    args = ap.parse_args(argv)
    rkw = {"seed": args.seed, "k_l0": args.k_l, "compression_noise_m": args.noise}
    rkw["pipeline_ticks"] = args.pipeline_ticks
    try:  # every setting checked before a process starts: one line and exit 2 if refused
        hp = HopParams.from_values(
            k_l=args.k_l, d_l=args.d_l, k_g=args.ground[0], d_g=args.ground[1], E_in=args.E_in
        )
        cfg = RobotConfig.ideal(**rkw) if args.ideal else RobotConfig(**rkw)
        switches = ()
        if args.switch_to is not None:
            switches = (GroundSwitch(args.at_hop, *args.switch_to),)
    except ValueError as exc:
        ap.error(str(exc))
    # the physics in a process of its own: its work never holds the bus thread's interpreter;
    # real time, one priority below the bus thread (which answers the moteus commands)
    physics_rt = max(args.rt_priority - 1, 1) if args.rt_priority else 0
    if args.physics == "playback":
        factory, kwargs = TrajectoryPhysics.from_params, {"n_hops": args.n_hops}
    else:
        factory, kwargs = PlantPhysics, {"physics": args.physics, "switches": switches}
    inline = args.plant == "inline"
    if inline:  # in the bus thread (SimRobot.start(inline_physics=True))
        physics = factory(hp, **kwargs)
    else:
        physics = ProcessPhysics(factory, hp, rt_priority=physics_rt, **kwargs)
    # the bus hub: relayed in C from a thread of its own, which holds no interpreter lock (at
    # a real-time priority one above the robot's: it stands for the bus); without the
    # extension, from the robot's loop (SimRobot.start(pump=...))
    hub_rt = min(args.rt_priority + 1, 99) if args.rt_priority else 0
    hub = IpcHub(args.socket, thread=native_relay() is not None, rt_priority=hub_rt)
    robot = SimRobot(physics, args.socket, config=cfg, interface="hasta_ipc")
    done = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: done.set())
    # Real time: nothing may stall the robot's threads once it runs. The DBC is loaded now (not
    # at the first Pico sample: ~80 ms), and the collector does not run while the robot does
    # (full collections over what exists, ~50k objects, had held the interpreter for 10-20 ms,
    # young ones up to 5 ms: a missed 5 ms moteus reply).
    robot.protocol.db  # noqa: B018 - loads the DBC
    # the robot's thread inherits the scheduling; this one keeps it while the robot runs, so
    # that it never holds the interpreter lock at a lower priority than the robot's thread
    with collector_paused(), realtime_scheduling(args.rt_priority):
        robot.start(pump=None if hub.native else hub.pump, inline_physics=inline)
        print("READY", flush=True)
        if args.exit_with_parent is not None and args.exit_with_parent > 0:
            parent = args.exit_with_parent
        _wait(done, args.seconds, parent=parent if args.exit_with_parent is not None else None)
        robot.close()
    hub.close()
    if inline:  # the plant's truth (None for the playback)
        truth = physics.finish() if hasattr(physics, "finish") else None
    else:
        truth = physics.close()
    if args.counts:
        with atomic_path(args.counts) as tmp:
            counts = {
                "ticks": robot.ticks,
                "stale_ticks": robot.stale_ticks,
                "late_ticks": robot.late_ticks,
                "max_tick_lateness_s": robot.max_tick_lateness_s,
                "leg_updates": robot.leg_updates,
                "leg_forecast_hits": robot.leg_forecast_hits,
            }
            tmp.write_text(json.dumps(counts) + "\n")
    if args.truth and truth is not None:
        with atomic_path(args.truth) as tmp:
            tmp.write_text(json.dumps(truth.to_json()) + "\n")
    if robot.error is not None:
        print(f"robot stopped: {robot.error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
