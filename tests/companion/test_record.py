"""The flight record: round trips, NaN, numpy, the MCAP layout, cut files, a writer
killed with SIGKILL, and disk errors that must never reach the control loop."""

from __future__ import annotations

import errno
import json
import logging
import random
import shutil
import signal
import subprocess
import sys
import textwrap
from datetime import UTC, datetime, timedelta, timezone
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from companion.record import (
    CHANNELS, EVENT_TOPIC, HEALTH_TOPIC, TICK_TOPIC, FlightRecorder, RecordError, read_record, record_path,
)

T0 = 1_767_225_600.0  # 2026-01-01T00:00:00Z on the swarm clock
T = 0.05


def tick_fields(k: int, neighbours: int = 2) -> dict:
    """A full tick whose floats have all their digits (exact round trip is meaningful)."""
    t = T0 + k * T
    c, s = np.cos(3.14 * k * T), np.sin(3.14 * k * T)
    return dict(
        k=k, t=t, mode="formation",
        own={"p": [c + 0.1 / (k + 1), s - 1 / 3, 1.2], "v": [-3.14 * s, 3.14 * c, 0.0], "meas_time": t - 0.0123},
        h={"p": [c, s], "v": [-3.14 * s, 3.14 * c], "a": [-9.8596 * c, -9.8596 * s]},
        eps={"p": [0.1 / (k + 1), -1 / 3], "v": [0.0, 0.0]},
        u=[0.5 * c - 1e-17, 2.0 ** -30],
        setpoint={"v": [-3.14 * s, 3.14 * c, 0.0], "a": [1.0, 2.0, 0.0] if k % 2 else None},
        neighbours=[{"id": j + 2, "k": k - j - 1, "tau": j + 1, "meas_time": t - 0.05 * (j + 1),
                     "delay_ms": 51.25 + j, "p": [j, -j, 1.2], "v": [0.0, 0.1 * j, 0.0], "used": j % 2 == 0}
                    for j in range(neighbours)],
        Df_local=0.1 / (k + 1),
        timing={"wake_late_ms": 0.25, "compute_ms": 0.125, "mocap_age_ms": 12.5 + k},
    )


def new_recorder(path, **kw) -> FlightRecorder:
    kw.setdefault("agent_id", 1)
    kw.setdefault("swarm", "paper")
    kw.setdefault("T", T)
    kw.setdefault("axes", 2)
    return FlightRecorder(path, **kw)


def record_errors(caplog) -> list[logging.LogRecord]:
    return [r for r in caplog.records if r.name == "companion.record" and r.levelno >= logging.ERROR]


# --------------------------------------------------------------------------- round trip

@pytest.mark.parametrize("threaded", [True, False])
def test_round_trip_is_exact(tmp_path, threaded):
    path = tmp_path / "r.mcap"
    ticks = [tick_fields(k) for k in range(50)]
    with new_recorder(path, agent_id=3, swarm="paper", axes=2, threaded=threaded,
                      config_text="swarm: paper\nT: 0.05\n", metadata={"host": "pi-3", "n_agents": 4}) as rec:
        rec.event("mode", "takeoff -> formation", T0 - 1.0)
        for i, tk in enumerate(ticks):
            rec.tick(**tk)
            if i % 20 == 0:
                rec.health({"cpu": 0.25, "neighbours": {"2": "ok"}, "temps": [48.5, 49.0]}, tk["t"])
        rec.event("failsafe", "mocap lost for 0.5 s", T0 + 10.0)
    r = read_record(path)
    assert not r.truncated
    assert r.ticks == ticks
    assert r.events == [{"t": T0 - 1.0, "kind": "mode", "detail": "takeoff -> formation"},
                        {"t": T0 + 10.0, "kind": "failsafe", "detail": "mocap lost for 0.5 s"}]
    assert r.health == [{"cpu": 0.25, "neighbours": {"2": "ok"}, "temps": [48.5, 49.0], "t": ticks[i]["t"]}
                        for i in (0, 20, 40)]
    assert r.meta["agent_id"] == 3 and r.meta["swarm"] == "paper" and r.meta["T"] == T and r.meta["axes"] == 2
    assert r.meta["config"] == "swarm: paper\nT: 0.05\n"
    assert r.meta["host"] == "pi-3" and r.meta["n_agents"] == "4"
    assert r.meta["software_version"] and r.meta["format"] == "companion-record/1"
    assert r.agent_id == 3 and r.T == T and r.axes == 2


