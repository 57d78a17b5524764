"""One closed-loop run of the hopping controller with the ground estimator and the stiffness
selector, on the simulated robot or on the robot's bus: what ``hasta run`` does.

:class:`RunSpec` says what to run (backend, clock, physics, scenario, leg, selector, seed);
:func:`run_session` builds it all, runs the controller to the requested number of hops (or a
Ctrl-C / SIGTERM: the same safe stop) and returns a :class:`Session`: the controller, the
simulated robot's physics (the truth: apexes, grounds), the adapters. :func:`hop_table` is the
per-hop table (the controller's hops with the plant's apex and ground), :func:`write_outputs`
writes the run's folder, :func:`manifest` the run's description that ``hasta replay`` needs
(written beside the log as ``<log>.json``).

The frame log is written to a temporary file beside its path and renamed into place when the
run ends (normally, in the safe state or after a signal): a reader never sees a BLF file being
written, and the log of an interrupted run holds every frame up to its stop.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from firmware_bridge.backend import BusConfig
from firmware_bridge.sim.plant_physics import GroundSwitch
from hasta_ctrl.params import require_integer, require_number

__all__ = [
    "MANIFEST_SCHEMA",
    "RunSpec",
    "Session",
    "SessionError",
    "build_apex_table",
    "estimator_config",
    "hop_table",
    "load_lut",
    "manifest",
    "manifest_path",
    "run_session",
    "write_outputs",
]

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_LUT = ROOT / "data" / "compression" / "table.csv"
MANIFEST_SCHEMA = "hasta-run/1"

#: The first columns of hops.csv, in this order (the rest follow).
HOP_COLUMNS = (
    "hop",
    "t_s",
    "apex_m",
    "k_l_cmd",
    "k_g_est",
    "d_g_est",
    "k_g_sd",
    "d_g_sd",
    "k_l_actual",
    "k_l_chosen",
    "k_g_true",
    "d_g_true",
    "est_status",
)


@dataclass(frozen=True)
class RunSpec:
    """What to run (SI units). ``backend`` ``"sim"`` (the simulated robot on a virtual bus) or
    ``"can"`` (the robot, through ``bus``); ``clock`` ``"lockstep"`` (sim only) or
    ``"realtime"``; the controller's ``E_in`` and starting stiffness ``k_l0``; the leg damping
    ``d_l`` (the simulated robot's and the estimator's); the simulated ground ``ground`` and an
    optional ``switch``; ``physics`` of the simulated robot (``"robot"`` or ``"paper"``);
    ``ideal``: the simulated robot of ``hasta adapt``'s semantics (``RobotConfig.ideal``);
    ``settings`` and ``select`` for the selector; ``noise_m`` the compression noise (the
    simulated Pico's and the estimator's); ``leg_update`` (``EstimatorAdapter``); the apex
    table's grid ``apex_grid`` and cache file ``apex_table_path``; the compression table
    ``lut_path`` (CSV table or fitted JSON; default the shipped synthetic table);
    ``rt_priority``: real time, the ``SCHED_FIFO`` priority of the control loop (and of the
    simulated robot's bus) where the system permits it, 0 for ordinary scheduling
    (:class:`~firmware_bridge.clock.realtime_scheduling`); real time on the simulated robot:
    ``robot_rt_priority`` the robot's bus thread's (its bus hub one above, its plant's process
    one below; None: ``rt_priority``), ``plant`` where its physics runs (``"process"``, a
    process of its own, or ``"inline"``, the robot's bus thread), ``cpus`` the CPUs of the
    whole run, every process it starts included (:class:`~firmware_bridge.clock.cpu_affinity`;
    None: not pinned). docs/firmware-bridge.md, "Real time", says when which helps."""

    backend: str = "sim"
    bus: BusConfig = field(default_factory=BusConfig)
    hops: int = 20
    E_in: float = 0.97
    d_l: float = 35.0
    k_l0: float = 4279.0
    ground: tuple = (4420.0, 35.2)
    switch: GroundSwitch | None = None
    physics: str = "robot"
    clock: str = "lockstep"
    seed: int = 0
    ideal: bool = False
    settings: tuple = (3351.0, 4279.0, 5341.0)
    select: bool = True
    noise_m: float = 3e-4
    leg_update: str = "tick"
    apex_grid: int = 49
    apex_table_path: str | None = None
    lut_path: str | None = None
    h0: float = 0.05
    rt_priority: int = 50
    robot_rt_priority: int | None = None
    plant: str = "process"
    cpus: tuple | None = None

    def __post_init__(self):
        if self.backend not in ("sim", "can"):
            raise ValueError(f"backend must be 'sim' or 'can', got {self.backend!r}")
        if self.clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock must be 'lockstep' or 'realtime', got {self.clock!r}")
        if self.backend == "can" and self.clock != "realtime":
            raise ValueError("the robot's bus runs on the wall clock: use --clock realtime")
        if self.physics not in ("robot", "paper"):
            raise ValueError(f"physics must be 'robot' or 'paper', got {self.physics!r}")
        if isinstance(self.hops, bool) or not isinstance(self.hops, int) or self.hops < 1:
            raise ValueError(f"hops must be a positive integer, got {self.hops!r}")
        for name in ("E_in", "k_l0", "noise_m", "h0"):
            require_number("RunSpec", name, getattr(self, name))
        require_number("RunSpec", "d_l", self.d_l, allow_zero=True)
        if len(self.ground) != 2:
            raise ValueError(f"ground must be (k_g, d_g), got {self.ground!r}")
        for v in self.ground:
            require_number("RunSpec", "ground", v)
        if self.switch is not None and self.switch.hop > self.hops:
            raise ValueError(
                f"the ground switch at hop {self.switch.hop} comes after the last hop ({self.hops})"
            )
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        settings = tuple(float(k) for k in self.settings)
        object.__setattr__(self, "settings", settings)
        if not settings:
            raise ValueError("the selector needs at least one setting")
        for k in settings:
            require_number("RunSpec", "settings", k)
        if self.select and not any(abs(self.k_l0 - k) <= 1e-9 * k for k in settings):
            raise ValueError(
                f"the starting stiffness {self.k_l0:g} N/m must be one of the selector's "
                f"settings ({', '.join(f'{k:g}' for k in settings)})"
            )
        if isinstance(self.apex_grid, bool) or not isinstance(self.apex_grid, int):
            raise ValueError(f"apex_grid must be an integer, got {self.apex_grid!r}")
        if not 5 <= self.apex_grid <= 201:
            raise ValueError(f"apex_grid must be 5..201, got {self.apex_grid}")
        rt = self.rt_priority
        if isinstance(rt, bool) or not isinstance(rt, int) or not 0 <= rt <= 99:
            raise ValueError(f"rt_priority must be an integer 0..99, got {rt!r}")
        if self.robot_rt_priority is not None:
            require_integer("RunSpec", "robot_rt_priority", self.robot_rt_priority, 0, 98)
        if self.plant not in ("process", "inline"):
            raise ValueError(f"plant must be 'process' or 'inline', got {self.plant!r}")
        if self.cpus is not None:
            from firmware_bridge.clock import parse_cpus

            object.__setattr__(self, "cpus", parse_cpus(self.cpus))
        if self.leg_update not in ("tick", "touchdown", "summary"):
            raise ValueError(
                f"leg_update must be 'tick', 'touchdown' or 'summary', got {self.leg_update!r}"
            )

    @property
    def robot_priority(self) -> int:
        """The simulated robot's bus thread's ``SCHED_FIFO`` priority (real time):
        ``robot_rt_priority``, else the loop's ``rt_priority``."""
        return self.rt_priority if self.robot_rt_priority is None else self.robot_rt_priority

    @property
    def params(self):
        """The simulated robot's ``HopParams`` at the start."""
        from hasta_ctrl.params import HopParams

        return HopParams.from_values(
            k_l=self.k_l0,
            d_l=self.d_l,
            k_g=self.ground[0],
            d_g=self.ground[1],
            E_in=self.E_in,
            h0=self.h0,
        )

    @property
    def table_physics(self) -> str:
        """The physics the selector's apex table is built with (the robot's for the bus)."""
        return self.physics if self.backend == "sim" else "robot"


# ----------------------------------------------------------------------------- building
def load_lut(path: str | os.PathLike | None = None):
    """The compression table: a measured CSV (fitted here) or a fitted ``lut.json``."""
    from firmware_bridge.compression import CompressionMap

    p = Path(path) if path is not None else DEFAULT_LUT
    if p.suffix.lower() == ".json":
        return CompressionMap.load(p)
    return CompressionMap.from_table(p)


def estimator_config(spec: RunSpec):
    """The estimator's settings for this run: the leg (``k_l0``, ``d_l``, ``E_in``), the
    physics it models (the robot physics on the bus and for the simulated robot's robot
    physics, as ``hasta adapt``; the paper physics with the robot's tendon schedule for the
    simulated robot's paper physics), the controller's lift-off delay, the compression noise,
    the tendon's reported switches in real time (robot physics); everything else the
    estimator's defaults."""
    from firmware_bridge.controller import ControllerConfig
    from hasta_ctrl.estimator import EstimatorConfig

    physics = spec.table_physics
    return EstimatorConfig(
        k_l=spec.k_l0,
        d_l=spec.d_l,
        E_in=spec.E_in,
        physics=physics,
        robot_guards=physics == "paper",
        noise_m=spec.noise_m,
        liftoff_delay_s=ControllerConfig().liftoff_delay_s,
        # in real time the tendon's commands act a sample or more after the one they are
        # decided on: the controller reports when (PI_TENDON); lockstep keeps the schedule
        tendon_reports=physics == "robot" and spec.clock == "realtime",
    )


#: Real time: how many ticks ahead the simulated robot's plant computes
#: (``RobotConfig.pipeline_ticks``; its commands act that many samples after the one they are
#: taken after).
SIM_PIPELINE_TICKS = 3


def tendon_lag_samples(spec: RunSpec) -> int:
    """Real time: how many Pico samples after the last one before moteus's reply a tendon
    switch takes effect (``ControllerConfig.tendon_lag_samples``): the simulated robot's
    pipeline when its plant runs in a process of its own (the plant is that many ticks
    ahead); 0 when it runs in the robot's bus thread (a command taken between two ticks acts
    at the plant's time, the last sample's); 1 on the robot (which acts on receipt, before the
    next sample)."""
    if spec.backend != "sim":
        return 1
    if spec.clock == "realtime" and spec.plant == "inline":
        return 0
    return SIM_PIPELINE_TICKS


def apex_spec(spec: RunSpec) -> dict:
    return {
        "physics": spec.table_physics,
        "settings": list(spec.settings),
        "d_l": spec.d_l,
        "E_in": spec.E_in,
        "k_g_range": [1500.0, 8000.0],
        "d_g_range": [5.0, 150.0],
        "n": spec.apex_grid,
    }


def build_apex_table(aspec: dict, path: str | None = None, *, say=None):
    """The selector's apex table for ``aspec`` (:func:`apex_spec`): loaded from ``path`` if it
    exists (it must be for the same settings, leg and grid), else built (and saved there)."""
    import numpy as np

    from firmware_bridge.adapters import apex_table
    from hasta_ctrl.selector import ApexTable

    n = int(aspec["n"])
    if path is not None and Path(path).exists():
        try:
            table = ApexTable.load(path)
        except (OSError, ValueError, KeyError) as exc:
            raise ValueError(f"--apex-table {path}: not an apex table ({exc})") from None
        grid_ok = (
            table.apex_m.shape == (len(aspec["settings"]), n, n)
            and np.allclose(table.settings, aspec["settings"], rtol=1e-12, atol=0)
            and abs(table.log_k_g[0] - math.log(aspec["k_g_range"][0])) < 1e-12
            and abs(table.log_k_g[-1] - math.log(aspec["k_g_range"][1])) < 1e-12
            and abs(table.log_d_g[0] - math.log(aspec["d_g_range"][0])) < 1e-12
            and abs(table.log_d_g[-1] - math.log(aspec["d_g_range"][1])) < 1e-12
        )
        if not grid_ok or table.d_l != aspec["d_l"] or table.E_in != aspec["E_in"]:
            raise ValueError(
                f"--apex-table {path}: made for other settings, leg or grid (settings "
                f"{', '.join(f'{k:g}' for k in table.settings)}, d_l {table.d_l:g}, E_in "
                f"{table.E_in:g}); remove it to build a new one"
            )
        return table
    if say is not None:
        runs = len(aspec["settings"]) * n * n
        say(f"building the selector's apex table ({runs} runs, {aspec['physics']} physics) ...")
    table = apex_table(
        aspec["settings"],
        physics=aspec["physics"],
        d_l=aspec["d_l"],
        E_in=aspec["E_in"],
        k_g_range=tuple(aspec["k_g_range"]),
        d_g_range=tuple(aspec["d_g_range"]),
        n=n,
    )
    if path is not None:
        table.save(path)
    return table


def manifest_path(log_path: str | os.PathLike) -> Path:
    """Where a run's description is kept: beside the log, ``<log>.json``."""
    return Path(f"{log_path}.json")


def manifest(spec: RunSpec, table_digest: str | None) -> dict:
    """What ``hasta replay`` needs to rerun the estimator and selector on the log."""
    from hasta_ctrl.params import RobotParams

    est = estimator_config(spec)
    if est.robot != RobotParams():
        raise ValueError("the estimator's robot differs from Table I: cannot describe it")
    est_fields = {f.name: getattr(est, f.name) for f in fields(est) if f.name != "robot"}
    sel = None
    if spec.select:
        from hasta_ctrl.selector import SelectorConfig

        sel = asdict(SelectorConfig(settings=spec.settings))
    return {
        "schema": MANIFEST_SCHEMA,
        "backend": spec.backend,
        "clock": spec.clock,
        "k_l0": spec.k_l0,
        "E_in": spec.E_in,
        "estimator": est_fields,
        "leg_update": spec.leg_update,
        "tendon_lag_samples": tendon_lag_samples(spec),
        "selector": sel,
        "apex_table": None
        if sel is None
        else {**apex_spec(spec), "sha256": table_digest, "path": spec.apex_table_path},
        "scenario": None
        if spec.backend != "sim"
        else {
            "physics": spec.physics,
            "ground": list(spec.ground),
            "switch": None if spec.switch is None else asdict(spec.switch),
            "d_l": spec.d_l,
            "seed": spec.seed,
            "ideal": spec.ideal,
            "noise_m": spec.noise_m,
            "h0": spec.h0,
        },
    }


# ------------------------------------------------------------------------------ running
@dataclass
class Session:
    """A finished run: the spec, the controller, the estimator and selector adapters, the
    simulated robot's physics (None on the bus), the log's path, wall and CPU seconds."""

    spec: RunSpec
    controller: object
    estimator: object
    selector: object | None
    physics: object | None
    robot: object | None
    log_path: Path | None
    manifest: dict
    wall_s: float = math.nan
    cpu_s: float = math.nan
    robot_cpu_s: float = math.nan  # the robot's own process over the run (real time, Linux)
    estimator_cpu_s: float = math.nan  # the estimator's own process over the run (real time)
    scheduling: str = "simulated time"  # the control loop's (realtime_scheduling)
    # real time, simulated robot: its ticks, and those whose samples reported an older state
    # (its plant was late: SimRobot.stale_ticks)
    robot_ticks: int = 0
    robot_stale_ticks: int = 0
    robot_late_ticks: int = 0
    robot_max_tick_lateness_s: float = math.nan
    placement: str = "the CPUs the system gives (not pinned)"
    # the simulated robot's stiffness changes to its plant, and those it had foreseen and
    # prepared ahead (real time; SimRobot.leg_updates, leg_forecast_hits)
    robot_leg_updates: int = 0
    robot_leg_forecast_hits: int = 0
    # real time: the most that ever waited for the estimator's and the frame log's processes
    # to take it [bytes] (WorkerProcess.backlog_peak_bytes; 0: they always kept up)
    estimator_backlog_peak_bytes: int = 0
    log_backlog_peak_bytes: int = 0

    @property
    def interrupted(self) -> str | None:
        """``SIGINT`` or ``SIGTERM`` when a signal ended the run."""
        why = self.controller.stop_reason
        return why if why in ("SIGINT", "SIGTERM") else None


class _LogFile:
    """The frame log, written beside its path and renamed into place at the end (real time:
    by a process of its own, :class:`~firmware_bridge.canlog.ProcessFrameLog`)."""

    def __init__(self, path: Path, *, realtime: bool = False):
        from firmware_bridge.canlog import FrameLog, ProcessFrameLog, check_log_path

        self.path = check_log_path(path)
        from hasta_ctrl.atomic import default_mode

        fd, tmp = tempfile.mkstemp(
            prefix=f".{self.path.stem}.tmp-", suffix=self.path.suffix, dir=self.path.parent
        )
        os.close(fd)
        self.tmp = Path(tmp)
        os.chmod(self.tmp, default_mode())
        try:
            self.log = (ProcessFrameLog if realtime else FrameLog)(self.tmp)
        except BaseException:
            self.tmp.unlink(missing_ok=True)
            raise

    def finish(self, keep: bool, manifest: dict) -> None:
        from hasta_ctrl.atomic import atomic_path

        self.log.close()
        if not keep:
            self.tmp.unlink(missing_ok=True)
            return
        os.replace(self.tmp, self.path)
        with atomic_path(manifest_path(self.path)) as tmp:
            tmp.write_text(json.dumps(manifest, indent=1) + "\n")


class SessionError(ValueError):
    """The run could not go on (e.g. the simulated robot's process failed); one line."""


class _RobotProcess:
    """The simulated robot in its own process (real time): ``python -m firmware_bridge.sim.serve``
    on a ``hasta_ipc`` bus in a private temporary folder; :meth:`finish` stops it and returns
    the plant's truth (:class:`~firmware_bridge.sim.plant_physics.PlantTruth`)."""

    def __init__(self, spec: RunSpec):
        import subprocess
        import sys

        from firmware_bridge.worker import child_env

        self.dir = Path(tempfile.mkdtemp(prefix="hasta-robot-"))
        self.socket = str(self.dir / "bus.sock")
        self.truth = self.dir / "truth.json"
        self.counts_path = self.dir / "counts.json"
        self.counts: dict = {}  # the robot's ticks and stale ticks, after finish()
        cmd = [sys.executable, "-m", "firmware_bridge.sim.serve", "--socket", self.socket]
        cmd += ["--seconds", "1e9", "--exit-with-parent", str(os.getpid())]
        cmd += ["--physics", spec.physics, "--truth", str(self.truth)]
        cmd += ["--counts", str(self.counts_path)]
        cmd += ["--pipeline-ticks", str(SIM_PIPELINE_TICKS)]
        cmd += ["--k-l", repr(spec.k_l0), "--d-l", repr(spec.d_l), "--E-in", repr(spec.E_in)]
        cmd += ["--ground", f"{spec.ground[0]!r},{spec.ground[1]!r}", "--seed", str(spec.seed)]
        cmd += ["--noise", repr(spec.noise_m), "--rt-priority", str(spec.robot_priority)]
        cmd += ["--plant", spec.plant]
        if spec.switch is not None:
            sw = spec.switch
            cmd += ["--switch-to", f"{sw.k_g!r},{sw.d_g!r}", "--at-hop", str(sw.hop)]
        if spec.ideal:
            cmd.append("--ideal")
        # its own session: Ctrl-C in the terminal reaches the controller, which stops safely
        # and then ends the robot
        self.proc = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
            env=child_env(),
        )
        line = self.proc.stdout.readline().strip()
        if line != "READY":
            err = self.proc.communicate(timeout=30)[1].strip().splitlines()
            self._cleanup()
            raise SessionError(
                "the simulated robot's process did not start: " + (err[-1] if err else line)
            )

    def cpu_s(self) -> float:
        """The CPU seconds the robot's process has used so far (``/proc``; NaN elsewhere)."""
        try:
            fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, ValueError, IndexError):
            return math.nan

    def finish(self):
        from firmware_bridge.sim.plant_physics import PlantTruth

        try:
            if self.proc.poll() is None:
                self.proc.terminate()
            _, err = self.proc.communicate(timeout=60)
            if self.proc.returncode not in (0, None) and err.strip():
                raise SessionError(f"the simulated robot failed: {err.strip().splitlines()[-1]}")
            if self.counts_path.is_file():
                self.counts = json.loads(self.counts_path.read_text())
            if not self.truth.is_file():
                return None
            return PlantTruth.from_json(json.loads(self.truth.read_text()))
        finally:
            self._cleanup()

    def _cleanup(self) -> None:
        import shutil

        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        shutil.rmtree(self.dir, ignore_errors=True)


