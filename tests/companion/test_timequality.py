"""The system clock's quality: chronyc -c tracking parsed and run (a real fake chronyc), adjtimex, the monitor."""

import asyncio
import logging
import sys
import time

import pytest

from companion.config import ConfigError, parse_config_text
from companion.timequality import (STA_NANO, STA_UNSYNC, TimeQuality, TimeQualityMonitor, Timex,
                                   parse_chrony_tracking, poll_time_quality, read_adjtimex, read_time_quality,
                                   timex_quality)

# chronyc -c tracking as chrony 4 prints it: synced to the ground station (System time 0.000123 s slow)
SYNCED = ("C0A80164,192.168.1.100,9,1718000000.123456789,0.000123000,-0.000004101,0.000052113,"
          "-3.218,-0.001,0.052,0.003000000,0.000500000,16.2,Normal\n")
# chronyd running, no source reached yet
UNSYNCED = ("00000000,,0,0.000000000,0.000000000,0.000000000,0.000000000,0.000,0.000,0.000,"
            "1.000000000,1.000000000,0.0,Not synchronised\n")


def _line(**fields) -> str:
    names = ["ref", "name", "stratum", "reftime", "system", "last", "rms", "freq", "resid", "skew", "delay",
             "dispersion", "interval", "leap"]
    values = dict(zip(names, SYNCED.strip().split(",")))
    values.update({k: str(v) for k, v in fields.items()})
    return ",".join(values[n] for n in names) + "\n"


def _chronyc(tmp_path, body: str):
    script = tmp_path / "chronyc"
    script.write_text("#!/bin/sh\n" + body)
    script.chmod(0o755)
    return str(script)


def _q(synced, offset=None, bound=None, source="chrony"):
    return TimeQuality(source, synced, offset, bound, f"{source}: test reading")


def _monitor(method, *readings, bound=0.02):
    readings = list(readings)
    return TimeQualityMonitor(method, bound, period_s=0.01, reader=lambda m: readings.pop(0))


def _bad_after_one_reading(method, reading, bound=0.02):
    mon = _monitor(method, reading, bound=bound)
    asyncio.run(mon.refresh())
    return mon.bad()


# ------------------------------------------------------------------ parsing


def test_a_synced_chrony_line_gives_offset_bound_and_reference():
    q = parse_chrony_tracking(SYNCED)
    assert (q.source, q.synced) == ("chrony", True)
    assert q.offset_s == pytest.approx(-0.000123)
    assert q.detail == "chrony: synced to 192.168.1.100 (stratum 9), offset -0.000123 s, bound 0.0021 s"


def test_chronys_positive_system_time_is_a_slow_clock_so_a_negative_offset():
    # chronyc prints a positive current_correction as "seconds slow of NTP time"
    assert parse_chrony_tracking(_line(system="0.004")).offset_s == pytest.approx(-0.004)
    assert parse_chrony_tracking(_line(system="-0.004")).offset_s == pytest.approx(+0.004)


def test_the_chrony_error_bound_is_offset_plus_dispersion_plus_half_the_delay():
    q = parse_chrony_tracking(_line(system="-0.001", delay="0.010", dispersion="0.002"))
    assert q.error_bound_s == pytest.approx(0.001 + 0.002 + 0.005)


def test_a_not_synchronised_chrony_line_is_unsynced_without_numbers():
    q = parse_chrony_tracking(UNSYNCED)
    assert (q.synced, q.offset_s, q.error_bound_s) == (False, None, None)
    assert "not synchronised" in q.detail and "Not synchronised" in q.detail


@pytest.mark.parametrize("fields", [{"ref": "00000000"}, {"stratum": 0}, {"stratum": 16},
                                    {"leap": "Not synchronised"}], ids=["refid0", "stratum0", "stratum16", "leap"])
def test_any_unsynchronised_sign_makes_the_line_unsynced(fields):
    assert parse_chrony_tracking(_line(**fields)).synced is False


def test_chronyds_local_reference_is_not_synchronised():
    q = parse_chrony_tracking(_line(ref="7F7F0101", name="", stratum=8, system="0.0"))
    assert q.synced is False and "'local' directive" in q.detail


def test_a_leap_second_announced_is_still_synced():
    q = parse_chrony_tracking(_line(leap="Insert second"))
    assert q.synced is True and "leap status Insert second" in q.detail


def test_a_field_that_is_not_a_number_raises_naming_it():
    with pytest.raises(ValueError, match=r"field 5 \(system time\) is not a number: 'slow'"):
        parse_chrony_tracking(_line(system="slow"))


def test_a_line_with_the_wrong_field_count_raises_saying_how_many():
    with pytest.raises(ValueError, match="expected 14 comma-separated fields.*got 3"):
        parse_chrony_tracking("C0A80164,192.168.1.100,9\n")


