"""Tests for companion.wire: round trips, every validation rule, and fuzzing."""

from __future__ import annotations

import dataclasses
import math
import struct
import threading

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion import wire
from companion.wire import (
    ANY,
    Cmd,
    Command,
    DropCounter,
    EdgeStats,
    FlightMode,
    Frame,
    Health,
    HealthFlag,
    Kind,
    Mocap,
    SeqCounter,
    State,
    TimeSyncRequest,
    TimeSyncResponse,
    WireError,
    decode,
    safe_decode,
    seq_newer,
)

NOW = 1_767_225_600.0  # 2026-01-01T00:00:00Z on the swarm clock


# --------------------------------------------------------------------------
# Sample messages
# --------------------------------------------------------------------------


def make_state(**kw) -> State:
    base = dict(sender=7, seq=42, send_time=NOW, k=1000, meas_time=NOW - 0.02, dim=3,
                position=(1.5, -2.25, 3.0), velocity=(0.1, -0.2, 0.3),
                mode=FlightMode.FORMATION, flags=HealthFlag.MOCAP_STALE | HealthFlag.BATTERY_LOW)
    base.update(kw)
    return State(**base)


def make_mocap(**kw) -> Mocap:
    base = dict(sender=7, seq=3, send_time=NOW, frame=Frame.ENU, meas_time=NOW - 0.005,
                position=(0.5, 1.0, 1.25), quaternion=(math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)))
    base.update(kw)
    return Mocap(**base)


def make_cmd(**kw) -> Cmd:
    base = dict(sender=0, seq=9, send_time=NOW, command=Command.SET_FORMATION, target=0,
                payload="name: vee\nspacing: 1.5  # größer")
    base.update(kw)
    return Cmd(**base)


def make_edge(**kw) -> EdgeStats:
    base = dict(neighbour=3, mean_ms=12.5, p95_ms=20.25, max_ms=41.0, tau_samples=2, loss=0.125,
                active=True)
    base.update(kw)
    return EdgeStats(**base)


def make_health(**kw) -> Health:
    base = dict(sender=7, seq=100, send_time=NOW, mode=FlightMode.HOLD, flags=HealthFlag.NONE,
                missed_deadlines=4, jitter_p99_ms=0.75, loop_rate_hz=50.0, clock_offset_s=-0.0015,
                edges=(make_edge(), make_edge(neighbour=9, active=False, loss=1.0)))
    base.update(kw)
    return Health(**base)


def make_ts_request(**kw) -> TimeSyncRequest:
    base = dict(sender=7, seq=1, send_time=NOW, peer=0, t0=NOW)
    base.update(kw)
    return TimeSyncRequest(**base)


def make_ts_response(**kw) -> TimeSyncResponse:
    base = dict(sender=1, seq=1, send_time=NOW + 0.0002, peer=7, t0=NOW, t1=NOW + 0.0001,
                t2=NOW + 0.0002)
    base.update(kw)
    return TimeSyncResponse(**base)


SAMPLES = {
    "state": make_state,
    "mocap": make_mocap,
    "cmd": make_cmd,
    "health": make_health,
    "timesync_request": make_ts_request,
    "timesync_response": make_ts_response,
}


def patch(data: bytes, offset: int, fmt: str, value) -> bytes:
    buf = bytearray(data)
    struct.pack_into("<" + fmt, buf, offset, value)
    return bytes(buf)


def reason_of(data: bytes, kind=ANY, **kw) -> str:
    with pytest.raises(WireError) as info:
        decode(kind, data, **kw)
    return info.value.reason


# --------------------------------------------------------------------------
# Layout
# --------------------------------------------------------------------------


def test_layout_sizes_match_documentation():
    assert wire.HEADER.size == 18
    assert wire.STATE_BODY.size == 68
    assert wire.MOCAP_BODY.size == 65
    assert wire.CMD_BODY.size == 21
    assert wire.HEALTH_BODY.size == 20
    assert wire.EDGE_ENTRY.size == 20
    assert wire.TIMESYNC_BODY.size == 26


def golden_messages() -> dict:
    """One fixed message of each kind (and the variants of CMD and HEALTH) for the golden bytes below."""
    return {
        "state": State(sender=0x0102, seq=0x03040506, send_time=NOW, k=123456789, meas_time=NOW - 0.02, dim=3,
                       position=(1.5, -2.25, 3.0), velocity=(0.1, -0.2, 0.3), mode=FlightMode.FORMATION,
                       flags=HealthFlag.MOCAP_STALE | HealthFlag.GROUND_LOST),
        "state_2d": State(sender=3, seq=0, send_time=NOW, k=0, meas_time=NOW, dim=2,
                          position=(-1.0e4, 1.0e4, 0.0), velocity=(100.0, -100.0, 0.0)),
        "mocap": Mocap(sender=7, seq=3, send_time=NOW, frame=Frame.OPTITRACK_YUP, meas_time=NOW - 0.005,
                       position=(0.5, 1.0, 1.25), quaternion=(math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5))),
        "cmd_set_formation": Cmd(sender=0, seq=9, send_time=NOW, command=Command.SET_FORMATION, target=4,
                                 epoch=NOW + 1.0, arg=-2.5, payload="name: vee\nspacing: 1.5  # größer"),
        "cmd_start": Cmd(sender=0, seq=10, send_time=NOW, command=Command.START, epoch=NOW + 3.0,
                         payload="assign=2,1;from=-1.50,-2.00/0.25,-2.00"),
        "cmd_land": Cmd(sender=0, seq=11, send_time=NOW, command=Command.LAND),
        "health": Health(sender=7, seq=100, send_time=NOW, mode=FlightMode.HOLD, flags=HealthFlag.DEADLINE_MISSED,
                         missed_deadlines=4, jitter_p99_ms=0.75, loop_rate_hz=50.0, clock_offset_s=-0.0015,
                         edges=(EdgeStats(neighbour=3, mean_ms=12.5, p95_ms=20.25, max_ms=41.0, tau_samples=2,
                                          loss=0.125, active=True),
                                EdgeStats(neighbour=9, mean_ms=-0.5, p95_ms=1.0, max_ms=2.0, tau_samples=0,
                                          loss=1.0, active=False))),
        "health_ground": Health(sender=0, seq=5, send_time=NOW, mode=FlightMode.UNKNOWN),
        "timesync_request": TimeSyncRequest(sender=7, seq=1, send_time=NOW, peer=0, t0=NOW),
        "timesync_response": TimeSyncResponse(sender=1, seq=2, send_time=NOW + 0.0002, peer=7, t0=NOW,
                                              t1=NOW + 0.0001, t2=NOW + 0.0002),
    }