def run_session(
    spec: RunSpec,
    log_path: str | os.PathLike | None,
    *,
    lut=None,
    table=None,
    say=None,
    handle_signals: bool = True,
    faults=(),
    channel: str | None = None,
) -> Session:
    """Run ``spec`` (module docstring); ``log_path`` the frame log (None: no log); ``lut`` and
    ``table`` (the apex table) if already loaded; ``say`` a callable for progress lines;
    ``faults`` (:class:`~firmware_bridge.sim.faults.FaultSpec`, simulated robot only). With
    ``spec.cpus`` the run, and every process it starts, runs on those CPUs only."""
    import dataclasses

    from firmware_bridge.clock import cpu_affinity

    with cpu_affinity(spec.cpus) as placement:
        session = _run_session(
            spec,
            log_path,
            lut=lut,
            table=table,
            say=say,
            handle_signals=handle_signals,
            faults=faults,
            channel=channel,
        )
    return dataclasses.replace(session, placement=placement)


def _run_session(
    spec: RunSpec,
    log_path: str | os.PathLike | None,
    *,
    lut,
    table,
    say,
    handle_signals: bool,
    faults,
    channel: str | None,
) -> Session:
    import asyncio
    import gc
    import resource

    from firmware_bridge.adapters import (
        EstimatorAdapter,
        ProcessEstimator,
        SelectorAdapter,
        apex_table_digest,
    )
    from firmware_bridge.backend import CanBackend
    from firmware_bridge.clock import LockstepClock, RealtimeClock, realtime_scheduling
    from firmware_bridge.controller import ControllerConfig, HoppingController

    lut = lut if lut is not None else load_lut(spec.lut_path)
    lo, hi = lut.k_l_range
    for k in (spec.k_l0, *(spec.settings if spec.select else ())):
        if not lo <= k <= hi:
            raise ValueError(
                f"stiffness {k:g} N/m is outside the compression table [{lo:g}, {hi:g}] N/m"
            )
    ctl_cfg = ControllerConfig(
        E_in=spec.E_in, k_l=spec.k_l0, tendon_lag_samples=tendon_lag_samples(spec)
    )
    lut.precompression_theta(spec.E_in, spec.k_l0)  # reachable, or a clear error now
    if faults and not (spec.backend == "sim" and spec.clock == "lockstep"):
        raise ValueError("fault injection needs the simulated robot in lockstep")
    physics = robot = child = estimator = None
    counts: dict = {}
    holder: dict = {}
    backend = None
    clock = LockstepClock() if spec.clock == "lockstep" else RealtimeClock()
    try:
        if spec.backend == "can":  # first: no bus is one line, before any work
            backend = CanBackend(spec.bus, clock=clock).open()
        if spec.select and table is None:
            table = build_apex_table(apex_spec(spec), spec.apex_table_path, say=say)
        digest = apex_table_digest(table) if spec.select else None
        man = manifest(spec, digest)
        if spec.clock == "lockstep":  # deterministic: in this thread, sample by sample
            estimator = EstimatorAdapter(estimator_config(spec), leg_update=spec.leg_update)
        else:  # real time: its own process, so that its fits never hold the control loop
            estimator = ProcessEstimator(estimator_config(spec), leg_update=spec.leg_update)
        selector = (
            SelectorAdapter.build(table, k_l0=spec.k_l0, settings=spec.settings)
            if spec.select
            else None
        )
        if selector is not None and spec.clock == "realtime":
            selector.warm()  # its first choice must not import in the middle of a run
        if spec.backend == "sim" and spec.clock == "lockstep":
            from firmware_bridge.sim.backend import SimBackend
            from firmware_bridge.sim.faults import FaultInjector
            from firmware_bridge.sim.plant_physics import PlantPhysics
            from firmware_bridge.sim.robot import RobotConfig, SimRobot

            physics = PlantPhysics(
                spec.params,
                physics=spec.physics,
                switches=() if spec.switch is None else (spec.switch,),
            )
            rkw = {"seed": spec.seed, "k_l0": spec.k_l0, "compression_noise_m": spec.noise_m}
            rcfg = RobotConfig.ideal(**rkw) if spec.ideal else RobotConfig(**rkw)
            injector = FaultInjector(tuple(faults), seed=spec.seed)

            def factory(ch):
                holder["robot"] = SimRobot(physics, ch, config=rcfg, faults=injector)
                return holder["robot"]

            backend = SimBackend(factory, clock=clock, channel=channel).open()
            robot = holder["robot"]
        elif spec.backend == "sim":
            child = _RobotProcess(spec)
            backend = CanBackend(
                BusConfig(interface="hasta_ipc", channel=child.socket), clock=clock
            ).open()
        log = (
            _LogFile(Path(log_path), realtime=not clock.lockstep) if log_path is not None else None
        )
        started = False
        ru0 = resource.getrusage(resource.RUSAGE_SELF)
        robot_cpu0 = child.cpu_s() if child is not None else math.nan
        robot_cpu = math.nan
        scheduling = "simulated time"
        w0 = time.perf_counter()
        try:
            ctl = HoppingController(
                backend,
                lut,
                ctl_cfg,
                log=log.log if log is not None else None,
                estimator=estimator,
                selector=selector,
            )
            started = True
            if not clock.lockstep:
                # what exists now collected and moved out of the collector's reach at
                # ordinary priority: the loop's own pass as it starts (collector_paused) then
                # sees only what is new; under SCHED_FIFO a full pass (~75 ms here) held a
                # simulated robot that shares the CPU (collector_paused gives it back)
                gc.collect()
                gc.freeze()
            # real time: the loop (and the clock's thread it starts) at SCHED_FIFO where
            # permitted; the processes that compute (estimator, robot) were started before
            with realtime_scheduling(0 if clock.lockstep else spec.rt_priority) as how:
                if not clock.lockstep:
                    scheduling = how
                asyncio.run(
                    ctl.run(hops=spec.hops, handle_signals=handle_signals, end_after_safe_s=0.5)
                )
        finally:
            wall = time.perf_counter() - w0
            if not clock.lockstep:  # frozen above; the loop's end gave it back, if it ran
                gc.unfreeze()
            if child is not None:
                robot_cpu = child.cpu_s() - robot_cpu0
            ru1 = resource.getrusage(resource.RUSAGE_SELF)
            cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
            if log is not None:
                log.finish(started, man)
    finally:
        if isinstance(estimator, ProcessEstimator):
            estimator.close()  # no-op after a run; ends the process after an early error
        if backend is not None:
            backend.close()
        if isinstance(clock, RealtimeClock):
            clock.close()
        if child is not None:
            physics = child.finish()
            counts = child.counts
    estimator_cpu = estimator.cpu_s if isinstance(estimator, ProcessEstimator) else math.nan
    if physics is not None and hasattr(physics, "finish_hops"):
        physics.finish_hops()
    return Session(
        spec,
        ctl,
        estimator,
        selector,
        physics,
        robot,
        None if log is None else log.path,
        man,
        wall,
        cpu,
        robot_cpu,
        estimator_cpu,
        scheduling,
        counts.get("ticks", 0),
        counts.get("stale_ticks", 0),
        counts.get("late_ticks", 0),
        counts.get("max_tick_lateness_s", math.nan),
        robot_leg_updates=counts.get("leg_updates", 0),
        robot_leg_forecast_hits=counts.get("leg_forecast_hits", 0),
        estimator_backlog_peak_bytes=getattr(estimator, "backlog_peak_bytes", 0),
        log_backlog_peak_bytes=0 if log is None else getattr(log.log, "backlog_peak_bytes", 0),
    )