def test_numpy_helpers(tmp_path):
    path = tmp_path / "r.mcap"
    ticks = [tick_fields(k) for k in range(10)]
    with new_recorder(path) as rec:
        for tk in ticks:
            rec.tick(**tk)
    r = read_record(path)
    np.testing.assert_array_equal(r.t, [tk["t"] for tk in ticks])
    np.testing.assert_array_equal(r.k, np.arange(10))
    assert r.array("own.p").shape == (10, 3)
    np.testing.assert_array_equal(r.array("own.p"), [tk["own"]["p"] for tk in ticks])
    np.testing.assert_array_equal(r.array("u.1"), [tk["u"][1] for tk in ticks])
    sa = r.array("setpoint.a")  # null on even k
    assert np.isnan(sa[0]).all() and list(sa[1]) == [1.0, 2.0, 0.0]
    assert np.isnan(r.array("no.such.field")).all()
    np.testing.assert_array_equal(r.array("cpu", source="health"), [])


def test_nan_and_inf_are_recorded_as_null(tmp_path):
    path = tmp_path / "r.mcap"
    with new_recorder(path) as rec:
        rec.tick(k=0, t=T0, own={"p": np.array([1.0, np.nan, np.inf]), "v": [float("nan"), 0.0, -np.inf]},
                 neighbours=[{"id": 2, "delay_ms": float("nan")}], Df_local=np.float64("nan"))
        rec.health({"battery": float("nan")}, T0)
    r = read_record(path)
    assert r.ticks[0]["own"] == {"p": [1.0, None, None], "v": [None, 0.0, None]}
    assert r.ticks[0]["neighbours"] == [{"id": 2, "delay_ms": None}]
    assert r.ticks[0]["Df_local"] is None
    assert r.health[0]["battery"] is None
    p = r.array("own.p")
    assert p[0, 0] == 1.0 and np.isnan(p[0, 1:]).all()
    with open(path, "rb") as f:  # strict JSON for every reader: no NaN / Infinity tokens
        for _, _, m in make_reader(f).iter_messages():
            json.loads(m.data, parse_constant=lambda c: pytest.fail(f"{c} in a message"))


def test_numpy_arrays_and_scalars_are_accepted(tmp_path):
    path = tmp_path / "r.mcap"
    with new_recorder(path) as rec:
        rec.tick(k=np.int64(7), t=np.float64(T0), mode="formation", u=np.array([1.5, -2.25], dtype=np.float32),
                 own={"p": np.arange(3.0), "v": np.zeros(3), "meas_time": np.float32(2.5)},
                 neighbours=[{"id": np.int32(2), "used": np.bool_(True), "tau": np.uint8(3)}],
                 timing={"compute_ms": np.float16(0.5)})
    tk = read_record(path).ticks[0]
    assert tk["k"] == 7 and isinstance(tk["k"], int)
    assert tk["u"] == [1.5, -2.25] and tk["own"]["p"] == [0.0, 1.0, 2.0] and tk["own"]["meas_time"] == 2.5
    assert tk["neighbours"] == [{"id": 2, "used": True, "tau": 3}]
    assert tk["timing"] == {"compute_ms": 0.5}


