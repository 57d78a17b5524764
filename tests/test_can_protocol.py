"""The robot's DBC protocol: strict round trips, the end-to-end check, and the generated C code."""

from __future__ import annotations

import shutil
import subprocess
import sys

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_bridge.protocol import (
    DBC_PATH,
    MalformedFrame,
    Protocol,
    ProtocolError,
    UnknownFrame,
    crc8_sae_j1850,
    e2e_crc,
)

PROTO = Protocol()


def _signal_values(name: str):
    """A hypothesis strategy for every signal of ``name`` (but ``crc``) on its DBC grid."""
    msg = PROTO.message(name)
    fields = {}
    for s in msg.signals:
        if s.name == "crc":
            continue
        lo = round((s.minimum - s.offset) / s.scale)
        hi = round((s.maximum - s.offset) / s.scale)
        fields[s.name] = st.integers(lo, hi).map(lambda r, s=s: r * s.scale + s.offset)
    return st.fixed_dictionaries(fields)


def _example(name: str) -> dict:
    msg = PROTO.message(name)
    return {s.name: s.minimum for s in msg.signals if s.name != "crc"}


def test_crc_check_value():
    # The catalogue check value of CRC-8/SAE-J1850.
    assert crc8_sae_j1850(b"123456789") == 0x4B


def test_messages_are_what_the_docs_say():
    by_name = {m.name: m for m in PROTO.db.messages}
    assert set(by_name) == {
        "PI_HEARTBEAT",
        "PI_TENDON",
        "PICO_SAMPLE",
        "ARDUINO_SETPOINT",
        "ARDUINO_STATUS",
        "ESP32_POWER",
    }
    assert by_name["PICO_SAMPLE"].is_fd and by_name["PICO_SAMPLE"].length == 16
    assert PROTO.cycle_time_s("PICO_SAMPLE") == pytest.approx(0.001)
    for name in ("PI_HEARTBEAT", "PI_TENDON", "ARDUINO_SETPOINT", "ARDUINO_STATUS", "ESP32_POWER"):
        assert not by_name[name].is_fd and by_name[name].length == 8
    for m in PROTO.db.messages:
        assert not m.is_extended_frame and 0x20 <= m.frame_id <= 0x7F
        assert m.signals[0].name == "crc" and m.signals[0].start == 0 and m.signals[0].length == 8


@pytest.mark.parametrize("name", [m.name for m in PROTO.db.messages])
@settings(max_examples=30, derandomize=True, deadline=None)
@given(data=st.data())
def test_round_trip_every_message(name, data):
    values = data.draw(_signal_values(name))
    msg = PROTO.encode(name, values)
    assert msg.is_fd == PROTO.message(name).is_fd
    assert msg.bitrate_switch == (name == "PICO_SAMPLE")
    assert msg.data[0] == e2e_crc(msg.arbitration_id, msg.data)
    dec = PROTO.decode(msg)
    assert dec.name == name
    for key, v in values.items():
        scale = PROTO.message(name).get_signal_by_name(key).scale
        assert dec[key] == pytest.approx(v, abs=abs(scale) * 1e-6)


def test_encode_refuses_out_of_range_and_missing_signals():
    values = _example("PICO_SAMPLE")
    values["leg_compression"] = 0.25  # DBC range [-0.05, 0.2] m
    with pytest.raises(ProtocolError, match="PICO_SAMPLE"):
        PROTO.encode("PICO_SAMPLE", values)
    values = _example("ARDUINO_SETPOINT")
    del values["k_l_setpoint"]
    with pytest.raises(ProtocolError):
        PROTO.encode("ARDUINO_SETPOINT", values)
    with pytest.raises(ProtocolError, match="computed"):
        PROTO.encode("ESP32_POWER", {**_example("ESP32_POWER"), "crc": 3})
    with pytest.raises(ProtocolError, match="no message"):
        PROTO.encode("NOPE", {})