# ------------------------------------------------------------------------------ tables
def hop_table(session: Session):
    """The per-hop table: the controller's hops (docs/firmware-bridge.md) with, on the
    simulated robot, the plant's truth: ``apex_m`` (docs/model.md's robot or paper apex of the
    hop), ``k_g_true``, ``d_g_true`` (the ground under the hop's touchdown), ``k_l_true`` (the
    leg then) and the plant's exact touchdown time ``t_touchdown_true_s`` (robot time; the
    touch sample comes up to one tick later). A controller hop is matched to the plant's
    touchdown within the tick before its touch sample (real time: within the ten ticks before:
    a tick's sample reports the newest state the robot's plant has published, a few ticks old
    at a touchdown, whose new phase takes the plant a millisecond or more)."""
    import numpy as np
    import pandas as pd

    df = session.controller.hops_frame()
    n = len(df)
    apex = np.full(n, np.nan)
    kg = np.full(n, np.nan)
    dg = np.full(n, np.nan)
    ttd = np.full(n, np.nan)
    kl = np.full(n, np.nan)
    phys = session.physics
    if phys is not None and n:
        tick = phys.tick_s
        window = tick if session.spec.clock == "lockstep" else 10 * tick
        tds = phys.touchdowns  # (t, k_g, d_g, k_l) of touchdown 1, 2, ...
        t_td = np.array([td[0] for td in tds])
        apexes = {h.hop: h.apex_m for h in phys.hops}
        for i, t_sample in enumerate(df["t_pico_s"].to_numpy(dtype=float)):
            if not len(t_td):
                break
            j = int(np.argmin(np.abs(t_td - (t_sample - 0.5 * window))))
            if t_sample - window - 1e-9 <= t_td[j] <= t_sample + 1e-9:
                ttd[i], kg[i], dg[i], kl[i] = tds[j]
                apex[i] = apexes.get(j + 1, np.nan)  # plant hop j + 1 starts at touchdown j + 1
    df["apex_m"] = apex
    df["k_g_true"] = kg
    df["d_g_true"] = dg
    df["t_touchdown_true_s"] = ttd
    df["k_l_true"] = kl
    first = [c for c in HOP_COLUMNS if c in df.columns]
    return pd.DataFrame(df[first + [c for c in df.columns if c not in first]])