def test_an_unknown_leap_status_raises_naming_the_field():
    with pytest.raises(ValueError, match=r"field 14 \(leap status\)"):
        parse_chrony_tracking(_line(leap="Invalid"))


def test_empty_chronyc_output_raises():
    with pytest.raises(ValueError, match="no output"):
        parse_chrony_tracking("\n")


# ------------------------------------------------------- chronyc, a real process


def test_a_chronyc_printing_tracking_gives_its_reading(tmp_path):
    chronyc = _chronyc(tmp_path, f'[ "$1 $2" = "-c tracking" ] || exit 3\nprintf "%s" "{SYNCED.strip()}"\n')
    q = read_time_quality("chrony", chronyc=chronyc)
    assert q.synced is True and q.offset_s == pytest.approx(-0.000123)


def test_chronyc_that_cannot_talk_to_chronyd_is_unknown_saying_so(tmp_path):
    chronyc = _chronyc(tmp_path, 'echo "506 Cannot talk to daemon"\nexit 1\n')
    q = read_time_quality("chrony", chronyc=chronyc)
    assert (q.source, q.synced) == ("chrony", None)
    assert q.detail == "chrony: chronyd not running or not reachable (chronyc: 506 Cannot talk to daemon)"


def test_chronyc_that_hangs_is_unknown_after_the_timeout(tmp_path):
    chronyc = _chronyc(tmp_path, "exec sleep 10\n")
    t0 = time.monotonic()
    q = read_time_quality("chrony", chronyc=chronyc, timeout=0.3)
    assert time.monotonic() - t0 >= 0.3  # it gave chronyc its timeout (waiting the 10 s out gives no such detail)
    assert q.synced is None and "did not answer within 0.3 s" in q.detail


def test_a_missing_chronyc_is_unknown_saying_not_found(tmp_path):
    q = read_time_quality("chrony", chronyc=str(tmp_path / "chronyc"))
    assert q.synced is None and q.detail.endswith("not found")


def test_chronyc_output_that_does_not_parse_is_unknown_with_the_reason(tmp_path):
    q = read_time_quality("chrony", chronyc=_chronyc(tmp_path, 'echo "hello"\n'))
    assert q.synced is None and "expected 14 comma-separated fields" in q.detail


def test_auto_uses_chronyc_when_it_is_there(tmp_path):
    chronyc = _chronyc(tmp_path, f'printf "%s" "{SYNCED.strip()}"\n')
    assert read_time_quality("auto", chronyc=chronyc).source == "chrony"


def test_auto_without_chronyc_falls_back_to_adjtimex(tmp_path):
    q = read_time_quality("auto", chronyc=str(tmp_path / "no-chronyc"))
    assert q.source in ("adjtimex", "none") and q.detail.startswith("adjtimex")


def test_off_reads_nothing():
    assert read_time_quality("off") == TimeQuality("none", None, None, None, "time sync check off")


def test_poll_time_quality_leaves_the_event_loop_running(tmp_path):
    chronyc = _chronyc(tmp_path, f'sleep 0.4\nprintf "%s" "{SYNCED.strip()}"\n')

    async def main():
        ticks = 0

        async def ticker():
            nonlocal ticks
            while True:
                await asyncio.sleep(0.01)
                ticks += 1

        t = asyncio.create_task(ticker())
        q = await poll_time_quality("chrony", chronyc=chronyc)
        t.cancel()
        return q, ticks

    q, ticks = asyncio.run(main())
    assert q.synced is True and ticks >= 10


# ----------------------------------------------------------------- adjtimex


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="adjtimex is Linux's")
def test_adjtimex_reads_this_machine_without_raising():
    q = read_adjtimex()
    assert isinstance(q, TimeQuality) and q.detail.startswith("adjtimex")
    if q.source == "adjtimex":  # the call may be refused (a sandbox): then source "none"
        assert isinstance(q.synced, bool) and q.error_bound_s is not None


def test_timex_is_the_64_bit_struct_timex_size():
    if Timex.__dict__["offset"].size == 8:
        assert Timex.__dict__["offset"].offset == 8 and Timex.__dict__["maxerror"].offset == 24
        assert Timex.__dict__["status"].offset == 40 and Timex.__dict__["tai"].offset == 160
        assert len(bytes(Timex())) == 208


def test_the_kernel_offset_is_microseconds_or_nanoseconds_with_sta_nano_and_positive_means_slow():
    assert timex_quality(0, Timex(offset=1500, maxerror=2000)).offset_s == pytest.approx(-0.0015)
    q = timex_quality(0, Timex(offset=-1500, status=STA_NANO, maxerror=2000))
    assert q.offset_s == pytest.approx(1.5e-6) and q.error_bound_s == pytest.approx(0.002) and q.synced


def test_sta_unsync_or_time_error_is_not_synchronised():
    assert timex_quality(0, Timex(status=STA_UNSYNC)).synced is False
    assert timex_quality(5, Timex()).synced is False