#: golden_messages() as encoded by wire.py before its layouts became field tables: the v1 bytes.
GOLDEN_HEX = {
    "state": (
        "43500101020106050403000000406e55da4115cd5b070000000052b8fe3f6e55da4103000000000000f83f00"
        "000000000002c000000000000008409a9999999999b93f9a9999999999c9bf333333333333d33f040101"
    ),
    "state_2d": (
        "43500101030000000000000000406e55da410000000000000000000000406e55da4102000000000088c3c000"
        "0000000088c3400000000000000000000000000000594000000000000059c00000000000000000000000"
    ),
    "mocap": (
        "43500102070003000000000000406e55da410214aeff3f6e55da41000000000000e03f000000000000f03f00"
        "0000000000f43fcd3b7f669ea0e63f00000000000000000000000000000000cd3b7f669ea0e63f"
    ),
    "cmd_set_formation": (
        "43500103000009000000000000406e55da41050400000040406e55da4100000000000004c022006e616d653a"
        "207665650a73706163696e673a20312e35202023206772c3b6c39f6572"
    ),
    "cmd_start": (
        "4350010300000a000000000000406e55da410200000000c0406e55da41000000000000000026006173736967"
        "6e3d322c313b66726f6d3d2d312e35302c2d322e30302f302e32352c2d322e3030"
    ),
    "cmd_land": (
        "4350010300000b000000000000406e55da41030000000000000000f87f00000000000000000000"
    ),
    "health": (
        "43500104070064000000000000406e55da41030400040000000000403f00004842a69bc4ba02030000004841"
        "0000a24100002442020000003e010900000000bf0000803f00000040000000803f00"
    ),
    "health_ground": (
        "43500104000005000000000000406e55da410000000000000000000000000000000000000000"
    ),
    "timesync_request": (
        "43500105070001000000000000406e55da410000000000406e55da4100000000000000000000000000000000"
    ),
    "timesync_response": (
        "43500106010002000000470300406e55da410700000000406e55da41a30100406e55da41470300406e55da41"
    ),
}


@pytest.mark.parametrize("name", list(GOLDEN_HEX))
def test_each_kind_encodes_to_its_golden_bytes(name):
    msg, golden = golden_messages()[name], bytes.fromhex(GOLDEN_HEX[name])
    assert msg.encode() == golden
    assert decode(ANY, golden) == msg


def test_struct_formats_are_the_v1_ones():
    formats = [s.format for s in (wire.HEADER, wire.STATE_BODY, wire.MOCAP_BODY, wire.CMD_BODY, wire.HEALTH_BODY,
                                  wire.EDGE_ENTRY, wire.TIMESYNC_BODY)]
    assert formats == ["<2sBBHId", "<qdB3d3dBH", "<Bd3d4d", "<BHddH", "<BHIfffB", "<HfffBfB", "<Hddd"]
    assert wire.TIMESYNC_REQUEST_LAYOUT.struct.format == wire.TIMESYNC_RESPONSE_LAYOUT.struct.format


def test_each_message_class_has_the_attributes_of_its_field_table():
    header = [f.name for f in wire.HEADER_LAYOUT.stored]
    classes = {Kind(k): cls for k, cls in wire._CLASSES.items()}
    assert set(classes) == set(Kind) == set(wire.LAYOUTS)
    for kind, cls in classes.items():
        layout = cls.LAYOUT
        tail = [layout.tail.name] if layout.tail else []
        assert [f.name for f in dataclasses.fields(cls)] == header + [f.name for f in layout.stored] + tail, kind
    assert [f.name for f in dataclasses.fields(EdgeStats)] == [f.name for f in wire.EDGE_LAYOUT.fields]


def test_header_bytes_are_little_endian_at_documented_offsets():
    data = make_state(sender=0x0102, seq=0x03040506).encode()
    assert data[0:2] == b"CP"
    assert data[2] == 1
    assert data[3] == Kind.STATE
    assert data[4:6] == b"\x02\x01"
    assert data[6:10] == b"\x06\x05\x04\x03"
    assert struct.unpack_from("<d", data, 10)[0] == NOW


# --------------------------------------------------------------------------
# Round trips
# --------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(SAMPLES))
def test_round_trip_preserves_every_field(name):
    msg = SAMPLES[name]()
    assert decode(ANY, msg.encode()) == msg


@pytest.mark.parametrize("name", list(SAMPLES))
def test_decode_with_matching_kind_id_and_now_accepts(name):
    msg = SAMPLES[name]()
    assert decode(msg.KIND, msg.encode(), expected_id=msg.sender, now=NOW) == msg


def test_decode_accepts_message_class_as_kind():
    msg = make_state()
    assert decode(State, msg.encode()) == msg


def test_state_round_trip_in_2d_with_zero_z():
    msg = make_state(dim=2, position=(1.0, 2.0, 0.0), velocity=(0.5, 0.5, 0.0))
    assert decode(Kind.STATE, msg.encode()) == msg


def test_cmd_start_round_trips_epoch():
    msg = make_cmd(command=Command.START, epoch=NOW + 5.0, payload="")
    assert decode(Kind.CMD, msg.encode()).epoch == NOW + 5.0


def test_cmd_without_epoch_sends_nan_and_decodes_to_none():
    msg = make_cmd(command=Command.LAND, payload="")
    data = msg.encode()
    assert math.isnan(struct.unpack_from("<d", data, 21)[0])
    assert decode(Kind.CMD, data).epoch is None


def test_cmd_nan_epoch_argument_normalises_to_none():
    assert make_cmd(command=Command.HOLD, epoch=float("nan"), payload="").epoch is None


def test_cmd_takeoff_round_trips_height_argument():
    msg = make_cmd(command=Command.TAKEOFF, arg=1.5, target=4, payload="")
    out = decode(Kind.CMD, msg.encode())
    assert (out.command, out.arg, out.target) == (Command.TAKEOFF, 1.5, 4)


