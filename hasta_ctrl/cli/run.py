"""``hasta run`` (the closed loop on the simulated robot or the robot's bus) and ``hasta replay``
(a run's log offline): parse, call ``firmware_bridge.session`` / ``.replay``, print."""

from __future__ import annotations

import math
import sys

from hasta_ctrl.cli.options import integer, number, value_list

#: Most hops of one run: the controller keeps every 1 kHz sample and period in memory (about
#: 0.5 s of them per hop), so 100000 hops are already some 50 million of each.
MAX_HOPS = 100_000
#: Most leg settings of the selector (its apex table has N x N grounds for each).
MAX_SETTINGS = 10

#: Options that describe the simulated robot (refused with --backend can).
_SIM_ONLY = (
    ("ground", "--ground"),
    ("switch_to", "--switch-to"),
    ("at_hop", "--at-hop"),
    ("physics", "--physics"),
    ("seed", "--seed"),
    ("robot_rt_priority", "--robot-rt-priority"),
    ("plant", "--plant"),
)
_BUS_ONLY = (
    ("interface", "--interface"),
    ("channel", "--channel"),
    ("bitrate", "--bitrate"),
    ("data_bitrate", "--data-bitrate"),
    ("fd", "--fd"),
)


def register(subparsers) -> None:
    """Add ``run`` and ``replay`` to the ``hasta`` parser."""
    from hasta_ctrl.cli.bridge import _bus_options

    p = subparsers.add_parser(
        "run",
        help="hop with the ground estimator and the stiffness selector in the loop, on the "
        "simulated robot or the robot's CAN bus",
        description=(
            "Run the hopping controller (1 kHz) with the online ground estimator and the "
            "stiffness selector over CAN: on the simulated robot (--backend sim: the exact "
            "plant behind emulated Pico, Arduino, ESP32 and moteus nodes on a virtual bus) or "
            "on the robot (--backend can, python-can with --interface/--channel, "
            "CAN_INTERFACE/CAN_CHANNEL or ~/.canrc). Every frame goes to --log (BLF/ASC, with "
            "a run manifest LOG.json beside it for hasta replay); DIR gets hops.csv (one row "
            "per hop: apex, stiffness, estimates), estimates.csv, samples.csv, timing.csv, "
            "events.csv, summary.json, run.json and run.png. Ctrl-C or SIGTERM: safe stop, "
            "the log complete, nothing written to DIR."
        ),
    )
    p.add_argument("--backend", choices=("sim", "can"), required=True, help="sim or can")
    _bus_options(p)
    p.add_argument(
        "--hops",
        type=integer(low=1, high=MAX_HOPS),
        required=True,
        help=f"hops to run, 1 to {MAX_HOPS}",
    )
    p.add_argument(
        "--E-in",
        type=number(low=0, low_open=True),
        default=0.97,
        metavar="J",
        help="energy the controller injects per hop (default 0.97 J, the paper's experiments)",
    )
    p.add_argument(
        "--d-l",
        type=number(low=0),
        default=35.0,
        metavar="N*s/m",
        help="leg damping: the simulated robot's and the estimator's (default 35)",
    )
    p.add_argument(
        "--k-l",
        type=number(low=0, low_open=True),
        default=4279.0,
        metavar="N/m",
        help="starting leg stiffness, one of the settings (default 4279)",
    )
    p.add_argument("--ground", metavar="KG,DG", help="sim: the ground profile (default 4420,35.2)")
    p.add_argument("--switch-to", metavar="KG,DG", help="sim: the ground after the switch")
    p.add_argument(
        "--at-hop",
        type=integer(low=1, high=MAX_HOPS),
        help="sim: the first hop whose touchdown is on the new ground",
    )
    p.add_argument(
        "--physics",
        choices=("robot", "paper"),
        help="sim: the plant's physics (default robot; paper: the paper's model with the "
        "robot's 150 ms schedule, its tendon its own)",
    )
    p.add_argument(
        "--clock",
        choices=("lockstep", "realtime"),
        help="sim: lockstep (simulated time, deterministic; default) or realtime; can: realtime",
    )
    p.add_argument(
        "--seed", type=integer(low=0, high=2**63 - 1), help="sim: the robot's noise (default 0)"
    )
    p.add_argument(
        "--ideal-robot",
        action="store_true",
        help="sim: the robot of hasta adapt's semantics: an exact tendon (p = sqrt(2 E_in / "
        "k_l) at any stiffness), an Arduino status every tick, the bellows' lag every tick",
    )
    p.add_argument(
        "--settings",
        metavar="VALUES",
        type=value_list(max_count=MAX_SETTINGS, what="leg setting"),
        help=f"the selector's leg settings [N/m], 'a,b,c', at most {MAX_SETTINGS} (default "
        "3351,4279,5341)",
    )
    p.add_argument(
        "--no-select", action="store_true", help="estimate only: keep the starting stiffness"
    )
    p.add_argument(
        "--apex-table",
        metavar="FILE.npz",
        help="the selector's apex table: loaded if the file exists, else built and saved there",
    )
    p.add_argument(
        "--apex-grid",
        type=integer(low=5, high=201),
        default=49,
        metavar="N",
        help="the apex table's grid, N x N grounds per setting (default 49)",
    )
    p.add_argument(
        "--rt-priority",
        type=integer(low=0, high=99),
        default=50,
        metavar="N",
        help="real time: run the control loop (and the simulated robot's bus) under SCHED_FIFO "
        "at priority N where the system permits it (root or CAP_SYS_NICE; otherwise it runs "
        "at ordinary priority and says so); 0: ordinary scheduling (default 50)",
    )
    p.add_argument(
        "--robot-rt-priority",
        type=integer(low=0, high=98),
        metavar="N",
        help="sim, real time: the simulated robot's bus thread at SCHED_FIFO N instead of the "
        "control loop's (below it, the loop goes first when both share a CPU)",
    )
    p.add_argument(
        "--plant",
        choices=("process", "inline"),
        help="sim, real time: the simulated robot's physics in a process of its own (default) "
        "or in its bus thread (less CPU; for one shared CPU)",
    )
    p.add_argument(
        "--cpus",
        metavar="LIST",
        help="real time: run everything (controller, estimator, simulated robot) on these CPUs "
        "only, e.g. 0 (as taskset -c); on a virtual machine whose hypervisor takes time once "
        "both CPUs are busy, one CPU keeps the loop on time (docs/firmware-bridge.md)",
    )
    p.add_argument("--lut", metavar="FILE", help="compression table (CSV, or a fitted lut.json)")
    p.add_argument("--log", required=True, metavar="LOG.blf", help="frame log (.blf/.asc/.log)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.set_defaults(func=cmd_run)

    r = subparsers.add_parser(
        "replay",
        help="rerun the estimator and selector offline on a run's log (exactly)",
        description=(
            "Decode LOG (written by hasta run, with its manifest LOG.json beside it), give the "
            "samples the controller saw to a fresh estimator and selector with the run's "
            "settings, and write DIR/estimates.csv: the same estimates and choices as the "
            "run's, bit for bit. Also checks the choices against the setpoints in the log."
        ),
    )
    r.add_argument("log", metavar="LOG", help="a .blf/.asc/.log written by hasta run")
    r.add_argument("--out", required=True, metavar="DIR", help="output folder")
    r.set_defaults(func=cmd_replay)


def _pair(name: str, text: str) -> tuple[float, float]:
    parts = [t.strip() for t in text.split(",")]
    try:
        k_g, d_g = (float(t) for t in parts)
    except ValueError:
        raise ValueError(f"{name} must be KG,DG (two numbers), got {text!r}") from None
    for v, what in ((k_g, "k_g"), (d_g, "d_g")):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name}: {what} must be a positive number, got {text!r}")
    return k_g, d_g


