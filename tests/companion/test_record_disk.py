"""Flight records that cannot fill the disk (docs/record.md, *Disk space*).

* the caps (logging.record_max_total_mb, record_max_age_days, record_min_free_mb) delete this swarm's
  oldest records when a new one starts, never the new one or one still being written;
* a disk that fills in flight stops the record (one error line) and the daemon flies on.

The full disk is a real one: a 2 MB tmpfs when this process may mount one (root with CAP_SYS_ADMIN),
and in any case a file-size limit (RLIMIT_FSIZE: writes past it fail with EFBIG) in a subprocess.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from companion import daemon as daemon_mod
from companion.config import LoggingConfig
from companion.record import prune_records, read_record, record_path

REPO = Path(__file__).resolve().parents[2]
DAY = 86400.0
NOW = 1_767_225_600.0  # 2026-01-01T00:00:00Z


def old_record(d: Path, swarm: str, agent: int, created: float, size: int, written: float | None = None) -> Path:
    """A file named like a record created at `created`, `size` bytes, last written at `written`."""
    p = record_path(d, swarm, agent, created)
    p.write_bytes(b"\0" * size)
    w = created + 60.0 if written is None else written
    os.utime(p, (w, w))
    return p


@pytest.fixture
def small_tmpfs(tmp_path):
    """A 2 MB tmpfs mounted on a fresh directory; skipped where mounting is not permitted."""
    d = tmp_path / "tmpfs"
    d.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(d)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield d
    finally:
        if subprocess.run(["umount", str(d)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(d)], capture_output=True)


def free_bytes(d: Path) -> int:
    st = os.statvfs(d)
    return st.f_bavail * st.f_frsize


# --------------------------------------------------------------------------- the caps

def test_the_config_has_the_caps_with_descriptions():
    lc = LoggingConfig()
    assert lc.record_max_total_mb == 2048 and lc.record_max_age_days is None and lc.record_min_free_mb == 256
    for name in ("record_max_total_mb", "record_max_age_days", "record_min_free_mb", "record_keep_active"):
        assert LoggingConfig.model_fields[name].description
    assert LoggingConfig(record_max_total_mb=None, record_max_age_days=30).record_max_age_days == 30
    for bad in ({"record_max_total_mb": 0}, {"record_max_age_days": -1}, {"record_min_free_mb": -1}):
        with pytest.raises(ValueError):
            LoggingConfig(**bad)


def test_a_size_cap_deletes_the_swarms_oldest_records_first_and_logs_each(tmp_path, caplog):
    d = tmp_path
    recs = [old_record(d, "lab", 1 + i % 2, NOW - (10 - i) * DAY, 300_000) for i in range(6)]  # oldest first
    other_swarm = old_record(d, "lab2", 1, NOW - 20 * DAY, 300_000)
    not_a_record = d / "notes.mcap"
    not_a_record.write_bytes(b"\0" * 300_000)
    os.utime(not_a_record, (NOW - 30 * DAY,) * 2)
    new = record_path(d, "lab", 1, NOW)
    caplog.set_level(logging.INFO, logger="companion.record")
    deleted = prune_records(d, "lab", max_total_mb=1.0, keep=[new], now=NOW)
    assert deleted == recs[:3]  # 1.8 MB -> 0.9 MB: the three oldest, of both agents
    assert [p.exists() for p in recs] == [False] * 3 + [True] * 3
    assert other_swarm.exists() and not_a_record.exists()
    msgs = [r.getMessage() for r in caplog.records if r.name == "companion.record"]
    for p in recs[:3]:
        assert any(str(p) in m and "record_max_total_mb 1" in m for m in msgs), msgs
    assert any("deleted 3 old flight record(s)" in m for m in msgs)
    assert prune_records(d, "lab", max_total_mb=1.0, now=NOW) == []  # within the cap now


def test_the_record_being_written_and_recent_ones_are_never_deleted(tmp_path, caplog):
    d = tmp_path
    active = old_record(d, "lab", 2, NOW - 2 * DAY, 500_000, written=NOW - 5.0)  # another daemon writing it
    mine = old_record(d, "lab", 1, NOW - 3 * DAY, 500_000)  # stands for the one being started
    oldest = old_record(d, "lab", 1, NOW - 4 * DAY, 500_000)
    deleted = prune_records(d, "lab", max_total_mb=0.1, keep=[mine], keep_active=60.0, now=NOW)
    assert deleted == [oldest] and active.exists() and mine.exists()
    assert any("still take 1.0 MB > record_max_total_mb 0.1" in r.getMessage() for r in caplog.records)


def test_an_age_cap_deletes_what_was_last_written_too_long_ago(tmp_path):
    d = tmp_path
    a = old_record(d, "lab", 1, NOW - 40 * DAY, 10)
    b = old_record(d, "lab", 1, NOW - 20 * DAY, 10)
    c = old_record(d, "lab", 1, NOW - 40 * DAY + 1, 10, written=NOW - 3 * DAY)  # flown long, or touched lately
    assert prune_records(d, "lab", max_age_days=30, now=NOW) == [a]
    assert b.exists() and c.exists()
    assert prune_records(d, "lab", max_age_days=10, now=NOW) == [b]
    assert prune_records(d, "lab", now=NOW) == []  # no caps: nothing


def test_an_unreadable_record_dir_is_a_warning_not_an_error(tmp_path, caplog):
    assert prune_records(tmp_path / "missing", "lab", max_total_mb=1.0) == []
    assert any("cannot list" in r.getMessage() for r in caplog.records)


def test_a_nearly_full_tmpfs_gets_its_free_space_back_oldest_first(small_tmpfs, caplog):
    d = small_tmpfs
    recs = [old_record(d, "lab", 1, NOW - (5 - i) * DAY, 400_000) for i in range(4)]
    assert free_bytes(d) < 1_000_000
    deleted = prune_records(d, "lab", min_free_mb=1.0, now=NOW)
    assert deleted == recs[:2] and free_bytes(d) >= 1_000_000
    assert all(p.exists() for p in recs[2:])
    # only other files fill it: nothing of this swarm left to delete is a warning
    (d / "filler").write_bytes(b"\0" * (free_bytes(d) - 100_000))
    caplog.clear()
    prune_records(d, "lab", min_free_mb=1.0, keep=recs[2:], now=NOW)
    assert any("only 0.1 MB free" in r.getMessage() for r in caplog.records)


def test_run_daemon_prunes_a_full_tmpfs_before_its_new_record_and_the_record_fits(small_tmpfs, monkeypatch, caplog):
    """Earlier flights filled the card: starting the daemon deletes the oldest, and the new record is written."""
    from tests.companion.daemon_harness import make_config

    d = small_tmpfs
    cfg = make_config()
    recs = []
    while free_bytes(d) > 300_000:  # earlier flights, one a day, until the card is nearly full
        recs.append(old_record(d, cfg.swarm, 1, time.time() - (30 - len(recs)) * DAY, 250_000))
    cfg = cfg.model_copy(update={"logging": cfg.logging.model_copy(update={
        "record": True, "record_dir": str(d), "record_max_total_mb": 1.0, "record_min_free_mb": 0.5})})
    seen = {}

    class FakeDaemon:  # stands for the daemon: fly a little, recording
        def __init__(self, cfg, agent_id, recorder=None, notifier=None, **kw):
            self.recorder = recorder

        async def run(self):
            rec = self.recorder
            for k in range(200):
                rec.tick(k=k, t=time.time(), mode="formation", u=[0.1, 0.2])
            seen["ok"], seen["path"] = rec.flush(), rec.path
            rec.close()
            return 0

    monkeypatch.setattr("companion.logsetup.setup_logging", lambda *a, **k: None)
    monkeypatch.setattr(daemon_mod, "Daemon", FakeDaemon)
    caplog.set_level(logging.INFO, logger="companion.record")
    assert daemon_mod.run_daemon(cfg, 1) == 0
    gone = [p for p in recs if not p.exists()]
    assert gone == recs[:len(gone)] and gone  # oldest first
    assert sum(p.stat().st_size for p in recs if p.exists()) <= 1_000_000
    assert free_bytes(d) > 0 and seen["ok"]
    r = read_record(seen["path"])
    assert not r.truncated and len(r.ticks) == 200
    assert sum("deleted old flight record" in m.getMessage() for m in caplog.records) == len(gone)


# --------------------------------------------------------------------------- a full disk in flight

FLY = textwrap.dedent('''
    import asyncio, json, logging, sys, time
    from companion import wire
    from companion.record import FlightRecorder, record_path
    from tests.companion.daemon_harness import Fleet, make_config

    class Count(logging.Handler):
        def __init__(self):
            super().__init__(logging.ERROR)
            self.n = 0
        def emit(self, record):
            self.n += 1

    async def fly(record_dir):
        """Four daemons fly the formation; agent 1 records onto a disk about to fill, then all land."""
        errors = Count()
        logging.getLogger("companion.record").addHandler(errors)
        cfg = make_config()
        rec = FlightRecorder(record_path(record_dir, cfg.swarm, 1, time.time()), agent_id=1, swarm=cfg.swarm,
                             T=cfg.T, axes=cfg.axes)
        out = {"ok_at_start": rec.ok}
        async with Fleet(cfg, recorders={1: rec}) as f:
            d1 = f.daemons[1]
            await f.formation()
            await f.until(lambda: not rec.ok, 30, "the record to hit the full disk")
            ticks = d1.stats.ticks
            await f.until(lambda: d1.stats.ticks >= ticks + 20, 30, "the loop to tick on")  # 1 s at its rate
            out["ticks_after_failure"] = d1.stats.ticks - ticks
            out["phases_after_failure"] = sorted(set(f.phases().values()))
            f.cmd(wire.Command.LAND)
            await f.until(lambda: all(p in ("LANDED", "CONNECTED") for p in f.phases().values()), 15, "landed")
            out["armed_after_land"] = [d.vehicle.state().armed for d in f.daemons.values()]
        out.update(errno=getattr(rec.error, "errno", None), written=rec.written, dropped=rec.dropped,
                   record_errors=errors.n, path=str(rec.path), T=cfg.T)
        return out
''')


def check_flight(out: dict, want_errno: int) -> None:
    assert out["ok_at_start"] and out["errno"] == want_errno
    assert out["record_errors"] == 1  # logged once, however many messages were dropped
    assert out["written"] > 20 and out["dropped"] > 20
    assert out["phases_after_failure"] == ["FORMATION"]  # the flight goes on
    assert out["ticks_after_failure"] >= 1.0 / out["T"]  # ... ticking on (a second of its samples)
    assert out["armed_after_land"] == [False] * 4
    r = read_record(out["path"])  # what reached the disk before it filled is readable
    assert r.truncated and len(r.ticks) > 10


@pytest.mark.slow
def test_a_file_size_limit_in_flight_stops_the_record_and_the_formation_flies_on_and_lands(tmp_path):
    """No mount needed: RLIMIT_FSIZE in a subprocess (CPython ignores SIGXFSZ, so a write past it is EFBIG)."""
    script = FLY + textwrap.dedent(f'''
        import resource
        resource.setrlimit(resource.RLIMIT_FSIZE, (160 * 1024, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
        print("RESULT " + json.dumps(asyncio.run(asyncio.wait_for(fly({str(tmp_path)!r}), 120))))
    ''')
    r = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-3000:]
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
    assert line, r.stdout[-2000:] + r.stderr[-2000:]
    check_flight(json.loads(line[0][len("RESULT "):]), errno.EFBIG)