def test_cmd_max_payload_round_trips():
    msg = make_cmd(payload="x" * wire.CMD_PAYLOAD_MAX)
    assert decode(Kind.CMD, msg.encode()) == msg


def test_health_without_edges_round_trips():
    msg = make_health(edges=())
    assert decode(Kind.HEALTH, msg.encode()) == msg


def test_health_float32_fields_are_rounded_on_construction():
    msg = make_health(jitter_p99_ms=0.1)
    assert msg.jitter_p99_ms == struct.unpack("<f", struct.pack("<f", 0.1))[0]
    assert decode(Kind.HEALTH, msg.encode()) == msg


def test_decode_accepts_bytearray_and_memoryview():
    data = make_state().encode()
    assert decode(ANY, bytearray(data)) == decode(ANY, memoryview(data))


def test_decoded_enums_are_enum_members():
    out = decode(ANY, make_state().encode())
    assert isinstance(out.mode, FlightMode) and isinstance(out.flags, HealthFlag)


# --------------------------------------------------------------------------
# Framing: short / size / magic / version / kind
# --------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(SAMPLES))
def test_truncated_message_is_rejected_as_short(name):
    assert reason_of(SAMPLES[name]().encode()[:-1]) == "short"


@pytest.mark.parametrize("n", [0, 1, 17])
def test_input_shorter_than_header_is_rejected_as_short(n):
    assert reason_of(make_state().encode()[:n]) == "short"


@pytest.mark.parametrize("name", list(SAMPLES))
def test_trailing_byte_is_rejected_as_size(name):
    assert reason_of(SAMPLES[name]().encode() + b"\x00") == "size"


def test_health_with_count_larger_than_entries_is_short():
    data = make_health().encode()
    assert reason_of(patch(data, 37, "B", 3)) == "short"


def test_health_with_count_smaller_than_entries_is_size():
    data = make_health().encode()
    assert reason_of(patch(data, 37, "B", 1)) == "size"


def test_cmd_payload_length_beyond_data_is_short():
    data = make_cmd(payload="abc").encode()
    assert reason_of(patch(data, 37, "H", 4)) == "short"


def test_bad_magic_is_rejected():
    data = b"XP" + make_state().encode()[2:]
    assert reason_of(data) == "magic"


def test_wrong_version_is_rejected():
    assert reason_of(patch(make_state().encode(), 2, "B", 2)) == "version"


@pytest.mark.parametrize("kind", [0, 7, 255])
def test_unknown_kind_is_rejected(kind):
    assert reason_of(patch(make_state().encode(), 3, "B", kind)) == "kind"


def test_unexpected_kind_is_rejected():
    assert reason_of(make_mocap().encode(), Kind.STATE) == "kind"


def test_error_message_names_the_field():
    with pytest.raises(WireError, match=r"STATE\.velocity\[1\]"):
        decode(ANY, patch(make_state().encode(), 67, "d", math.nan))


def test_wire_error_is_a_value_error():
    assert issubclass(WireError, ValueError)


# --------------------------------------------------------------------------
# Non-finite values
# --------------------------------------------------------------------------

STATE_FLOAT_OFFSETS = {
    "send_time": 10,
    "meas_time": 26,
    "position[0]": 35,
    "position[1]": 43,
    "position[2]": 51,
    "velocity[0]": 59,
    "velocity[1]": 67,
    "velocity[2]": 75,
}


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("field_name", list(STATE_FLOAT_OFFSETS))
def test_state_nonfinite_float_is_rejected(field_name, bad):
    data = patch(make_state().encode(), STATE_FLOAT_OFFSETS[field_name], "d", bad)
    with pytest.raises(WireError, match=field_name.replace("[", r"\[").replace("]", r"\]")) as info:
        decode(Kind.STATE, data)
    assert info.value.reason == "nonfinite"


MOCAP_FLOAT_OFFSETS = [19, 27, 35, 43, 51, 59, 67, 75]


@pytest.mark.parametrize("offset", MOCAP_FLOAT_OFFSETS)
def test_mocap_nan_float_is_rejected(offset):
    assert reason_of(patch(make_mocap().encode(), offset, "d", math.nan)) == "nonfinite"


@pytest.mark.parametrize("offset", [25, 29, 33], ids=["jitter", "rate", "clock_offset"])
def test_health_nonfinite_tick_stat_is_rejected(offset):
    assert reason_of(patch(make_health().encode(), offset, "f", math.inf)) == "nonfinite"


@pytest.mark.parametrize("offset", [2, 6, 10, 15], ids=["mean", "p95", "max", "loss"])
def test_health_nonfinite_edge_stat_is_rejected(offset):
    assert reason_of(patch(make_health().encode(), 38 + offset, "f", math.nan)) == "nonfinite"


@pytest.mark.parametrize("offset", [20, 28, 36], ids=["t0", "t1", "t2"])
def test_timesync_response_nan_time_is_rejected(offset):
    assert reason_of(patch(make_ts_response().encode(), offset, "d", math.nan)) == "nonfinite"


def test_cmd_start_with_nan_epoch_is_rejected():
    data = make_cmd(command=Command.START, epoch=NOW + 1, payload="").encode()
    assert reason_of(patch(data, 21, "d", math.nan)) == "nonfinite"


def test_cmd_infinite_epoch_is_rejected():
    data = make_cmd(command=Command.LAND, payload="").encode()
    assert reason_of(patch(data, 21, "d", math.inf)) == "nonfinite"


def test_cmd_nan_arg_is_rejected():
    data = make_cmd(command=Command.LAND, payload="").encode()
    assert reason_of(patch(data, 29, "d", math.nan)) == "nonfinite"