def test_a_value_that_is_not_json_is_refused_naming_the_field(tmp_path):
    with new_recorder(tmp_path / "r.mcap") as rec:
        with pytest.raises(TypeError, match=r"neighbours\[0\]\.p"):
            rec.tick(k=0, t=T0, neighbours=[{"p": object()}])
        with pytest.raises(TypeError, match="k and t"):
            rec.tick(t=T0)
        rec.tick(k=1, t=T0 + T)  # the recorder carries on
    assert [tk["k"] for tk in read_record(tmp_path / "r.mcap").ticks] == [1]


def test_reserved_metadata_keys_are_refused(tmp_path):
    with pytest.raises(ValueError, match="reserved"):
        new_recorder(tmp_path / "r.mcap", metadata={"agent_id": 9})


# --------------------------------------------------------------------------- MCAP layout

def _schema_is_foxglove_friendly(schema: dict, where: str = "") -> None:
    """Foxglove's JSON Schema reader: every object has properties, every type is one name."""
    assert isinstance(schema.get("type"), str), where
    if schema["type"] == "object":
        assert isinstance(schema.get("properties"), dict), where
        for name, sub in schema["properties"].items():
            _schema_is_foxglove_friendly(sub, f"{where}.{name}")
    if schema["type"] == "array":
        assert schema["items"]["type"] in ("number", "integer", "string", "boolean", "object"), where
        if schema["items"]["type"] == "object":
            _schema_is_foxglove_friendly(schema["items"], where + "[]")


def test_the_file_opens_with_mcap_and_lists_three_channels_with_schemas(tmp_path):
    path = tmp_path / "r.mcap"
    with new_recorder(path) as rec:
        for k in range(5):
            rec.tick(**tick_fields(k))
        rec.event("mode", "x", T0)
        rec.health({"ok": True}, T0)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes  # indexed: Foxglove seeks in it
        assert all(ci.message_index_offsets for ci in summary.chunk_indexes)  # Foxglove finds messages by these
        chans = {c.topic: c for c in summary.channels.values()}
        assert set(chans) == {TICK_TOPIC, EVENT_TOPIC, HEALTH_TOPIC}
        for topic, ch in chans.items():
            assert ch.message_encoding == "json"
            sc = summary.schemas[ch.schema_id]
            assert sc.encoding == "jsonschema" and sc.name == CHANNELS[topic][0]
            schema = json.loads(sc.data)
            assert schema["type"] == "object"
            _schema_is_foxglove_friendly(schema, topic)
        assert summary.statistics.message_count == 7
        msgs = [(ch.topic, json.loads(m.data), m.log_time) for _, ch, m in reader.iter_messages(log_time_order=False)]
        assert [m[0] for m in msgs] == [TICK_TOPIC] * 5 + [EVENT_TOPIC, HEALTH_TOPIC]
        assert msgs[0][2] == int(round(T0 * 1e9))  # log time = swarm clock, ns
        meta = list(reader.iter_metadata())
        assert meta[0].name == "companion" and meta[0].metadata["agent_id"] == "1"


def test_record_path_names_swarm_agent_and_utc_time():
    assert record_path("records", "paper", 3, T0) == Path("records/paper-agent3-20260101T000000.000Z.mcap")
    cet = timezone(timedelta(hours=1))
    assert record_path(Path("r"), "s-1", 12, datetime(2026, 1, 1, 1, 0, 0, 250_000, tzinfo=cet)) == \
        Path("r/s-1-agent12-20260101T000000.250Z.mcap")
    assert record_path("r", "a", 1, datetime(2026, 1, 1)).name == "a-agent1-20260101T000000.000Z.mcap"
    assert record_path("r", "a b/c", 1, T0).name.startswith("a_b_c-agent1-")
    assert datetime(2026, 1, 1, tzinfo=UTC).timestamp() == T0


# --------------------------------------------------------------------------- cut files

def _write_reference(path: Path, n: int) -> list[dict]:
    ticks = [tick_fields(k, neighbours=k % 4) for k in range(n)]
    with new_recorder(path, threaded=False) as rec:
        for tk in ticks:
            rec.tick(**tk)
            if tk["k"] % 25 == 3:
                rec.event("note", "é" * (tk["k"] % 7), tk["t"] + 0.001)
    return ticks


