"""Tests for companion.logsetup: journald and plain stderr formats."""

from __future__ import annotations

import logging
import os
import re
import tempfile
from collections.abc import Iterator

import pytest

from companion.logsetup import setup_logging, syslog_priority

PLAIN = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z (?P<level>[A-Z]+) (?P<tag>\S+): (?P<msg>.*)$")


@pytest.fixture(autouse=True)
def restore_root_logger() -> Iterator[None]:
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for h in list(root.handlers):
        if h not in handlers:
            root.removeHandler(h)
    root.setLevel(level)


@pytest.fixture
def journal(monkeypatch):
    monkeypatch.setenv("JOURNAL_STREAM", "8:12345")


@pytest.fixture
def no_journal(monkeypatch):
    monkeypatch.delenv("JOURNAL_STREAM", raising=False)


def stderr_lines(capsys) -> list[str]:
    return capsys.readouterr().err.splitlines()


def test_plain_form_has_utc_timestamp_level_and_agent_tag(no_journal, capsys):
    setup_logging("info", agent_id=3)
    logging.getLogger("companion").info("hello %s", "swarm")
    (line,) = stderr_lines(capsys)
    m = PLAIN.match(line)
    assert m and m.group("level", "tag", "msg") == ("INFO", "companion[3]", "hello swarm")


def test_plain_form_without_agent_id_has_bare_tag(no_journal, capsys):
    setup_logging("info", agent_id=None)
    logging.getLogger("companion").warning("ground station")
    (line,) = stderr_lines(capsys)
    assert line.endswith(" WARNING companion: ground station")


def test_journal_form_has_priority_prefix_and_no_timestamp(journal, capsys):
    setup_logging("info", agent_id=3)
    logging.getLogger("companion").info("hello")
    assert stderr_lines(capsys) == ["<6>companion[3]: hello"]


@pytest.mark.parametrize(
    ("method", "prefix"),
    [("debug", "<7>"), ("info", "<6>"), ("warning", "<4>"), ("error", "<3>"), ("critical", "<2>")],
)
def test_journal_priority_matches_level(journal, capsys, method, prefix):
    setup_logging("debug", agent_id=1)
    getattr(logging.getLogger("companion"), method)("x")
    assert stderr_lines(capsys) == [f"{prefix}companion[1]: x"]


def test_journal_form_prefixes_every_traceback_line(journal, capsys):
    setup_logging("info", agent_id=2)
    try:
        raise RuntimeError("boom")
    except RuntimeError:
        logging.getLogger("companion").exception("tick failed")
    lines = stderr_lines(capsys)
    assert lines[0] == "<3>companion[2]: tick failed"
    assert len(lines) > 2 and all(line.startswith("<3>") for line in lines)
    assert lines[-1] == "<3>RuntimeError: boom"


def test_module_logger_name_is_the_tag(journal, capsys):
    setup_logging("info", agent_id=4)
    logging.getLogger("companion.wire").info("drop")
    assert stderr_lines(capsys) == ["<6>companion.wire[4]: drop"]


def test_messages_below_level_are_suppressed(no_journal, capsys):
    setup_logging("warning", agent_id=1)
    logging.getLogger("companion").info("quiet")
    assert stderr_lines(capsys) == []


def test_repeated_setup_replaces_its_handler(journal, capsys):
    setup_logging("info", agent_id=1)
    setup_logging("info", agent_id=2)
    logging.getLogger("companion").info("once")
    assert stderr_lines(capsys) == ["<6>companion[2]: once"]


def test_unknown_level_is_rejected():
    with pytest.raises(ValueError):
        setup_logging("loud", agent_id=None)


def test_level_name_is_case_insensitive_and_accepts_warn(no_journal):
    setup_logging("WARN", agent_id=None)
    assert logging.getLogger().level == logging.WARNING


def test_journal_stream_naming_another_file_falls_back_to_plain():
    with tempfile.TemporaryFile("w+") as f:
        setup_logging("info", agent_id=1, stream=f, environ={"JOURNAL_STREAM": "1:1"})
        logging.getLogger("companion").info("redirected")
        f.seek(0)
        assert PLAIN.match(f.read().rstrip("\n"))


def test_journal_stream_matching_the_fd_uses_journal_form():
    with tempfile.TemporaryFile("w+") as f:
        st = os.fstat(f.fileno())
        setup_logging("info", agent_id=1, stream=f, environ={"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"})
        logging.getLogger("companion").info("journal")
        f.seek(0)
        assert f.read() == "<6>companion[1]: journal\n"