def estimates_frame(session: Session):
    """Every stance summary of the run, in order, with the selector's decision (``k_l_chosen``,
    ``changed``, ``reason``) where one was made."""
    import pandas as pd

    rows = [dict(r) for r in session.controller.estimates]
    decisions = list(session.selector.decisions) if session.selector is not None else []
    _attach_decisions(rows, decisions)
    return pd.DataFrame(rows, columns=_estimate_columns(rows))


ESTIMATE_COLUMNS = (
    "hop",
    "t_s",
    "t_touch_s",
    "status",
    "k_g",
    "d_g",
    "k_g_sd",
    "d_g_sd",
    "log_k_g",
    "log_d_g",
    "var_log_k_g",
    "cov_log_k_g_d_g",
    "var_log_d_g",
    "nis",
    "change",
    "iterations",
    "samples",
    "residual_rms_m",
    "k_l_model",
    "k_l_chosen",
    "changed",
    "reason",
    "t_applied_s",
)


def _estimate_columns(rows) -> list:
    extra = [k for r in rows for k in r if k not in ESTIMATE_COLUMNS]
    return list(ESTIMATE_COLUMNS) + list(dict.fromkeys(extra))


def _attach_decisions(rows: list[dict], decisions: list) -> None:
    """Decisions are made for the ``ok`` summaries, one each, in order."""
    it = iter(decisions)
    for r in rows:
        r.setdefault("changed", math.nan)
        r.setdefault("reason", "")
        if r["status"] == "ok" and decisions:
            d = next(it, None)
            if d is not None:
                r["changed"] = int(bool(d.changed))
                r["reason"] = d.reason