def spec_from_args(args):
    """The :class:`~firmware_bridge.session.RunSpec` of the command line (ValueError naming
    the option for anything inconsistent)."""
    from firmware_bridge.backend import BusConfig
    from firmware_bridge.session import RunSpec
    from firmware_bridge.sim.plant_physics import GroundSwitch

    can = args.backend == "can"
    for attr, flag in _SIM_ONLY if can else _BUS_ONLY:
        if getattr(args, attr) is not None:
            where = "the simulated robot" if can else "--backend can"
            raise ValueError(f"{flag} is for {where} only")
    if can and args.ideal_robot:
        raise ValueError("--ideal-robot is for the simulated robot only")
    if can and args.clock == "lockstep":
        raise ValueError(
            "--clock lockstep needs the simulated robot (the robot's bus is real time)"
        )
    clock = args.clock or ("realtime" if can else "lockstep")
    for attr, flag in (("robot_rt_priority", "--robot-rt-priority"), ("plant", "--plant")):
        if clock == "lockstep" and getattr(args, attr) is not None:
            raise ValueError(f"{flag} is for --clock realtime only")
    if (args.switch_to is None) != (args.at_hop is None):
        raise ValueError("--switch-to and --at-hop go together")
    settings = (3351.0, 4279.0, 5341.0) if args.settings is None else args.settings
    switch = None
    if args.switch_to is not None:
        if args.at_hop > args.hops:
            raise ValueError(f"--at-hop {args.at_hop} is after the last hop (--hops {args.hops})")
        switch = GroundSwitch(args.at_hop, *_pair("--switch-to", args.switch_to))
    kw = {}
    if args.ground is not None:
        kw["ground"] = _pair("--ground", args.ground)
    if args.physics is not None:
        kw["physics"] = args.physics
    if args.seed is not None:
        kw["seed"] = args.seed
    if not args.no_select and not any(abs(args.k_l - k) <= 1e-9 * k for k in settings):
        listed = ", ".join(f"{k:g}" for k in settings)
        raise ValueError(f"--k-l {args.k_l:g} must be one of the settings ({listed})")
    return RunSpec(
        backend=args.backend,
        bus=BusConfig(
            interface=args.interface,
            channel=args.channel,
            bitrate=args.bitrate,
            data_bitrate=args.data_bitrate,
            fd=args.fd,
        ),
        hops=args.hops,
        E_in=args.E_in,
        d_l=args.d_l,
        k_l0=args.k_l,
        switch=switch,
        clock=clock,
        ideal=bool(args.ideal_robot),
        settings=settings,
        select=not args.no_select,
        apex_grid=args.apex_grid,
        apex_table_path=args.apex_table,
        lut_path=args.lut,
        rt_priority=args.rt_priority,
        robot_rt_priority=args.robot_rt_priority,
        plant=args.plant or "process",
        cpus=args.cpus,
        **kw,
    )