# --------------------------------------------------------------------------
# Ranges and enums
# --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("offset", "fmt", "value"),
    [
        (35, "d", 1.0e4 + 1.0),  # position x
        (51, "d", -2.0e4),  # position z
        (59, "d", 100.5),  # velocity x
        (75, "d", -101.0),  # velocity z
        (18, "q", -1),  # k
        (26, "d", 0.0),  # meas_time not positive
        (10, "d", -5.0),  # send_time not positive
        (26, "d", 1.0e11),  # meas_time implausibly far out
        (34, "B", 4),  # dim
        (34, "B", 1),  # dim
        (83, "B", 200),  # mode
        (84, "H", 0x0200),  # reserved flag bit (bit 8 is GROUND_LOST)
    ],
    ids=["pos_x", "pos_z", "vel_x", "vel_z", "k", "meas_time_zero", "send_time_negative",
         "meas_time_huge", "dim4", "dim1", "mode", "flags_reserved"],
)
def test_state_out_of_range_is_rejected(offset, fmt, value):
    assert reason_of(patch(make_state().encode(), offset, fmt, value)) == "range"


def test_state_position_at_limit_is_accepted():
    msg = make_state(position=(1.0e4, -1.0e4, 0.0), velocity=(100.0, -100.0, 0.0))
    assert decode(ANY, msg.encode()) == msg


def test_state_2d_with_nonzero_z_is_rejected():
    data = make_state(dim=3, position=(1.0, 2.0, 0.5), velocity=(0, 0, 0)).encode()
    assert reason_of(patch(data, 34, "B", 2)) == "range"


def test_mocap_unknown_frame_is_rejected():
    assert reason_of(patch(make_mocap().encode(), 18, "B", 3)) == "range"


def test_mocap_position_out_of_range_is_rejected():
    assert reason_of(patch(make_mocap().encode(), 27, "d", 1.0e5)) == "range"


@pytest.mark.parametrize("value", [0, 8, 255])
def test_cmd_unknown_command_is_rejected(value):
    assert reason_of(patch(make_cmd().encode(), 18, "B", value)) == "range"


def test_cmd_epoch_on_non_start_command_is_rejected():
    data = make_cmd(command=Command.LAND, payload="").encode()
    assert reason_of(patch(data, 21, "d", NOW)) == "range"


def test_cmd_takeoff_with_non_positive_height_is_rejected():
    data = make_cmd(command=Command.TAKEOFF, arg=1.0, payload="").encode()
    assert reason_of(patch(data, 29, "d", 0.0)) == "range"


def test_cmd_declared_payload_over_limit_is_rejected():
    data = make_cmd(command=Command.HOLD, payload="").encode()
    data = patch(data, 37, "H", wire.CMD_PAYLOAD_MAX + 1) + b"x" * (wire.CMD_PAYLOAD_MAX + 1)
    assert reason_of(data) == "range"


def test_cmd_set_formation_without_payload_is_rejected():
    data = make_cmd(command=Command.HOLD, payload="").encode()
    assert reason_of(patch(data, 18, "B", Command.SET_FORMATION)) == "range"


def test_health_loss_above_one_is_rejected():
    assert reason_of(patch(make_health().encode(), 38 + 15, "f", 1.5)) == "range"


def test_health_edge_active_other_than_zero_or_one_is_rejected():
    assert reason_of(patch(make_health().encode(), 38 + 19, "B", 2)) == "range"


def test_health_negative_jitter_is_rejected():
    assert reason_of(patch(make_health().encode(), 25, "f", -1.0)) == "range"


def test_health_unknown_mode_is_rejected():
    assert reason_of(patch(make_health().encode(), 18, "B", 99)) == "range"


def test_health_edge_to_self_is_rejected():
    msg = make_health(edges=(make_edge(neighbour=7),))
    with pytest.raises(WireError) as info:
        msg.encode()
    assert info.value.reason == "range"


def test_health_duplicate_neighbour_is_rejected():
    data = make_health().encode()
    assert reason_of(patch(data, 38 + 20, "H", 3)) == "range"


def test_timesync_request_with_nonzero_t1_is_rejected():
    assert reason_of(patch(make_ts_request().encode(), 28, "d", NOW)) == "range"


def test_timesync_response_with_t2_before_t1_is_rejected():
    assert reason_of(patch(make_ts_response().encode(), 36, "d", NOW)) == "range"


# --------------------------------------------------------------------------
# Sender id, quaternion, future, utf-8
# --------------------------------------------------------------------------


def test_sender_id_mismatch_is_rejected():
    assert reason_of(make_state(sender=7).encode(), expected_id=8) == "id_mismatch"


@pytest.mark.parametrize("q", [(1.0, 0.0, 0.0, 0.05), (0.5, 0.5, 0.5, 0.49), (0, 0, 0, 0)])
def test_non_unit_quaternion_is_rejected(q):
    data = make_mocap().encode()
    for i, c in enumerate(q):
        data = patch(data, 51 + 8 * i, "d", c)
    assert reason_of(data) == "quaternion"


def test_nearly_unit_quaternion_within_tolerance_is_accepted():
    msg = make_mocap(quaternion=(1.0005, 0.0, 0.0, 0.0))
    assert decode(ANY, msg.encode()) == msg


def test_future_measurement_time_is_rejected():
    data = make_state(send_time=NOW, meas_time=NOW + 0.6).encode()
    assert reason_of(data, now=NOW) == "future"


def test_future_send_time_is_rejected():
    data = make_health(send_time=NOW + 1.0).encode()
    assert reason_of(data, now=NOW) == "future"


def test_future_mocap_time_is_rejected():
    data = make_mocap(meas_time=NOW + 0.51).encode()
    assert reason_of(data, now=NOW) == "future"


def test_stamp_within_future_tolerance_is_accepted():
    msg = make_state(send_time=NOW + 0.4, meas_time=NOW + 0.4)
    assert decode(ANY, msg.encode(), now=NOW) == msg


def test_future_tolerance_is_configurable():
    data = make_state(send_time=NOW + 0.2, meas_time=NOW + 0.2).encode()
    assert reason_of(data, now=NOW, future_tolerance=0.1) == "future"


def test_future_check_is_skipped_without_now():
    msg = make_state(send_time=NOW + 100.0, meas_time=NOW + 100.0)
    assert decode(ANY, msg.encode()) == msg


def test_cmd_start_epoch_in_the_future_is_not_a_future_stamp():
    msg = make_cmd(command=Command.START, epoch=NOW + 30.0, payload="")
    assert decode(ANY, msg.encode(), now=NOW) == msg


