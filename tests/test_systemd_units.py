"""The systemd units in systemd/: hardened (docs/deploy.md), `systemd-analyze verify` clean and
`systemd-analyze security` exposure <= 2.5. The static checks always run; the systemd-analyze ones
run where it is installed (Debian's `systemd` package provides it without running systemd) and
skip otherwise."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

UNITS = Path(__file__).resolve().parents[1] / "systemd"
DAEMON, ROUTER, BRIDGE = "companion@.service", "companion-router.service", "companion-mocap-bridge.service"
VIEW = "companion-liveview.service"
ALL = (DAEMON, ROUTER, BRIDGE, VIEW)
MAX_EXPOSURE = 2.5
ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed")


def settings(name: str) -> dict[str, list[str]]:
    """Key -> every value it is given in [Service] (comments and other sections left out)."""
    out: dict[str, list[str]] = {}
    section = None
    for line in (UNITS / name).read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line
            continue
        if section == "[Service]":
            key, _, value = line.partition("=")
            out.setdefault(key.strip(), []).append(value.strip())
    return out


def installed_copy(name: str, tmp_path: Path, instance: str = "3") -> Path:
    """The unit with ExecStart pointing at a binary that exists here (verify checks it), saved under
    tmp_path; the template as an instance (verify refuses a bare template name)."""
    text = (UNITS / name).read_text()
    text = re.sub(r"^ExecStart=/opt/companion/venv/bin/\S+", f"ExecStart={sys.executable}", text, flags=re.M)
    assert f"ExecStart={sys.executable}" in text
    out = tmp_path / name.replace("@.", f"@{instance}.")
    out.write_text(text)
    return out


# --------------------------------------------------------------------------- static: always

@pytest.mark.parametrize("name", ALL)
def test_every_unit_is_sandboxed(name):
    s = settings(name)
    for key, want in {"NoNewPrivileges": "yes", "ProtectSystem": "strict", "ProtectHome": "yes",
                      "PrivateTmp": "yes", "ProtectKernelTunables": "yes", "ProtectKernelModules": "yes",
                      "ProtectKernelLogs": "yes", "ProtectControlGroups": "yes", "LockPersonality": "yes",
                      "SystemCallFilter": "@system-service", "SystemCallErrorNumber": "EPERM",
                      "RestrictAddressFamilies": "AF_INET AF_INET6 AF_UNIX AF_NETLINK"}.items():
        assert want in s.get(key, []), (name, key, s.get(key))
    assert s["User"] == ["companion"]
    assert "ReadWritePaths" not in s  # the state directory is the only writable place
    if "WorkingDirectory" in s:
        assert s["WorkingDirectory"] == ["/var/lib/companion"] and s["StateDirectory"] == ["companion"]


def test_the_daemon_reaches_the_serial_port_and_real_time_priority_and_nothing_more():
    s = settings(DAEMON)
    assert s["SupplementaryGroups"] == ["dialout"]
    assert s["AmbientCapabilities"] == ["CAP_SYS_NICE"] and s["CapabilityBoundingSet"] == ["CAP_SYS_NICE"]
    assert s["CPUSchedulingPolicy"] == ["fifo"] and 1 <= int(s["CPUSchedulingPriority"][0]) <= 49
    assert "RestrictRealtime" not in s  # it would forbid SCHED_FIFO
    assert "PrivateUsers" not in s  # CAP_SYS_NICE inside a user namespace would not count
    assert s["PrivateDevices"] == ["no"] and s["DevicePolicy"] == ["closed"]
    assert {"char-ttyAMA rw", "char-ttyS rw", "char-ttyACM rw", "char-ttyUSB rw"} <= set(s["DeviceAllow"])
    assert s["MemoryDenyWriteExecute"] == ["yes"]
    assert s["Restart"] == ["on-failure"] and s["Type"] == ["notify"] and s["WatchdogSec"] == ["2"]


def test_the_daemon_unit_says_a_restart_lands_on_an_airborne_vehicle_which_it_then_holds():
    text = (UNITS / DAEMON).read_text()
    comment = text[:text.index("\nRestart=on-failure")].rsplit("WatchdogSec=2", 1)[1]
    assert "AIRBORNE" in comment and "connected in the air" in comment and "Hold" in comment


@pytest.mark.parametrize("name", (ROUTER, BRIDGE, VIEW))
def test_the_ground_units_keep_no_capability_and_no_device(name):
    s = settings(name)
    assert s["CapabilityBoundingSet"] == [""] and s["AmbientCapabilities"] == [""]
    assert s["PrivateDevices"] == ["yes"] and s["PrivateUsers"] == ["yes"] and s["RestrictRealtime"] == ["yes"]
    assert "SupplementaryGroups" not in s


# --------------------------------------------------------------------------- systemd-analyze

@needs_analyze
def test_systemd_analyze_verify_is_clean(tmp_path):
    paths = [str(installed_copy(n, tmp_path)) for n in ALL]
    r = subprocess.run([ANALYZE, "verify", *paths], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "" and r.stderr.strip() == "", r.stdout + r.stderr


@needs_analyze
def test_systemd_analyze_verify_would_catch_a_broken_unit(tmp_path):
    p = installed_copy(ROUTER, tmp_path)
    p.write_text(p.read_text().replace("ProtectSystem=strict", "ProtectSystem=very"))
    r = subprocess.run([ANALYZE, "verify", str(p)], capture_output=True, text=True, timeout=60)
    assert "protect system value" in (r.stdout + r.stderr).lower()  # what the clean check above refuses


def offline_security_supported() -> bool:
    r = subprocess.run([ANALYZE, "security", "--help"], capture_output=True, text=True, timeout=30)
    return "--offline" in r.stdout + r.stderr


def exposure(path: Path) -> float:
    r = subprocess.run([ANALYZE, "security", "--offline=yes", "--no-pager", str(path)],
                       capture_output=True, text=True, timeout=60)
    m = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?)", r.stdout + r.stderr)
    assert m, r.stdout + r.stderr
    return float(m.group(1))


@needs_analyze
@pytest.mark.parametrize("name", ALL)
def test_systemd_analyze_security_exposure_is_at_most_2_5(name, tmp_path):
    if not offline_security_supported():
        pytest.skip("this systemd-analyze has no `security --offline` (systemd < 250)")
    path = UNITS / name  # the unit as shipped: security --offline does not need the binary
    assert exposure(path) <= MAX_EXPOSURE, name
    r = subprocess.run([ANALYZE, "security", "--offline=yes", f"--threshold={int(MAX_EXPOSURE * 10)}",
                        "--no-pager", str(path)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout[-2000:]
