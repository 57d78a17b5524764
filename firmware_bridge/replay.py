"""Replay a run's log offline: decode the frames and rerun the estimator and the selector on the
samples the controller saw, reproducing its estimates and choices exactly (``hasta replay``).

The log holds every frame the controller drained, in order. The run starts at its start marker
(the first ``PI_HEARTBEAT`` with ``boot = 1``, :meth:`HoppingController.run`): frames before it
were stale and not acted on. From there every valid ``PICO_SAMPLE`` becomes the same
:class:`~firmware_bridge.hooks.SensorSample` the controller built (:func:`canlog.sample_from`,
``k_l`` from the last valid ``ARDUINO_STATUS`` before it after the marker), and goes, in order,
to a fresh :class:`~firmware_bridge.adapters.EstimatorAdapter` with the run's settings; every
usable summary to a fresh :class:`~firmware_bridge.adapters.SelectorAdapter` on the same apex
table. A real-time run's reported tendon switches (``PI_TENDON``) go to the estimator in their
place, timed from the frames around them as the controller timed them
(:class:`~firmware_bridge.canlog.TendonTracker`). The run's settings come from its manifest,
``<log>.json`` beside the log (written by ``hasta run``); the apex table is loaded from the
file the run used, or built again from its description, and must have the run's SHA-256.

Both are deterministic, so the replayed estimates and choices are the online ones, bit for bit
(tested). The log's own record of the choices, the ``ARDUINO_SETPOINT`` frames, is compared
with the replayed changes as a check (changes chosen while the safe state held the bellows were
not sent).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

__all__ = ["ReplayError", "ReplayResult", "read_manifest", "replay_log"]


class ReplayError(ValueError):
    """A log or manifest that cannot be replayed."""


@dataclass
class ReplayResult:
    """The replayed ``estimates`` (a DataFrame, the columns of the run's ``estimates.csv``
    but ``hop`` and ``t_applied_s``), the number of samples given to the estimator, the
    frames before the start marker, the stiffness changes chosen and the setpoint changes
    the log holds."""

    estimates: object
    samples: int
    stale_frames: int
    changes_chosen: list
    setpoints_sent: list
    manifest: dict

    @property
    def setpoints_agree(self) -> bool:
        """The setpoints sent are the changes chosen (a prefix of them: once the safe state
        holds the bellows, chosen changes are not sent)."""
        sent = self.setpoints_sent
        return sent == self.changes_chosen[: len(sent)]


def read_manifest(log_path: str | Path) -> dict:
    from firmware_bridge.session import MANIFEST_SCHEMA, manifest_path

    path = manifest_path(log_path)
    if not path.is_file():
        raise ReplayError(
            f"{log_path}: no run manifest {path.name} beside it (hasta run writes one with "
            "every log)"
        )
    try:
        man = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ReplayError(f"{path}: cannot read the run manifest ({exc})") from None
    if not isinstance(man, dict) or man.get("schema") != MANIFEST_SCHEMA:
        raise ReplayError(f"{path}: not a {MANIFEST_SCHEMA} manifest")
    return man


def _table(man: dict, say=None):
    from firmware_bridge.adapters import apex_table_digest
    from firmware_bridge.session import build_apex_table

    spec = man.get("apex_table")
    if spec is None:
        return None
    path = spec.get("path")
    table = None
    if path and Path(path).exists():
        try:
            table = build_apex_table(spec, path)
        except ValueError:
            table = None
        if table is not None and apex_table_digest(table) != spec["sha256"]:
            table = None
    if table is None:
        table = build_apex_table(spec, None, say=say)
    if apex_table_digest(table) != spec["sha256"]:
        raise ReplayError(
            "the apex table built again differs from the run's (the simulator changed since "
            "the run?): its SHA-256 does not match the manifest"
        )
    return table


def replay_log(log_path: str | Path, *, manifest: dict | None = None, table=None, say=None):
    """Replay ``log_path`` (module docstring); ``manifest`` and ``table`` if already at hand."""
    import can
    import pandas as pd

    from firmware_bridge.adapters import EstimatorAdapter, SelectorAdapter
    from firmware_bridge.canlog import LOG_SUFFIXES, TendonTracker, classify, sample_from
    from firmware_bridge.controller import is_start_marker
    from firmware_bridge.protocol import Protocol, ProtocolError
    from firmware_bridge.session import _attach_decisions, _estimate_columns
    from hasta_ctrl.estimator import EstimatorConfig

    log_path = Path(log_path)
    if not log_path.is_file():
        raise ReplayError(f"{log_path}: no such log file")
    if log_path.suffix.lower() not in LOG_SUFFIXES:
        raise ReplayError(f"{log_path}: not a {', '.join(LOG_SUFFIXES)} log")
    man = manifest if manifest is not None else read_manifest(log_path)
    try:
        est_cfg = EstimatorConfig(**man["estimator"])
        leg_update = man["leg_update"]
        sel_cfg = man["selector"]
        k_l0 = float(man["k_l0"])
        if sel_cfg is not None:
            cfg = dict(sel_cfg)
            cfg["settings"] = tuple(cfg["settings"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ReplayError(f"{log_path}: the run manifest is incomplete ({exc})") from None
    if sel_cfg is not None and table is None:
        table = _table(man, say)
    estimator = EstimatorAdapter(est_cfg, leg_update=leg_update)
    selector = None
    if sel_cfg is not None:
        selector = SelectorAdapter.build(table, k_l0=k_l0, **cfg)
    proto = Protocol()
    try:
        messages = list(can.LogReader(str(log_path)))
    except Exception as exc:  # python-can raises format-specific errors
        raise ReplayError(f"{log_path}: cannot read as a CAN log ({exc})") from None
    start = next((i for i, m in enumerate(messages) if is_start_marker(m, proto)), None)
    if start is None:
        raise ReplayError(f"{log_path}: no start marker (a PI_HEARTBEAT with boot = 1)")
    rows, k_l, n_samples = [], math.nan, 0
    setpoints, last_sp = [], None
    # the controller's own account of its reported tendon switches
    tendon = TendonTracker(lag=int(man.get("tendon_lag_samples", 1)))
    any_moteus = tuple(range(1, 128))
    for msg in messages[start + 1 :]:
        kind = classify(msg, any_moteus)
        if kind in ("moteus_command", "moteus_reply"):
            switch = tendon.moteus(kind)
            if switch is not None:
                estimator.tendon(switch)
            continue
        if kind != "robot":
            continue
        try:
            dec = proto.decode(msg)
        except ProtocolError:
            continue
        if dec.name == "ARDUINO_STATUS":
            k_l = float(dec["k_l_actual"])
        elif dec.name == "ARDUINO_SETPOINT":
            if not dec["hold"]:
                k = float(dec["k_l_setpoint"])
                if last_sp is not None and k != last_sp:
                    setpoints.append(k)
                last_sp = k
        elif dec.name == "PI_TENDON":
            tendon.tendon(dec["retract"])
        elif dec.name == "PICO_SAMPLE":
            tendon.pico(dec["counter"])
            sample = sample_from(dec, k_l)
            n_samples += 1
            est = estimator.update(sample)
            if est is None:
                continue
            k_new = math.nan
            if selector is not None and est.status == "ok":
                k_new = selector.choose(est, k_l_current=math.nan)
            rows.append(est.row(k_new))
    decisions = selector.decisions if selector is not None else []
    _attach_decisions(rows, decisions)
    cols = [c for c in _estimate_columns(rows) if c not in ("hop", "t_applied_s")]
    frame = pd.DataFrame(rows, columns=cols)
    changes, cur = [], k_l0
    for d in decisions:
        if d.k_l != cur:
            changes.append(float(d.k_l))
            cur = d.k_l
    return ReplayResult(frame, n_samples, start, changes, setpoints, man)