def test_every_single_bit_flip_is_caught():
    msg = PROTO.encode("PICO_SAMPLE", {**_example("PICO_SAMPLE"), "counter": 123456})
    for bit in range(len(msg.data) * 8):
        data = bytearray(msg.data)
        data[bit // 8] ^= 1 << (bit % 8)
        bad = can.Message(
            arbitration_id=msg.arbitration_id,
            is_extended_id=False,
            is_fd=True,
            bitrate_switch=True,
            data=bytes(data),
        )
        with pytest.raises(MalformedFrame, match="CRC"):
            PROTO.decode(bad)


def _with_valid_crc(frame_id: int, data: bytearray) -> bytes:
    data[0] = e2e_crc(frame_id, data)
    return bytes(data)


def test_out_of_range_with_a_valid_crc_is_refused():
    # Raw leg_compression 0x7FFF = 0.32767 m (> 0.2 m): representable, but outside the DBC range.
    msg = PROTO.encode("PICO_SAMPLE", _example("PICO_SAMPLE"))
    data = bytearray(msg.data)
    data[13:15] = (0x7FFF).to_bytes(2, "little")
    bad = can.Message(
        arbitration_id=0x30,
        is_fd=True,
        bitrate_switch=True,
        data=_with_valid_crc(0x30, data),
        is_extended_id=False,
    )
    with pytest.raises(MalformedFrame, match="leg_compression"):
        PROTO.decode(bad)
    # The 4-bit alive counter's value 15 is reserved.
    msg = PROTO.encode("ARDUINO_STATUS", _example("ARDUINO_STATUS"))
    data = bytearray(msg.data)
    data[1] |= 0x0F
    bad = can.Message(arbitration_id=0x41, is_extended_id=False, data=_with_valid_crc(0x41, data))
    with pytest.raises(MalformedFrame, match="counter = 15"):
        PROTO.decode(bad)


def test_wrong_type_length_and_id_are_refused():
    msg = PROTO.encode("ARDUINO_STATUS", _example("ARDUINO_STATUS"))
    with pytest.raises(MalformedFrame, match="CAN-FD"):
        PROTO.decode(
            can.Message(arbitration_id=0x41, is_extended_id=False, is_fd=True, data=msg.data)
        )
    with pytest.raises(MalformedFrame, match="7 data bytes"):
        PROTO.decode(can.Message(arbitration_id=0x41, is_extended_id=False, data=msg.data[:7]))
    with pytest.raises(UnknownFrame, match="0x042"):
        PROTO.decode(can.Message(arbitration_id=0x42, is_extended_id=False, data=msg.data))
    with pytest.raises(UnknownFrame, match="extended"):
        PROTO.decode(can.Message(arbitration_id=0x41, is_extended_id=True, data=msg.data))


def test_a_bad_dbc_path_is_a_clear_error(tmp_path):
    with pytest.raises(ProtocolError, match="no such DBC"):
        Protocol(tmp_path / "missing.dbc").message("PICO_SAMPLE")
    bad = tmp_path / "bad.dbc"
    bad.write_text("BO_ this is not a dbc\n")
    with pytest.raises(ProtocolError, match="not a valid DBC"):
        Protocol(bad).message("PICO_SAMPLE")


C_MAIN = r"""
#include <stdio.h>
#include <string.h>
#include "hasta.h"
#include "hasta_e2e.h"

int main(void) {
    struct hasta_pico_sample_t s;
    uint8_t buf[HASTA_PICO_SAMPLE_LENGTH];
    int i, n;
    memset(&s, 0, sizeof(s));
    s.crc = 0;
    s.counter = 3000000001u;
    s.touch = 1;
    s.boot = 0;
    s.touch_v = hasta_pico_sample_touch_v_encode(2.75);
    s.pressure_1 = hasta_pico_sample_pressure_1_encode(101.33);
    s.pressure_2 = hasta_pico_sample_pressure_2_encode(250.0);
    s.pressure_3 = hasta_pico_sample_pressure_3_encode(399.99);
    s.leg_compression = hasta_pico_sample_leg_compression_encode(-0.01234);
    n = hasta_pico_sample_pack(buf, &s, sizeof(buf));
    if (n != HASTA_PICO_SAMPLE_LENGTH) return 1;
    buf[0] = hasta_e2e_crc(HASTA_PICO_SAMPLE_FRAME_ID, buf, sizeof(buf));
    for (i = 0; i < n; i++) printf("%02x", buf[i]);
    printf("\n");
    return 0;
}
"""


@pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc is not installed")
def test_generated_c_source_compiles_and_packs_like_python(tmp_path):
    out = tmp_path / "gen"
    out.mkdir()
    subprocess.run(
        [sys.executable, "-m", "cantools", "generate_c_source", str(DBC_PATH), "-o", str(out)],
        check=True,
        capture_output=True,
    )
    assert (out / "hasta.c").exists() and (out / "hasta.h").exists()
    (out / "main.c").write_text(C_MAIN)
    include = DBC_PATH.parent / "c"
    exe = out / "pack"
    subprocess.run(
        [
            "gcc",
            "-std=c99",
            "-Wall",
            "-Wextra",
            "-Werror",
            "-pedantic",
            f"-I{include}",
            "-o",
            str(exe),
            str(out / "main.c"),
            str(out / "hasta.c"),
        ],
        check=True,
        capture_output=True,
        text=True,
    )
    c_hex = subprocess.run([str(exe)], check=True, capture_output=True, text=True).stdout.strip()
    py = PROTO.encode(
        "PICO_SAMPLE",
        {
            "counter": 3000000001,
            "touch": 1,
            "boot": 0,
            "touch_v": 2.75,
            "pressure_1": 101.33,
            "pressure_2": 250.0,
            "pressure_3": 399.99,
            "leg_compression": -0.01234,
        },
    )
    assert c_hex == py.data.hex()
    dec = PROTO.decode(
        can.Message(
            arbitration_id=0x30,
            is_extended_id=False,
            is_fd=True,
            bitrate_switch=True,
            data=bytes.fromhex(c_hex),
        )
    )
    assert dec["leg_compression"] == pytest.approx(-0.01234)


def _near_range(s):
    """Values of signal ``s`` in, at and just past its DBC range (cantools' tolerance is
    ``|scale| 1e-6``), off the grid too, and the non-finite ones."""
    tol = abs(s.scale) * 1e-6
    edges = [s.minimum, s.maximum, s.minimum - 0.5 * tol, s.maximum + 0.5 * tol]
    edges += [s.minimum - 2 * tol, s.maximum + 2 * tol, s.minimum - 1.0, s.maximum + 1.0]
    inside = st.floats(s.minimum, s.maximum, allow_nan=False)
    odd = st.sampled_from([float("nan"), float("inf"), float("-inf")])
    return st.one_of(inside, st.sampled_from(edges), odd)


@st.composite
def _encode_inputs(draw):
    """Every signal in range, or one of them near or past its range, or one missing, or one
    unknown besides them."""
    name = draw(st.sampled_from(["PICO_SAMPLE", "ARDUINO_SETPOINT", "ESP32_POWER"]))
    signals = [s for s in PROTO.message(name).signals if s.name != "crc"]
    values = {s.name: draw(st.floats(s.minimum, s.maximum)) for s in signals}
    kind = draw(st.sampled_from(["in_range", "near", "missing", "unknown"]))
    if kind == "near":
        s = draw(st.sampled_from(signals))
        values[s.name] = draw(_near_range(s))
    elif kind == "missing":
        del values[draw(st.sampled_from(sorted(values)))]
    elif kind == "unknown":
        values["not_a_signal"] = 1.0
    return name, values


@given(_encode_inputs())
@settings(max_examples=400, deadline=None)
def test_encoding_accepts_and_refuses_what_cantools_strict_mode_does(case):
    """``Protocol.encode`` makes cantools' strict checks itself once and lets cantools encode
    without them: against ``Message.encode(strict=True)`` the same frames where it encodes
    (the bytes), and a refusal wherever it refuses (in range, at and past the tolerance,
    NaN, infinities, a signal missing or unknown)."""
    name, values = case
    msg = PROTO.message(name)
    try:
        want = msg.encode({**values, "crc": 0}, strict=True)
    except Exception:  # noqa: BLE001 - cantools' EncodeError, KeyError, ValueError (NaN)
        want = None
    if want is None:
        with pytest.raises(ProtocolError, match=name):
            PROTO.encode(name, values)
        return
    got = bytes(PROTO.encode(name, values).data)
    assert got[1:] == want[1:]
    assert got[0] == e2e_crc(msg.frame_id, want)