def test_syslog_priority_for_custom_level_rounds_down_to_known_level():
    assert syslog_priority(logging.INFO + 5) == 6 and syslog_priority(5) == 7


def test_throttle_logs_once_per_period_and_counts_what_it_held_back(caplog):
    import logging

    from companion.logsetup import Throttle

    t = [0.0]
    th = Throttle(5.0, clock=lambda: t[0])
    logger = logging.getLogger("companion.test_throttle")
    with caplog.at_level("WARNING", logger="companion.test_throttle"):
        logged = [th.log(logger, logging.WARNING, "k", "bad %d", i) for i in range(1000)]
        t[0] = 5.0
        th.log(logger, logging.WARNING, "k", "bad %d", 1000)
        th.log(logger, logging.WARNING, "other", "other kind")
    assert sum(logged) == 1
    lines = [r.getMessage() for r in caplog.records]
    assert lines == ["bad 0", "bad 1000 (999 more like it in the previous 5 s not logged)", "other kind"]


def _drop_lines(caplog):
    return [r.getMessage() for r in caplog.records if r.name == "companion.test_droplog"]


def test_drop_log_logs_the_first_drop_of_a_reason_at_once_with_its_detail(caplog):
    from companion.logsetup import DropLog

    dl = DropLog(1.0)
    logger = logging.getLogger("companion.test_droplog")
    with caplog.at_level("WARNING", logger="companion.test_droplog"):
        assert dl.drop(logger, "CMD", "range", 10.0, "command dropped: %s", "range: bad slot") is True
    assert _drop_lines(caplog) == ["command dropped: range: bad slot"]


def test_drop_log_sums_a_flood_into_one_summary_per_period(caplog):
    from companion.logsetup import DropLog

    dl = DropLog(1.0)
    logger = logging.getLogger("companion.test_droplog")
    with caplog.at_level("WARNING", logger="companion.test_droplog"):
        for i in range(3000):  # 1000 a second for 3 s, two reasons
            t = 10.0 + i * 0.001
            dl.drop(logger, "STATE", "implausible_jump" if i % 30 else "rate_limited", t, "first %s", i)
    lines = _drop_lines(caplog)
    assert lines[:2] == ["first 0", "first 1"]  # each reason's first line
    summaries = lines[2:]
    assert len(summaries) == 2  # at 11.0 and 12.0; what came after 12.0 waits for the next drop or flush
    assert summaries[0] == "dropped 1000 STATE samples in the last 1.0 s: implausible_jump 967, rate_limited 33"
    assert all(s.startswith("dropped 1000 STATE samples in the last 1.0 s: ") for s in summaries[1:])


def test_drop_log_flush_logs_the_summary_of_a_flood_that_stopped(caplog):
    from companion.logsetup import DropLog

    dl = DropLog(1.0)
    logger = logging.getLogger("companion.test_droplog")
    with caplog.at_level("WARNING", logger="companion.test_droplog"):
        for i in range(5):
            dl.drop(logger, "STATE", "duplicate", 10.0 + 0.1 * i, "dup %d", i)
        dl.flush(logger, 10.9)  # the window is not a period old yet
        n_before = len(_drop_lines(caplog))
        dl.flush(logger, 11.0)
        dl.flush(logger, 12.0)  # nothing new
        dl.drop(logger, "STATE", "duplicate", 13.5, "dup %d", 99)  # quiet for a period: logged at once again
    lines = _drop_lines(caplog)
    assert n_before == 1
    assert lines == ["dup 0", "dropped 4 STATE samples in the last 1.0 s: duplicate 4", "dup 99"]


def test_drop_log_force_flushes_a_young_window(caplog):
    from companion.logsetup import DropLog

    dl = DropLog(1.0)
    logger = logging.getLogger("companion.test_droplog")
    with caplog.at_level("WARNING", logger="companion.test_droplog"):
        dl.drop(logger, "CMD", "magic", 10.0, "first")
        dl.drop(logger, "CMD", "magic", 10.2, "second")
        dl.flush(logger, 10.3, force=True)  # e.g. when the daemon closes
    assert _drop_lines(caplog) == ["first", "dropped 1 CMD sample in the last 0.3 s: magic 1"]