def cmd_run(args) -> int:
    from pathlib import Path

    from firmware_bridge.canlog import check_log_path
    from firmware_bridge.session import hop_table, load_lut, run_session, write_outputs
    from hasta_ctrl.atomic import Staging, Terminated, same_file

    spec = spec_from_args(args)
    log = check_log_path(args.log)
    if Path(log).is_dir():
        raise ValueError(f"--log {args.log} is a folder")
    if same_file(args.out, log):
        raise ValueError("--log and --out name the same path")
    if spec.apex_table_path is not None:
        parent = Path(spec.apex_table_path).parent
        if not parent.is_dir():
            raise ValueError(f"--apex-table {spec.apex_table_path}: folder {parent} does not exist")
    lut = load_lut(spec.lut_path)
    with Staging(args.out, label="--out") as stage:

        def say(line: str) -> None:
            print(line, flush=True)

        session = run_session(spec, log, lut=lut, say=say)
        if session.interrupted:
            ctl = session.controller
            done = sum(h.complete for h in ctl.hops)
            print(
                f"hasta run: {session.interrupted} after {done} hop(s): safe stop; the log "
                f"{log} holds every frame up to the stop; nothing written to {args.out}",
                file=sys.stderr,
            )
            if session.interrupted == "SIGTERM":
                raise Terminated("SIGTERM")
            raise KeyboardInterrupt
        _check_started(session, log, args.out)
        names = write_outputs(session, stage.path)
        hops = hop_table(session)
        _report(session, hops, log)
        stage.publish(last=("summary.json",))
    print(f"wrote {', '.join(names)} into {args.out}; log {log} (+ {Path(str(log)).name}.json)")
    safe = session.controller.latch.history
    faults = [s for s in safe if s.reason.label != "shutdown"]
    if faults:
        print(
            f"hasta run: error: the safe state latched: {faults[0].reason.label}: "
            f"{faults[0].detail}",
            file=sys.stderr,
        )
        return 1
    return 0