def write_outputs(session: Session, out_dir: Path) -> list[str]:
    """The run's folder: ``hops.csv``, ``estimates.csv``, ``samples.csv``, ``timing.csv``,
    ``events.csv``, ``summary.json``, ``run.json`` (the manifest) and ``run.png``."""
    from hasta_ctrl.atomic import atomic_path

    ctl = session.controller
    out = Path(out_dir)
    ctl.write_tables(out)
    hops = hop_table(session)
    with atomic_path(out / "hops.csv") as tmp:
        hops.to_csv(tmp, index=False)
    est = estimates_frame(session)
    with atomic_path(out / "estimates.csv") as tmp:
        est.to_csv(tmp, index=False)
    summary = ctl.summary()
    summary.update(run_summary(session, hops))
    with atomic_path(out / "summary.json") as tmp:
        tmp.write_text(json.dumps(summary, indent=1, default=float) + "\n")
    with atomic_path(out / "run.json") as tmp:
        tmp.write_text(json.dumps(session.manifest, indent=1) + "\n")
    figure(hops, est, session.spec, out / "run.png")
    return [
        "hops.csv",
        "estimates.csv",
        "samples.csv",
        "timing.csv",
        "events.csv",
        "summary.json",
        "run.json",
        "run.png",
    ]


def run_summary(session: Session, hops) -> dict:
    """The run's headline numbers (also printed by ``hasta run``)."""
    ctl = session.controller
    changes = [e for e in ctl.events if e["kind"] == "stiffness"]
    return {
        "backend": session.spec.backend,
        "physics": session.spec.physics if session.spec.backend == "sim" else None,
        "wall_s": session.wall_s,
        "cpu_s": session.cpu_s,
        "robot_cpu_s": session.robot_cpu_s,
        "estimator_cpu_s": session.estimator_cpu_s,
        "scheduling": session.scheduling,
        "robot_ticks": session.robot_ticks,
        "robot_stale_ticks": session.robot_stale_ticks,
        "robot_late_ticks": session.robot_late_ticks,
        "robot_max_tick_lateness_s": session.robot_max_tick_lateness_s,
        "placement": session.placement,
        "robot_leg_updates": session.robot_leg_updates,
        "robot_leg_forecast_hits": session.robot_leg_forecast_hits,
        "estimator_backlog_peak_bytes": session.estimator_backlog_peak_bytes,
        "log_backlog_peak_bytes": session.log_backlog_peak_bytes,
        "t_end_s": ctl.clock.now() if ctl.clock.lockstep else math.nan,
        "stiffness_changes": [{"t_s": e["t_s"], "detail": e["detail"]} for e in changes],
        "stances": len(ctl.estimates),
        "stances_ok": sum(1 for r in ctl.estimates if r["status"] == "ok"),
        "stop": ctl.stop_reason,
        "trip_timing": None if (tt := session_trip_timing(session)) is None else tt.to_json(),
        "log": None if session.log_path is None else str(session.log_path),
    }


