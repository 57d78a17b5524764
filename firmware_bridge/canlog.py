"""Logs of the robot bus: every frame through ``can.Logger`` (BLF or ASC), and a decoder.

:class:`FrameLog` writes each frame the controller drains (its own, the nodes', the moteus
traffic, error frames) the moment it drains it, so the log holds every frame up to a stop;
closing it finishes the file (BLF writes its header and last container on close).

:func:`decode_log` reads such a log back with ``can.LogReader`` and decodes it with the robot's
DBC and the moteus library into tables; :func:`decode_log_to_folder` writes them as CSV
(``hasta decode-log``). ``samples`` is the sensor log (the columns ``hasta estimate`` reads:
``t`` on the Pico's clock, ``touch``, ``leg_compression_m``, then the other columns), built from
the frames by the same code the controller uses (:func:`sample_from`), so the samples of a log
are the samples the controller saw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from firmware_bridge.hooks import SensorSample
from firmware_bridge.protocol import Protocol, ProtocolError, is_robot_node_id

__all__ = [
    "DecodedLog",
    "FrameLog",
    "ProcessFrameLog",
    "LOG_SUFFIXES",
    "classify",
    "decode_log",
    "decode_log_to_folder",
    "sample_from",
    "TendonSwitch",
    "TendonTracker",
]

#: Formats that keep CAN-FD frames intact (python-can's CSV writer drops the FD flags).
LOG_SUFFIXES = (".blf", ".asc", ".log")


class LogError(ValueError):
    """A log path or file that cannot be used."""


def check_log_path(path: str | Path) -> Path:
    path = Path(path)
    if path.suffix.lower() not in LOG_SUFFIXES:
        raise LogError(
            f"{path}: the log must be {', '.join(LOG_SUFFIXES)} (formats that keep CAN-FD)"
        )
    if not path.parent.exists():
        raise LogError(f"{path}: the folder {path.parent} does not exist")
    return path


class FrameLog:
    """Every frame to ``path`` through ``can.Logger`` (the format from the suffix)."""

    def __init__(self, path: str | Path):
        import can

        self.path = check_log_path(path)
        try:
            self._writer = can.Logger(str(self.path))
        except OSError as exc:
            raise LogError(f"{self.path}: cannot write ({exc.strerror or exc})") from None
        self.frames = 0
        self.closed = False

    def write(self, msg) -> None:
        self._writer.on_message_received(msg)
        self.frames += 1

    def close(self) -> None:
        if not self.closed:
            self._writer.stop()
            self.closed = True


#: What a frame carries to the log writer's process, in this order (``can.Message``'s fields).
_FRAME_FIELDS = (
    "timestamp",
    "arbitration_id",
    "is_extended_id",
    "is_remote_frame",
    "is_error_frame",
    "channel",
    "dlc",
    "data",
    "is_fd",
    "is_rx",
    "bitrate_switch",
    "error_state_indicator",
)


def _frame_record(msg) -> tuple:
    """A frame as a tuple of plain values (pickled several times faster than the message)."""
    return (
        msg.timestamp,
        msg.arbitration_id,
        msg.is_extended_id,
        msg.is_remote_frame,
        msg.is_error_frame,
        msg.channel,
        msg.dlc,
        bytes(msg.data),
        msg.is_fd,
        msg.is_rx,
        msg.bitrate_switch,
        msg.error_state_indicator,
    )


def _frame_from_record(record: tuple):
    import can

    # _FRAME_FIELDS is the order of can.Message's parameters (tests/test_bridge_processes.py)
    return can.Message(*record, check=False)


class _FrameLogHost(FrameLog):
    """:class:`FrameLog` in a worker: frames come in batches of :func:`_frame_record`."""

    def write_many(self, records) -> None:
        for r in records:
            self.write(_frame_from_record(r))


class ProcessFrameLog:
    """A :class:`FrameLog` written by a process of its own (real time): the loop hands the
    frames over in batches (every 32 frames, or 10 ms after the oldest one waiting) and never
    waits for the file (a BLF container's compression and write, or the page cache writing
    back, had held a 1 kHz loop for up to 20 ms). The frames and their order are the same; a
    file that cannot be written raises :class:`LogError` at the next batch or at
    :meth:`close`, which writes what is left and ends the file."""

    BATCH = 32
    MAX_WAIT_S = 0.010

    def __init__(self, path: str | Path):
        import time

        from firmware_bridge.worker import WorkerError, WorkerProcess

        self.path = check_log_path(path)
        self._clock = time.monotonic
        self._buf: list = []
        self._t_first = 0.0
        self.frames = 0
        self.closed = False
        try:
            self._worker = WorkerProcess(_FrameLogHost, self.path)
        except WorkerError as exc:
            raise LogError(f"{self.path}: cannot write ({exc})") from None

    @property
    def backlog_peak_bytes(self) -> int:
        """The most of the frames that ever waited for the writer's process to take them
        [bytes] (:class:`~firmware_bridge.worker.WorkerProcess`: 0 when it always kept up)."""
        return self._worker.backlog_peak_bytes

    def write(self, msg) -> None:
        if not self._buf:
            self._t_first = self._clock()
        self._buf.append(msg)
        self.frames += 1
        if len(self._buf) >= self.BATCH or self._clock() - self._t_first >= self.MAX_WAIT_S:
            self._flush()

    def _flush(self) -> None:
        from firmware_bridge.worker import WorkerError

        batch, self._buf = self._buf, []
        try:
            if batch:
                self._worker.call("write_many", [_frame_record(m) for m in batch])
            self._worker.results()  # a failed write is raised here
        except WorkerError as exc:
            raise LogError(f"{self.path}: cannot write ({exc})") from None

    def close(self) -> None:
        from firmware_bridge.worker import WorkerError

        if self.closed:
            return
        self.closed = True
        try:
            self._flush()
        finally:
            try:
                self._worker.close("close")
            except WorkerError as exc:
                raise LogError(f"{self.path}: cannot write ({exc})") from None


def sample_from(decoded, k_l: float = math.nan) -> SensorSample:
    """The :class:`SensorSample` of a decoded ``PICO_SAMPLE`` (``t = counter / 1000``)."""
    s = decoded.signals
    counter = int(s["counter"])
    return SensorSample(
        t=counter / 1000.0,
        counter=counter,
        touch=int(s["touch"]),
        leg_compression_m=float(s["leg_compression"]),
        touch_v=float(s["touch_v"]),
        pressure_1_kpa=float(s["pressure_1"]),
        pressure_2_kpa=float(s["pressure_2"]),
        pressure_3_kpa=float(s["pressure_3"]),
        k_l=k_l,
    )


@dataclass(frozen=True)
class TendonSwitch:
    """For the estimator: the tendon's ``kind`` switch (``"release"`` or ``"retract"``) took
    effect at ``t`` [s, the Pico's clock]."""

    kind: str
    t: float


class TendonTracker:
    """When the tendon switches the controller reports (``PI_TENDON``, real time) took effect,
    from the bus's frames in bus order (the controller's, or a log's: the same answer): after a
    ``PI_TENDON`` frame, its moteus command (the next command on the bus) and that command's
    reply (the next reply); the switch took effect ``lag`` Pico samples after the last one on
    the bus before the reply. With ``lag = 1`` (the next sample) that is exact for a robot that
    takes a command between two samples and acts from the next (the simulated robot with
    ``RobotConfig.pipeline_ticks = 1``; its ``pipeline_ticks`` in general); a real moteus acts
    on receipt, up to one sample period earlier. Feed every frame with :meth:`pico`,
    :meth:`tendon` or :meth:`moteus`."""

    def __init__(self, lag: int = 1):
        self.lag = int(lag)
        self._counter: int | None = None  # the last Pico sample on the bus
        self._kind: str | None = None  # the switch waiting for its command's reply
        self._sent = False

    def pico(self, counter: int) -> None:
        self._counter = int(counter)

    def tendon(self, retract: int) -> None:
        """A ``PI_TENDON`` frame (its ``retract`` signal: 0 release, 1 retract)."""
        self._kind, self._sent = ("release", "retract")[int(retract)], False

    def moteus(self, kind: str) -> TendonSwitch | None:
        """A moteus frame (``classify``'s ``moteus_command`` or ``moteus_reply``); the switch
        it completes, if any."""
        if self._kind is None:
            return None
        if kind == "moteus_command":
            self._sent = True
        elif kind == "moteus_reply" and self._sent:
            done, self._kind = self._kind, None
            if self._counter is not None:
                return TendonSwitch(done, (self._counter + self.lag) / 1000.0)
        return None


def classify(msg, moteus_ids=(1,), source_id: int = 0) -> str:
    """``error``, ``robot`` (the DBC's id band), ``moteus_command`` (to a controller in
    ``moteus_ids``), ``moteus_reply`` (from one, to ``source_id``) or ``unknown``."""
    if msg.is_error_frame:
        return "error"
    aid = msg.arbitration_id
    if is_robot_node_id(aid, msg.is_extended_id):
        return "robot"
    dest, src = aid & 0x7F, (aid >> 8) & 0x7F
    if msg.is_fd and src in moteus_ids and dest == source_id and not aid & 0x8000:
        return "moteus_reply"
    if msg.is_fd and (dest in moteus_ids or dest == 0x7F) and src == source_id:
        return "moteus_command"
    return "unknown"


@dataclass
class DecodedLog:
    """The tables of a decoded log (pandas DataFrames)."""

    frames: object
    samples: object
    arduino: object
    setpoints: object
    power: object
    heartbeat: object
    motor: object

    def summary(self) -> str:
        f = self.frames
        n_bad = int((f["error"] != "").sum()) if len(f) else 0
        span = (f["t"].iloc[-1] - f["t"].iloc[0]) if len(f) > 1 else 0.0
        return (
            f"{len(f)} frames over {span:.3f} s: {len(self.samples)} Pico samples, "
            f"{len(self.arduino)} Arduino status, {len(self.setpoints)} setpoints, "
            f"{len(self.power)} power, {len(self.heartbeat)} heartbeats, "
            f"{len(self.motor)} moteus frames; {n_bad} frame(s) that do not decode"
        )


def decode_log(
    path: str | Path, *, protocol: Protocol | None = None, moteus_ids=(1,), source_id: int = 0
) -> DecodedLog:
    """Decode a BLF/ASC log of the robot bus (see the module docstring)."""
    import can
    import pandas as pd
    from moteus.protocol import Register, parse_registers

    path = Path(path)
    if not path.is_file():
        raise LogError(f"{path}: no such log file")
    if path.suffix.lower() not in LOG_SUFFIXES:
        raise LogError(f"{path}: not a .blf, .asc or .log file")
    proto = protocol or Protocol()
    frames, samples, arduino, setpoints, power, heartbeat, motor = ([] for _ in range(7))
    k_l = math.nan
    try:
        reader = can.LogReader(str(path))
        messages = list(reader)
    except Exception as exc:  # python-can raises format-specific errors
        raise LogError(f"{path}: cannot read as a CAN log ({exc})") from None
    for i, msg in enumerate(messages):
        kind = classify(msg, moteus_ids, source_id)
        row = {
            "i": i,
            "t": float(msg.timestamp),
            "id": f"0x{msg.arbitration_id:X}",
            "extended": bool(msg.is_extended_id),
            "fd": bool(msg.is_fd),
            "dlc": len(msg.data),
            "kind": kind,
            "name": "",
            "error": "",
            "data": bytes(msg.data).hex(),
        }
        if kind == "robot":
            try:
                dec = proto.decode(msg)
            except ProtocolError as exc:
                row["error"] = str(exc)
            else:
                row["name"] = dec.name
                base = {"i": i, "t_rx": float(msg.timestamp)}
                if dec.name == "PICO_SAMPLE":
                    samples.append(
                        {**vars(sample_from(dec, k_l)), **base, "boot": int(dec["boot"])}
                    )
                elif dec.name == "ARDUINO_STATUS":
                    k_l = float(dec["k_l_actual"])
                    arduino.append({**base, **dec.signals})
                elif dec.name == "ARDUINO_SETPOINT":
                    setpoints.append({**base, **dec.signals})
                elif dec.name == "ESP32_POWER":
                    power.append({**base, **dec.signals})
                elif dec.name == "PI_HEARTBEAT":
                    heartbeat.append({**base, **dec.signals})
        elif kind in ("moteus_command", "moteus_reply"):
            try:
                regs = parse_registers(bytes(msg.data))
            except Exception as exc:
                row["error"] = f"moteus frame does not parse ({exc})"
            else:
                m = {
                    "i": i,
                    "t_rx": float(msg.timestamp),
                    "kind": kind,
                    "moteus_id": (msg.arbitration_id & 0x7F)
                    if kind == "moteus_command"
                    else (msg.arbitration_id >> 8) & 0x7F,
                    "reply_required": bool(msg.arbitration_id & 0x8000),
                }
                values = regs.command if kind == "moteus_command" else regs.response
                for reg, value in values.items():
                    try:
                        name = Register(reg).name.lower()
                    except ValueError:
                        name = f"reg_0x{reg:03x}"
                    m[name] = value
                if regs.errors:
                    m["errors"] = ";".join(f"0x{r:03x}:{c}" for r, c in regs.errors)
                motor.append(m)
                row["name"] = kind
        elif kind == "unknown":
            row["error"] = "unknown frame id"
        elif kind == "error":
            row["error"] = f"error frame 0x{msg.arbitration_id:X}"
        frames.append(row)

    def table(rows, first=()):
        df = pd.DataFrame(rows)
        if len(df) and first:
            df = df[
                [c for c in first if c in df.columns] + [c for c in df.columns if c not in first]
            ]
        return df

    return DecodedLog(
        frames=table(frames),
        samples=table(
            samples,
            (
                "t",
                "touch",
                "leg_compression_m",
                "counter",
                "touch_v",
                "pressure_1_kpa",
                "pressure_2_kpa",
                "pressure_3_kpa",
                "k_l",
            ),
        ),
        arduino=table(arduino),
        setpoints=table(setpoints),
        power=table(power),
        heartbeat=table(heartbeat),
        motor=table(motor),
    )


def decode_log_to_folder(log: str | Path, out: str | Path, **kwargs) -> str:
    """Decode ``log`` and write its tables as CSV into ``out`` (created if missing; each file
    written atomically); returns a one-paragraph summary."""
    from hasta_ctrl.atomic import atomic_path

    decoded = decode_log(log, **kwargs)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise LogError(f"{out}: exists and is not a folder")
    try:
        out.mkdir(parents=False, exist_ok=True)
    except FileNotFoundError:
        raise LogError(f"{out}: the parent folder does not exist") from None
    names = {
        "frames": decoded.frames,
        "samples": decoded.samples,
        "arduino": decoded.arduino,
        "setpoints": decoded.setpoints,
        "power": decoded.power,
        "heartbeat": decoded.heartbeat,
        "motor": decoded.motor,
    }
    for name, df in names.items():
        with atomic_path(out / f"{name}.csv") as tmp:
            df.to_csv(tmp, index=False)
    return decoded.summary() + f"\nwrote {', '.join(n + '.csv' for n in names)} into {out}"