def test_timesync_is_exempt_from_future_check():
    msg = make_ts_response(send_time=NOW + 10.0, t1=NOW + 10.0, t2=NOW + 10.0)
    assert decode(ANY, msg.encode(), now=NOW) == msg


def test_invalid_utf8_payload_is_rejected():
    data = make_cmd(payload="ab").encode()
    assert reason_of(data[:-2] + b"\xc3\x28") == "utf8"


def test_encode_rejects_unencodable_payload():
    with pytest.raises(WireError) as info:
        make_cmd(payload="\ud800").encode()
    assert info.value.reason == "utf8"


def test_encode_rejects_payload_over_limit_in_utf8_bytes():
    with pytest.raises(WireError) as info:
        make_cmd(payload="ü" * 513).encode()  # 1026 bytes
    assert info.value.reason == "range"


# --------------------------------------------------------------------------
# Encoder-side validation
# --------------------------------------------------------------------------


def test_encode_rejects_nan_position():
    with pytest.raises(WireError) as info:
        make_state(position=(math.nan, 0.0, 0.0)).encode()
    assert info.value.reason == "nonfinite"


def test_encode_rejects_sender_out_of_u16():
    with pytest.raises(WireError) as info:
        make_state(sender=70_000).encode()
    assert info.value.reason == "range"


def test_encode_rejects_non_unit_quaternion():
    with pytest.raises(WireError) as info:
        make_mocap(quaternion=(1.0, 1.0, 0.0, 0.0)).encode()
    assert info.value.reason == "quaternion"


def test_encode_rejects_unknown_mode():
    with pytest.raises(WireError) as info:
        make_state(mode=42).encode()
    assert info.value.reason == "range"


def test_encode_rejects_float32_overflow_in_health():
    with pytest.raises(WireError) as info:
        make_health(clock_offset_s=1e39).encode()
    assert info.value.reason == "range"


# --------------------------------------------------------------------------
# safe_decode, DropCounter, helpers
# --------------------------------------------------------------------------


def test_safe_decode_returns_message_and_no_reason_on_success():
    msg = make_state()
    assert safe_decode(ANY, msg.encode()) == (msg, None)


def test_safe_decode_returns_reason_on_failure():
    assert safe_decode(ANY, b"CP") == (None, "short")


def test_safe_decode_records_drops_by_reason():
    drops = DropCounter()
    safe_decode(ANY, b"", drops=drops)
    safe_decode(ANY, b"", drops=drops)
    safe_decode(Kind.STATE, make_mocap().encode(), drops=drops)
    safe_decode(ANY, make_state().encode(), drops=drops)
    assert drops.as_dict() == {"short": 2, "kind": 1}


def test_safe_decode_reports_non_bytes_input_as_type():
    assert safe_decode(ANY, 12345) == (None, "type")  # type: ignore[arg-type]