def session_trip_timing(session: Session):
    """:func:`firmware_bridge.trip_timing.trip_timing` of the run (the simulated robot's worst
    lateness beside it); None where it says nothing."""
    from firmware_bridge.trip_timing import trip_timing

    sim = session.spec.backend == "sim"
    behind = session.robot_max_tick_lateness_s if sim else math.nan
    return trip_timing(session.controller, simulated=sim, robot_behind_s=behind)


def figure(hops, est, spec: RunSpec, path: Path) -> None:
    """``run.png``: apex, the ground estimates (95 % bands) against the truth, and the leg
    stiffness (commanded, reported, chosen) per hop; the ground switch marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from hasta_ctrl.atomic import atomic_path

    fig, axes = plt.subplots(4, 1, figsize=(8, 9), sharex=True, constrained_layout=True)
    h = hops["hop"].to_numpy(dtype=float)

    def col(name):
        return hops[name].to_numpy(dtype=float)

    ax = axes[0]
    ax.plot(h, col("apex_m") * 1e3, "o-", ms=3, label="apex (simulated truth)")
    ax.set_ylabel("apex [mm]")
    for ax, name, unit in ((axes[1], "k_g", "N/m"), (axes[2], "d_g", "N s/m")):
        v, sd = col(f"{name}_est"), col(f"{name}_sd")
        ok = np.isfinite(v)
        ax.fill_between(h[ok], (v - 1.96 * sd)[ok], (v + 1.96 * sd)[ok], alpha=0.3, label="95 %")
        ax.plot(h[ok], v[ok], "o-", ms=3, label="estimate (after the hop's stance)")
        if np.isfinite(col(f"{name}_true")).any():
            ax.step(h, col(f"{name}_true"), where="mid", color="k", lw=1, label="true")
        ax.set_ylabel(f"{name} [{unit}]")
        ax.legend(loc="best", fontsize="small")
    ax = axes[3]
    ax.step(h, col("k_l_cmd"), where="mid", label="commanded (at touchdown)")
    ax.plot(h, col("k_l_actual"), ".-", label="reported by the Arduino (at touchdown)")
    ch = col("k_l_chosen")
    ok = np.isfinite(ch)
    ax.plot(h[ok], ch[ok], "x", label="selector's choice (after the stance)")
    ax.set_ylabel("k_l [N/m]")
    ax.set_xlabel("hop")
    if not np.isfinite(col("k_g_est")).any():
        axes[1].text(
            0.5,
            0.5,
            "no estimate: every stance skipped by the estimator (estimates.csv says why)",
            transform=axes[1].transAxes,
            ha="center",
            fontsize="small",
        )
    ax.legend(loc="best", fontsize="small")
    if spec.switch is not None:
        for ax in axes:
            ax.axvline(spec.switch.hop - 0.5, color="r", lw=0.8, ls="--")
    where = (
        f"simulated robot ({spec.physics} physics, {spec.clock})"
        if spec.backend == "sim"
        else "robot bus"
    )
    axes[0].set_title(
        f"hasta run: {where}\nE_in = {spec.E_in:g} J, d_l = {spec.d_l:g} N s/m"
        + ("" if spec.switch is None else f"; dashed: ground switch at hop {spec.switch.hop}"),
        fontsize="medium",
    )
    axes[0].legend(loc="best", fontsize="small")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