# ------------------------------------------------------------------ monitor


def test_monitor_not_synchronised_is_bad():
    assert _bad_after_one_reading("auto", _q(False)) == "chrony: not synchronised"


def test_monitor_offset_beyond_the_bound_is_bad_with_the_numbers():
    assert _bad_after_one_reading("auto", _q(True, 0.0312, 0.033)) == \
        "chrony: offset +0.0312 s beyond safety.clock_offset_max 0.02 s"


def test_monitor_chrony_error_bound_beyond_the_bound_is_bad():
    assert _bad_after_one_reading("chrony", _q(True, 0.001, 0.0412)) == \
        "chrony: error bound 0.0412 s beyond safety.clock_offset_max 0.02 s"


def test_monitor_good_reading_is_not_bad():
    assert _bad_after_one_reading("chrony", _q(True, -0.0001, 0.002)) is None


def test_monitor_unknown_is_not_bad_with_auto():
    assert _bad_after_one_reading("auto", _q(None)) is None


def test_monitor_unknown_is_bad_when_chrony_was_named():
    assert _bad_after_one_reading("chrony", _q(None)).startswith("chrony: clock state unknown")


def test_monitor_auto_does_not_refuse_on_what_adjtimex_says():
    assert _bad_after_one_reading("auto", _q(False, source="adjtimex")) is None


def test_monitor_adjtimex_named_refuses_unsynced_but_not_on_maxerror():
    assert _bad_after_one_reading("adjtimex", _q(False, source="adjtimex")) == "adjtimex: not synchronised"
    assert _bad_after_one_reading("adjtimex", _q(True, 0.0001, 0.5, source="adjtimex")) is None


def test_monitor_off_is_never_bad():
    assert _bad_after_one_reading("off", _q(False)) is None


def test_monitor_before_any_reading_is_not_bad():
    assert TimeQualityMonitor("chrony", 0.02).bad() is None


def test_monitor_warns_once_when_bad_and_says_when_good_again(caplog):
    mon = _monitor("auto", _q(True, 0.0, 0.001), _q(False), _q(False), _q(True, 0.0, 0.001))
    with caplog.at_level(logging.INFO, logger="companion"):
        for _ in range(4):
            asyncio.run(mon.refresh())
    got = [(r.levelname, r.getMessage()) for r in caplog.records if r.name == "companion"]
    assert [lvl for lvl, _ in got] == ["INFO", "WARNING", "INFO"]
    assert "not synchronised" in got[1][1] and "good again" in got[2][1]


def test_monitor_logs_unknown_once_at_info(caplog):
    mon = _monitor("auto", _q(None), _q(None), _q(None))
    with caplog.at_level(logging.INFO, logger="companion"):
        for _ in range(3):
            asyncio.run(mon.refresh())
    got = [r for r in caplog.records if r.name == "companion"]
    assert len(got) == 1 and got[0].levelname == "INFO" and "unknown" in got[0].getMessage()


def test_monitor_run_refreshes_every_period_and_survives_a_failing_reader():
    calls = []

    def reader(method):
        calls.append(method)
        if len(calls) == 2:
            raise RuntimeError("boom")
        return _q(True, 0.0, 0.001)

    mon = TimeQualityMonitor("chrony", 0.02, period_s=0.02, reader=reader)

    async def main():
        task = asyncio.create_task(mon.run())
        deadline = time.monotonic() + 10  # every 0.02 s: only a monitor that stopped takes that long
        while len(calls) < 4 and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        task.cancel()

    asyncio.run(main())
    assert len(calls) >= 4 and set(calls) == {"chrony"}  # refreshed on after the reader that raised
    assert mon.latest.synced is True


def test_monitor_rejects_an_unknown_method():
    with pytest.raises(ValueError, match="unknown method 'ntp'"):
        TimeQualityMonitor("ntp", 0.02)


# ------------------------------------------------------------------- config


def test_clock_sync_check_defaults_to_auto(paper_yaml):
    assert parse_config_text(paper_yaml).safety.clock_sync_check == "auto"


def test_clock_sync_check_bare_off_in_yaml_means_off(paper_yaml):
    text = paper_yaml.replace("\nsafety:", "\nsafety:\n  clock_sync_check: off", 1)
    assert parse_config_text(text).safety.clock_sync_check == "off"


def test_clock_sync_check_unknown_value_is_a_config_error_naming_the_choices(paper_yaml):
    text = paper_yaml.replace("\nsafety:", "\nsafety:\n  clock_sync_check: ntp", 1)
    with pytest.raises(ConfigError) as exc:
        parse_config_text(text, "swarm.yaml")
    (line,) = exc.value.lines
    assert line.startswith("swarm.yaml:") and "safety.clock_sync_check:" in line
    assert "'auto', 'chrony', 'adjtimex' or 'off'" in line and "'ntp'" in line