def test_drop_counter_is_thread_safe():
    drops = DropCounter()

    def work():
        for _ in range(2000):
            drops.record("short")

    threads = [threading.Thread(target=work) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert drops.as_dict() == {"short": 16000}


def test_drop_counter_as_dict_is_a_snapshot():
    drops = DropCounter()
    drops.record("magic")
    snap = drops.as_dict()
    drops.record("magic")
    assert snap == {"magic": 1} and drops.get("magic") == 2 and drops.total == 2


def test_drop_counter_reset_returns_and_clears():
    drops = DropCounter()
    drops.record("range", 3)
    assert drops.reset() == {"range": 3} and drops.as_dict() == {}


def test_seq_counter_is_per_kind_and_wraps():
    seq = SeqCounter()
    assert [seq.next(Kind.STATE), seq.next(Kind.STATE), seq.next(Kind.HEALTH)] == [0, 1, 0]
    seq._next[Kind.MOCAP] = 0xFFFF_FFFF
    assert [seq.next(Kind.MOCAP), seq.next(Kind.MOCAP)] == [0xFFFF_FFFF, 0]


def test_seq_newer_handles_wraparound():
    assert seq_newer(1, 0) and seq_newer(0, 0xFFFF_FFFF) and not seq_newer(5, 5) and not seq_newer(0, 1)


def test_cmd_addressed_to_target_or_broadcast():
    assert make_cmd(target=0).addressed_to(5) and make_cmd(target=5).addressed_to(5)
    assert not make_cmd(target=4).addressed_to(5)


def test_timesync_offset_and_delay():
    resp = make_ts_response(t0=100.0, t1=110.05, t2=110.06, send_time=110.06)
    offset, delay = resp.offset_and_delay(100.11)
    assert offset == pytest.approx(10.0) and delay == pytest.approx(0.1)


# --------------------------------------------------------------------------
# Hypothesis: fuzzing and generated round trips
# --------------------------------------------------------------------------

FUZZ = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
VALID_BYTES = [f().encode() for f in SAMPLES.values()]


def _decode_only_raises_wire_error(data: bytes) -> None:
    try:
        decode(ANY, data, now=NOW)
    except WireError as exc:
        assert exc.reason in wire.REASONS


@FUZZ
@given(st.binary(max_size=2048))
def test_fuzz_arbitrary_bytes_never_raise_from_safe_decode(data):
    msg, reason = safe_decode(ANY, data, now=NOW)
    assert (msg is None) != (reason is None)
    _decode_only_raises_wire_error(data)


@FUZZ
@given(st.integers(1, 6), st.binary(max_size=600))
def test_fuzz_valid_header_with_arbitrary_body_never_raises(kind, body):
    data = wire.HEADER.pack(b"CP", 1, kind, 7, 0, NOW) + body
    safe_decode(ANY, data, now=NOW)
    _decode_only_raises_wire_error(data)


def _flip_bits(valid: bytes, draw, most: int) -> bytes:
    """``valid`` with 1..``most`` of its bits flipped (drawn)."""
    buf = bytearray(valid)
    for bit in draw.draw(st.lists(st.integers(0, len(buf) * 8 - 1), min_size=1, max_size=most)):
        buf[bit // 8] ^= 1 << (bit % 8)
    return bytes(buf)


@FUZZ
@given(st.sampled_from(VALID_BYTES), st.data())
def test_fuzz_bit_flipped_valid_messages_never_raise(valid, draw):
    data = _flip_bits(valid, draw, 8)
    safe_decode(ANY, data, now=NOW)
    _decode_only_raises_wire_error(data)


@FUZZ
@given(st.sampled_from(VALID_BYTES), st.data())
def test_fuzz_truncated_valid_messages_are_rejected(valid, draw):
    cut = draw.draw(st.integers(0, len(valid) - 1))
    msg, reason = safe_decode(ANY, valid[:cut])
    assert msg is None and reason == "short"


@FUZZ
@given(st.sampled_from(VALID_BYTES), st.binary(min_size=1, max_size=64))
def test_fuzz_extended_valid_messages_never_raise(valid, extra):
    msg, reason = safe_decode(ANY, valid + extra)
    assert msg is None and reason is not None



# --------------------------------------------------------------------------
# decode's fast path (fixed-size kinds) agrees with the layout tables
# --------------------------------------------------------------------------

FIXED = ["state", "mocap", "timesync_response"]
FIXED_BYTES = [SAMPLES[n]().encode() for n in FIXED]
SPECIAL = [math.nan, -math.nan, math.inf, -math.inf, 0.0, -0.0, 5e-324, 1.0, -1.0, 0.5, 100.0, 100.00000000000001,
           -100.00000000000001, 1.0e4, -1.0e4, 1.0e4 * (1 + 1e-15), 1.0e10, 1.0e10 * (1 + 1e-15), NOW + 0.6, 1e308]


def _double_offsets(kind: Kind) -> list[int]:
    """The byte offset of every f64 value of ``kind`` (header and body)."""
    out, offset = [], 0
    for layout in (wire.HEADER_LAYOUT, wire.LAYOUTS[kind]):
        for f in layout.fields:
            for _ in range(f.count):
                if f.code == "d":
                    out.append(offset)
                offset += f.size // f.count if f.code != "s" else f.size
    return out


def _assert_paths_agree(data: bytes, expected_id: int | None = None, now: float | None = NOW) -> bool:
    """The fast path returns what the tables return, or None where they reject; True if accepted."""
    kind = Kind(data[3]) if len(data) > 3 and data[3] in Kind._value2member_map_ else Kind.STATE
    kind = kind if kind in wire._FAST else Kind.STATE
    fast = wire._FAST[kind].decode(data, expected_id, now, wire.DEFAULT_FUTURE_TOLERANCE_S)
    try:
        table = wire._decode_tables(kind, data, expected_id, now, wire.DEFAULT_FUTURE_TOLERANCE_S)
    except WireError:
        assert fast is None
        return False
    assert fast is not None, "the fast path declined a message the tables accept"
    assert fast == table
    assert {k: type(v) for k, v in vars(fast).items()} == {k: type(v) for k, v in vars(table).items()}
    return True


def test_fast_path_serves_exactly_the_fixed_size_kinds():
    assert set(wire._FAST) == {Kind.STATE, Kind.MOCAP, Kind.TIMESYNC_RESPONSE}


@pytest.mark.parametrize("name", FIXED)
def test_fast_path_accepts_each_valid_message_as_the_tables_do(name):
    msg = SAMPLES[name]()
    assert _assert_paths_agree(msg.encode(), expected_id=msg.sender)
    assert wire._FAST[msg.KIND].decode(msg.encode(), msg.sender, NOW, 0.5) == msg


@pytest.mark.parametrize("name", FIXED)
def test_fast_path_declines_another_sender_a_future_stamp_and_a_wrong_size(name):
    msg = SAMPLES[name]()
    data, fast = msg.encode(), wire._FAST[msg.KIND]
    assert fast.decode(data, msg.sender + 1, NOW, 0.5) is None
    assert fast.decode(data + b"\0", None, None, 0.5) is None
    if not msg.FUTURE_EXEMPT:
        assert fast.decode(data, None, NOW - 10.0, 0.5) is None


def test_decode_of_a_declined_state_gives_the_tables_reason_and_field():
    data = patch(make_state().encode(), wire.HEADER.size + 17 + 8, "d", math.nan)  # position.y
    with pytest.raises(WireError, match=r"STATE\.position") as info:
        decode(Kind.STATE, data)
    assert info.value.reason == "nonfinite"


def test_fast_path_keeps_the_2d_rule_of_state():
    data = make_state(dim=2, position=(1.0, 2.0, 0.0), velocity=(0.5, 0.5, 0.0)).encode()
    z = _double_offsets(Kind.STATE)[4]  # position.z
    assert _assert_paths_agree(data)
    assert not _assert_paths_agree(patch(data, z, "d", 0.25))


@FUZZ
@given(st.sampled_from(FIXED_BYTES), st.data())
def test_fuzz_fast_path_agrees_on_special_values_in_every_float(valid, draw):
    kind = Kind(valid[3])
    data = valid
    for offset in draw.draw(st.lists(st.sampled_from(_double_offsets(kind)), min_size=1, max_size=3)):
        data = patch(data, offset, "d", draw.draw(st.sampled_from(SPECIAL)))
    _assert_paths_agree(data)


@FUZZ
@given(st.sampled_from(FIXED_BYTES), st.data())
def test_fuzz_fast_path_agrees_on_bit_flipped_messages(valid, draw):
    _assert_paths_agree(_flip_bits(valid, draw, 4), now=draw.draw(st.sampled_from([None, NOW])))


times = st.floats(1.0, wire.TIME_LIMIT_S)
sender_ids = st.integers(0, 0xFFFF)
seqs = st.integers(0, 0xFFFF_FFFF)
modes = st.sampled_from(FlightMode)
flags = st.integers(0, 0x1FF).map(HealthFlag)
pos = st.floats(-1.0e4, 1.0e4)
vel = st.floats(-100.0, 100.0)


@st.composite
def states(draw):
    dim = draw(st.sampled_from([2, 3]))
    p = [draw(pos), draw(pos), draw(pos) if dim == 3 else 0.0]
    v = [draw(vel), draw(vel), draw(vel) if dim == 3 else 0.0]
    return State(sender=draw(sender_ids), seq=draw(seqs), send_time=draw(times),
                 k=draw(st.integers(0, 2**63 - 1)), meas_time=draw(times), dim=dim,
                 position=tuple(p), velocity=tuple(v), mode=draw(modes), flags=draw(flags))


@st.composite
def mocaps(draw):
    raw = draw(st.tuples(*[st.floats(-1.0, 1.0)] * 4).filter(lambda q: sum(c * c for c in q) > 1e-3))
    n = math.sqrt(sum(c * c for c in raw))
    return Mocap(sender=draw(sender_ids), seq=draw(seqs), send_time=draw(times),
                 frame=draw(st.sampled_from(Frame)), meas_time=draw(times),
                 position=(draw(pos), draw(pos), draw(pos)), quaternion=tuple(c / n for c in raw))


@st.composite
def cmds(draw):
    command = draw(st.sampled_from(Command))
    epoch = draw(times) if command == Command.START else None
    arg = draw(st.floats(1e-3, 1.0e4)) if command == Command.TAKEOFF else draw(st.floats(-1e4, 1e4))
    min_size = 1 if command == Command.SET_FORMATION else 0
    payload = draw(st.text(min_size=min_size, max_size=200))
    if command == Command.START:  # empty, or a slot assignment (a permutation of 1..N)
        slots = draw(st.integers(1, 40).flatmap(lambda n: st.permutations(range(1, n + 1))))
        payload = draw(st.sampled_from(["", wire.format_assignment(slots)]))
    return Cmd(sender=draw(sender_ids), seq=draw(seqs), send_time=draw(times), command=command,
               target=draw(sender_ids), epoch=epoch, arg=arg, payload=payload)


f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)


@st.composite
def healths(draw):
    sender = draw(sender_ids)
    nbrs = draw(st.lists(sender_ids.filter(lambda i: i != sender), unique=True, max_size=12))
    edges = tuple(
        EdgeStats(neighbour=n, mean_ms=draw(st.floats(-1e6, 1e6, width=32)),
                  p95_ms=draw(st.floats(-1e6, 1e6, width=32)),
                  max_ms=draw(st.floats(-1e6, 1e6, width=32)), tau_samples=draw(st.integers(0, 255)),
                  loss=draw(st.floats(0.0, 1.0, width=32)), active=draw(st.booleans()))
        for n in nbrs
    )
    return Health(sender=sender, seq=draw(seqs), send_time=draw(times), mode=draw(modes),
                  flags=draw(flags), missed_deadlines=draw(seqs),
                  jitter_p99_ms=draw(st.floats(0.0, 1e6, width=32)),
                  loop_rate_hz=draw(st.floats(0.0, 1e4, width=32)), clock_offset_s=draw(f32),
                  edges=edges)


@st.composite
def timesyncs(draw):
    if draw(st.booleans()):
        return TimeSyncRequest(sender=draw(sender_ids), seq=draw(seqs), send_time=draw(times),
                               peer=draw(sender_ids), t0=draw(times))
    t1 = draw(times)
    t2 = draw(st.floats(t1, wire.TIME_LIMIT_S))
    return TimeSyncResponse(sender=draw(sender_ids), seq=draw(seqs), send_time=draw(times),
                            peer=draw(sender_ids), t0=draw(times), t1=t1, t2=t2)


@settings(max_examples=150, deadline=None)
@given(st.one_of(states(), mocaps(), cmds(), healths(), timesyncs()))
def test_generated_valid_messages_round_trip(msg):
    data = msg.encode()
    assert decode(msg.KIND, data, expected_id=msg.sender) == msg
    assert decode(ANY, data).encode() == data


def _table_encode(msg) -> bytes:
    """encode() field by field from the layout tables (no fast path)."""
    msg.validate()
    return wire.HEADER_LAYOUT.pack(msg, magic=wire.MAGIC, version=wire.VERSION, kind=int(msg.KIND)) + msg._body()


@settings(max_examples=150, deadline=None)
@given(st.one_of(states(), mocaps(), timesyncs()))
def test_fast_encode_gives_the_tables_bytes(msg):
    if msg.KIND in wire._FAST:
        assert wire._FAST[msg.KIND].encode(msg) == _table_encode(msg)
    assert msg.encode() == _table_encode(msg)


@pytest.mark.parametrize("name", FIXED)
def test_fast_encode_serves_each_valid_fixed_size_message(name):
    msg = SAMPLES[name]()
    assert wire._FAST[msg.KIND].encode(msg) == _table_encode(msg)


def test_encode_of_an_invalid_state_still_names_the_field():
    with pytest.raises(WireError, match=r"STATE\.velocity") as info:
        make_state(velocity=(0.0, math.inf, 0.0)).encode()
    assert info.value.reason == "nonfinite"


def test_encode_of_a_state_with_numpy_values_takes_the_tables_path():
    import numpy as np

    msg = make_state(meas_time=np.float64(NOW - 0.02), k=np.int64(1000))
    assert wire._FAST[Kind.STATE].encode(msg) is None  # not the types decode gives
    with pytest.raises(WireError, match=r"STATE\.k must be an int"):
        msg.encode()


# --------------------------------------------------------------------------
# docs/wire_format.md against the code
# --------------------------------------------------------------------------


def _doc_table(after: str) -> list[list[str]]:
    """Rows of the first markdown table after the line starting with ``after``."""
    from pathlib import Path

    lines = (Path(__file__).resolve().parents[2] / "docs" / "wire_format.md").read_text().splitlines()
    start = next(n for n, line in enumerate(lines) if line.startswith(after))
    rows, seen = [], False
    for line in lines[start + 1:]:
        if line.startswith("|"):
            seen = True
            cells = [c.strip() for c in line.strip("|").split("|")]
            if not set(cells[0]) <= set("-: "):
                rows.append(cells)
        elif seen:
            break
    return rows[1:]  # without the header row


def _doc_text() -> str:
    from pathlib import Path

    return (Path(__file__).resolve().parents[2] / "docs" / "wire_format.md").read_text()


def test_the_docs_hold_the_layout_tables_generated_from_the_field_tables():
    doc = _doc_text()
    for name, table in wire.doc_tables().items():
        assert f"<!-- begin wire.py {name} -->\n\n{table}\n\n<!-- end wire.py {name} -->" in doc, (
            f"docs/wire_format.md: the {name} table is not current; run python -m companion.wire docs/wire_format.md")
    assert wire.render_docs(doc) == doc


def test_the_docs_headings_give_the_sizes_of_the_layouts():
    doc, h = _doc_text(), wire.HEADER.size
    assert f"## Common header ({h} bytes)" in doc
    assert f"## STATE (kind 1, {h + wire.STATE_BODY.size} bytes)" in doc
    assert f"## MOCAP (kind 2, {h + wire.MOCAP_BODY.size} bytes)" in doc
    assert f"## CMD (kind 3, {h + wire.CMD_BODY.size} + n bytes)" in doc
    assert f"## HEALTH (kind 4, {h + wire.HEALTH_BODY.size} + {wire.EDGE_ENTRY.size}·c bytes)" in doc
    assert f"Edge entry ({wire.EDGE_ENTRY.size} bytes;" in doc
    assert f"(kinds 5 and 6, {h + wire.TIMESYNC_BODY.size} bytes each)" in doc


def test_render_docs_rewrites_a_stale_table_and_refuses_a_missing_one():
    doc = _doc_text()
    stale = doc.replace("| 18     | 8    | i64    | k         |", "| 18     | 4    | i32    | k         |")
    assert stale != doc and wire.render_docs(stale) == doc
    with pytest.raises(ValueError, match="STATE"):
        wire.render_docs(doc.replace("<!-- begin wire.py STATE -->", ""))


def test_the_documented_flight_modes_are_the_codes_with_their_phases_and_labels():
    from companion.ctl import MODE_LABELS
    from companion.statemachine import Phase

    rows = _doc_table("`FlightMode` (u8)")
    assert [(int(r[0]), r[1]) for r in rows] == [(int(m), m.name) for m in FlightMode]
    for value, _name, phases, label in rows:
        mode = FlightMode(int(value))
        sent_by = {p.name for p in Phase if p.flight_mode is mode}
        documented = {w.strip(",") for w in phases.split(" (")[0].split() if w.strip(",").isupper()}
        assert documented == sent_by, (mode, phases)
        assert label == MODE_LABELS[mode]


def test_each_airborne_phase_has_its_own_wire_mode():
    from companion.statemachine import Phase

    airborne = [p for p in Phase if p.is_airborne]
    assert len({p.flight_mode for p in airborne}) == len(airborne)
    assert Phase.HOVER.flight_mode is FlightMode.HOVER and Phase.HOLD.flight_mode is FlightMode.HOLD
    for mode in (FlightMode.HOVER, FlightMode.FAILSAFE_LAND, FlightMode.STANDDOWN):  # one byte, round trip
        assert decode(State, make_state(mode=mode).encode()).mode is mode
    assert [int(m) for m in FlightMode][:9] == list(range(9))  # the values before them did not move


# --------------------------------------------------------------------------
# START's slot assignment payload
# --------------------------------------------------------------------------


def make_start(payload: str = "") -> Cmd:
    return Cmd(sender=0, seq=3, send_time=NOW, command=Command.START, epoch=NOW + 3.0, payload=payload)


def raw_start(payload: bytes) -> bytes:
    """A START frame carrying any payload bytes (encode() would refuse a bad one)."""
    body = wire.CMD_BODY.pack(int(Command.START), 0, NOW + 3.0, 0.0, len(payload)) + payload
    return wire.HEADER.pack(wire.MAGIC, wire.VERSION, int(Kind.CMD), 0, 3, NOW) + body


def test_start_carries_a_slot_assignment():
    msg = decode(Cmd, make_start("assign=2,1,4,3").encode())
    assert msg.assignment == (2, 1, 4, 3) and msg.payload == "assign=2,1,4,3"
    assert decode(Cmd, make_start().encode()).assignment is None  # no payload: agent i takes slot i
    assert wire.parse_assignment(wire.format_assignment([3, 1, 2])) == (3, 1, 2)
    assert make_cmd(payload="assign=1,1").assignment is None  # only START's payload is an assignment
    assert raw_start(b"assign=2,1,4,3") == make_start("assign=2,1,4,3").encode()


@pytest.mark.parametrize("payload", ["assign=1,1,3", "assign=0,1,2", "assign=2,3", "assign=1,x,3", "assign=",
                                     "assign=1,,2", "assign= 1,2", "assign=1,2,", "slots=1,2", "hello",
                                     "assign=１,2", "assign=1,2,3,400000"])
def test_a_start_whose_payload_is_not_a_permutation_is_rejected(payload):
    assert reason_of(raw_start(payload.encode())) == "range"
    with pytest.raises(WireError, match="CMD.payload"):
        make_start(payload).encode()  # and the ground cannot send one
    msg, reason = safe_decode(Kind.CMD, raw_start(payload.encode()))
    assert msg is None and reason == "range"
    with pytest.raises(WireError):
        wire.parse_assignment(payload)


def test_the_largest_assignment_that_fits_the_payload():
    text = wire.format_assignment(range(1, 282))
    assert len(text.encode()) <= wire.CMD_PAYLOAD_MAX
    decode(Cmd, make_start(text).encode())
    with pytest.raises(WireError, match="bytes"):
        make_start(wire.format_assignment(range(1, 283))).encode()


def test_start_carries_hover_positions_for_the_entry():
    text = wire.format_start_payload([2, 1], [(-1.5, -2.0), (0.25, -2.0)])
    assert text == "assign=2,1;from=-1.50,-2.00/0.25,-2.00"
    msg = decode(Cmd, make_start(text).encode())
    assert msg.assignment == (2, 1) and msg.hover_positions == ((-1.5, -2.0), (0.25, -2.0))
    only = decode(Cmd, make_start("from=1,2,1.2/3,4,1.2").encode())
    assert only.assignment is None and only.hover_positions == ((1.0, 2.0, 1.2), (3.0, 4.0, 1.2))


@pytest.mark.parametrize("payload", ["from=1,2/3", "from=nan,1/2,2", "from=1,2/3,4,5", "from=inf,0", "from=1e5,0",
                                     "assign=1,2;from=1,2", "from=1,2;assign=1", "from=1, 2", "from=", "a;b;c"])
def test_a_start_with_bad_hover_positions_is_rejected(payload):
    assert reason_of(raw_start(payload.encode())) == "range"
    with pytest.raises(WireError):
        make_start(payload).encode()