def _check_started(session, log, out) -> None:
    """On the robot's bus, a run that never left start-up (a node silent, moteus not
    answering: no robot on the bus, or it is off) is a user error: one line, exit 2, nothing
    written to ``out``. The frame log keeps what was sent (the stop commands), for the record."""
    ctl = session.controller
    if session.spec.backend != "can" or any(e["kind"] == "run" for e in ctl.events):
        return
    history = ctl.latch.history
    why = f"{history[0].reason.label}: {history[0].detail}" if history else ctl.stop_reason
    bus = f"{session.spec.bus.interface or ''}:{session.spec.bus.channel or ''}"
    raise ValueError(
        f"the robot did not start on the bus {bus} ({why or 'no answer'}): is it on the bus and "
        f"powered? Nothing written to {out}; the frames sent are in {log}"
    )


def _report(session, hops, log) -> None:
    import numpy as np

    from firmware_bridge.session import session_trip_timing

    spec = session.spec
    ctl = session.controller
    done = hops[hops["complete"]]
    if spec.backend == "sim":
        where = (
            f"simulated robot ({spec.physics} physics, {spec.clock} clock, seed {spec.seed}"
            + (", ideal robot" if spec.ideal else "")
            + ")"
        )
    else:
        where = f"robot bus {spec.bus.interface or ''}:{spec.bus.channel or ''} (real time)"
    span = f"{ctl.clock.now():.3f} s simulated, " if ctl.clock.lockstep else ""
    print(
        f"hasta run: {where}: {len(done)} hops ({span}{session.wall_s:.1f} s wall, "
        f"{session.cpu_s:.1f} s CPU), {ctl.frames_seen} frames logged to {log}"
    )
    if spec.backend == "sim":
        g = spec.ground
        line = f"  ground {g[0]:g} N/m, {g[1]:g} N s/m"
        if spec.switch is not None:
            line += (
                f"; from hop {spec.switch.hop}: {spec.switch.k_g:g} N/m, {spec.switch.d_g:g} N s/m"
            )
        print(line)
    changes = [e for e in ctl.events if e["kind"] == "stiffness"]
    hop_at = {}
    for e in changes:
        before = hops[hops["t_s"] <= e["t_s"] + 1e-9]
        hop_at[e["detail"]] = int(before["hop"].iloc[-1]) if len(before) else 0
    text = ", ".join(f"{d} (after the stance of hop {h})" for d, h in hop_at.items())
    print(f"  stiffness: {spec.k_l0:g} N/m at the start" + (f"; {text}" if text else ", unchanged"))
    ok = hops[hops["est_status"] == "ok"]
    n_est = len(ctl.estimates)
    n_ok = sum(1 for r in ctl.estimates if r["status"] == "ok")
    skipped = (
        f" ({n_est - n_ok} skipped by the estimator: see estimates.csv)" if n_ok < n_est else ""
    )
    print(f"  stances: {n_est} summarized, {n_ok} estimated{skipped}")
    if len(ok):
        last = ok.iloc[-1]
        line = (
            f"  last estimate (hop {int(last['hop'])}): k_g {last['k_g_est']:.1f} +- "
            f"{last['k_g_sd']:.1f} N/m, d_g {last['d_g_est']:.2f} +- {last['d_g_sd']:.2f} N s/m"
        )
        if np.isfinite(last["k_g_true"]):
            line += f" (true {last['k_g_true']:g}, {last['d_g_true']:g})"
        print(line)
    if len(done) and np.isfinite(done["apex_m"]).any():
        tail = done["apex_m"].iloc[-5:] * 1e3
        print(
            f"  apex of the last {len(tail)} hops: "
            + ", ".join(f"{a:.2f}" for a in tail)
            + " mm (simulated truth)"
        )
    s = ctl.summary()
    if ctl.clock.lockstep:
        timing = f"{s['steps']} control periods of simulated time"
    else:
        timing = (
            f"control period jitter p99 {s['period_jitter_p99_s'] * 1e3:.3f} ms, "
            f"{s['missed_periods']} missed periods, scheduling {session.scheduling}"
        )
        if session.spec.cpus is not None:
            timing += f", {session.placement}"
    print(f"  {timing}; stop: {ctl.stop_reason or 'safe state'}")
    if not ctl.clock.lockstep and session.robot_ticks:
        print(
            f"  simulated robot: {session.robot_ticks} ticks, {session.robot_stale_ticks} stale "
            f"(its plant late), {session.robot_late_ticks} begun over 1 ms late (the latest "
            f"{session.robot_max_tick_lateness_s * 1e3:.1f} ms)"
            + (
                f"; {session.robot_leg_updates} stiffness changes to its plant, "
                f"{session.robot_leg_forecast_hits} of them foreseen"
                if session.robot_leg_updates
                else ""
            )
        )
    behind = [
        f"{who} {peak / 1e3:.0f} kB"
        for who, peak in (
            ("the estimator's", session.estimator_backlog_peak_bytes),
            ("the frame log's", session.log_backlog_peak_bytes),
        )
        if peak
    ]
    if behind:
        print(
            "  processes behind the loop (what waited for them at most, sent later without "
            f"holding the loop): {', '.join(behind)}"
        )
    tt = session_trip_timing(session)
    if tt is not None:
        print(f"  timing at the trip, {tt.sentence()}")