def _complete_ticks(path: Path, cut: int, ticks: list[dict]) -> int:
    """How many ticks lie wholly in the first ``cut`` bytes: those in chunks that end by then."""
    with open(path, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    done = [c.message_end_time for c in chunks if c.chunk_start_offset + c.chunk_length <= cut]
    if not done:
        return 0
    last = max(done)
    return sum(1 for tk in ticks if int(round(tk["t"] * 1e9)) <= last)


def test_a_file_cut_anywhere_gives_back_every_complete_tick(tmp_path):
    full = tmp_path / "full.mcap"
    ticks = _write_reference(full, 120)
    data = full.read_bytes()
    rng = random.Random(1234)
    cuts = {0, 1, 7, 8, 9, 100, len(data) - 1, len(data) - 8} | {rng.randrange(len(data)) for _ in range(80)}
    cut_file = tmp_path / "cut.mcap"
    for cut in sorted(cuts):
        cut_file.write_bytes(data[:cut])
        r = read_record(cut_file)
        n = _complete_ticks(full, cut, ticks)
        assert r.ticks == ticks[:n], f"cut at {cut} of {len(data)}"
        assert r.truncated
    assert _complete_ticks(full, len(data) // 2, ticks) > 30  # the cuts really land among the ticks
    r = read_record(full)
    assert not r.truncated and r.ticks == ticks


def test_a_writer_killed_with_sigkill_leaves_a_readable_record(tmp_path):
    path = tmp_path / "killed.mcap"
    script = textwrap.dedent(f"""
        import sys, time
        from companion.record import FlightRecorder
        rec = FlightRecorder(sys.argv[1], agent_id=2, swarm="paper", T=0.05, axes=2)
        k = 0
        while True:
            rec.tick(k=k, t={T0} + 0.05 * k, mode="formation", u=[0.1 * k, -0.1 * k],
                     own={{"p": [k, 0.0, 1.2], "v": [0.0, 0.0, 0.0]}})
            if k % 10 == 9:
                rec.flush()
                print(k, flush=True)  # ticks 0..k are in the file
            k += 1
            time.sleep(0.0005)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        reported = -1
        while reported < 99:
            line = proc.stdout.readline()
            assert line, "the writer died on its own"
            reported = int(line)
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=10) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
    r = read_record(path)
    assert r.truncated
    ks = [tk["k"] for tk in r.ticks]
    assert len(ks) >= reported + 1 and ks == list(range(len(ks)))
    assert r.ticks[5]["u"] == [0.1 * 5, -0.1 * 5]
    assert r.meta["agent_id"] == 2


def _read_until(path, done, timeout=10.0):
    """The record as read from disk, again and again until ``done(record)`` or ``timeout``."""
    import time

    end = time.monotonic() + timeout
    while True:
        r = read_record(path)
        if done(r) or time.monotonic() > end:
            return r
        time.sleep(0.02)


def test_ticks_wait_in_the_queue_for_the_batch_interval(tmp_path):
    import time

    rec = FlightRecorder(tmp_path / "b.mcap", agent_id=1, swarm="s", T=0.05, axes=2, batch_interval=60.0)
    try:
        rec.tick(k=0, t=T0, mode="formation")
        time.sleep(0.3)
        assert read_record(tmp_path / "b.mcap").ticks == []  # not woken for a tick
    finally:
        rec.close()
    assert [tk["k"] for tk in read_record(tmp_path / "b.mcap").ticks] == [0]  # close writes what waited


def test_an_event_wakes_the_writer_and_takes_the_waiting_ticks_with_it(tmp_path):
    rec = FlightRecorder(tmp_path / "e.mcap", agent_id=1, swarm="s", T=0.05, axes=2, batch_interval=60.0)
    try:
        rec.tick(k=0, t=T0, mode="formation")
        rec.tick(k=1, t=T0 + 0.05, mode="formation")
        rec.event("transition", "FORMATION -> HOLD: MocapLost", T0 + 0.06)
        r = _read_until(tmp_path / "e.mcap", lambda r: r.events)
        assert [e["kind"] for e in r.events] == ["transition"] and [tk["k"] for tk in r.ticks] == [0, 1]
    finally:
        rec.close()


def test_ticks_reach_the_file_within_the_batch_interval_on_their_own(tmp_path):
    rec = FlightRecorder(tmp_path / "t.mcap", agent_id=1, swarm="s", T=0.05, axes=2, batch_interval=0.05)
    try:
        for k in range(3):
            rec.tick(k=k, t=T0 + 0.05 * k, mode="formation")
        r = _read_until(tmp_path / "t.mcap", lambda r: len(r.ticks) == 3)
        assert [tk["k"] for tk in r.ticks] == [0, 1, 2]
    finally:
        rec.close()


def test_reading_what_is_not_a_record(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_record(tmp_path / "missing.mcap")
    (tmp_path / "x.mcap").write_text("hello, this is not MCAP")
    with pytest.raises(RecordError, match="not an MCAP file"):
        read_record(tmp_path / "x.mcap")
    (tmp_path / "empty.mcap").write_bytes(b"")
    r = read_record(tmp_path / "empty.mcap")
    assert r.truncated and r.ticks == [] and r.meta == {}


# --------------------------------------------------------------------------- disk trouble

def test_a_removed_record_directory_never_raises(tmp_path, caplog):
    d = tmp_path / "records"
    d.mkdir()
    path = record_path(d, "paper", 1, T0)
    shutil.rmtree(d)
    rec = new_recorder(path)
    assert not rec.ok and isinstance(rec.error, OSError)
    for k in range(5):
        rec.tick(**tick_fields(k))
    rec.event("mode", "x", T0)
    rec.health({}, T0)
    assert rec.flush() is False
    rec.close()
    rec.close()
    assert rec.dropped == 7
    assert len(record_errors(caplog)) == 1


@pytest.mark.parametrize("threaded", [True, False])
def test_a_full_disk_mid_flight_never_raises_and_keeps_what_was_written(tmp_path, caplog, monkeypatch, threaded):
    path = tmp_path / "r.mcap"
    rec = new_recorder(path, threaded=threaded)
    ticks = [tick_fields(k) for k in range(30)]
    for tk in ticks[:10]:
        rec.tick(**tk)
    assert rec.flush()

    def full(data):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(rec._file, "write", full)
    for tk in ticks[10:]:
        rec.tick(**tk)  # must not raise
    rec.event("mode", "still flying", T0)
    assert rec.flush() is False
    assert not rec.ok and rec.error.errno == errno.ENOSPC
    rec.close()
    assert len(record_errors(caplog)) == 1
    assert rec.dropped >= 20
    r = read_record(path)
    assert r.truncated and r.ticks == ticks[:10]


def test_an_existing_record_is_never_overwritten(tmp_path, caplog):
    path = tmp_path / "r.mcap"
    path.write_bytes(b"precious")
    rec = new_recorder(path)
    rec.tick(k=0, t=T0)
    rec.close()
    assert not rec.ok and isinstance(rec.error, FileExistsError)
    assert path.read_bytes() == b"precious"
    assert len(record_errors(caplog)) == 1


def test_close_is_idempotent_and_later_writes_are_dropped(tmp_path, caplog):
    path = tmp_path / "r.mcap"
    rec = new_recorder(path)
    rec.tick(k=0, t=T0)
    rec.close()
    rec.close()
    rec.tick(k=1, t=T0 + T)
    rec.event("late", "", T0)
    assert rec.dropped == 2 and rec.written == 1
    assert [tk["k"] for tk in read_record(path).ticks] == [0]
    assert not record_errors(caplog)