def cmd_replay(args) -> int:
    from pathlib import Path

    from firmware_bridge.replay import replay_log
    from hasta_ctrl.atomic import Staging, atomic_path

    def say(line: str) -> None:
        print(line, flush=True)

    with Staging(args.out, label="--out") as stage:
        res = replay_log(args.log, say=say)
        with atomic_path(Path(stage.path) / "estimates.csv") as tmp:
            res.estimates.to_csv(tmp, index=False)
        est = res.estimates
        n_ok = int((est["status"] == "ok").sum()) if len(est) else 0
        print(
            f"hasta replay: {args.log}: {res.samples} samples after the start marker "
            f"({res.stale_frames} stale frames before it): {len(est)} stance summaries, "
            f"{n_ok} estimated"
        )
        chosen = ", ".join(f"{k:g}" for k in res.changes_chosen) or "none"
        sent = ", ".join(f"{k:g}" for k in res.setpoints_sent) or "none"
        print(f"  stiffness changes chosen: {chosen}; setpoint changes in the log: {sent}")
        stage.publish()
    print(f"wrote estimates.csv into {args.out}")
    if not res.setpoints_agree:
        print(
            "hasta replay: error: the replayed choices differ from the setpoints in the log",
            file=sys.stderr,
        )
        return 1
    return 0
