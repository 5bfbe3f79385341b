"""deploy/verify-arm64.sh: its syntax, and its refusals before any real work (no emulation here).

The script itself (a Debian arm64 root under qemu-user, install-drone.sh in it, the daemon for 10 s)
takes many minutes and is run by hand: docs/deploy.md, "arm64, verified under emulation".
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "deploy" / "verify-arm64.sh"
BASH = shutil.which("bash")

pytestmark = pytest.mark.skipif(BASH is None, reason="needs bash")


def run(cmd: list[str], env: dict[str, str] | None = None, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=env, cwd=cwd)


def test_syntax():
    p = run([BASH, "-n", str(SCRIPT)])
    assert p.returncode == 0, p.stderr


def test_strict_mode_and_executable():
    text = SCRIPT.read_text()
    assert text.startswith("#!/usr/bin/env bash\n")
    assert "set -euo pipefail" in text
    assert os.access(SCRIPT, os.X_OK)


def test_help_prints_usage():
    p = run([BASH, str(SCRIPT), "--help"])
    assert p.returncode == 0
    assert "usage:" in p.stderr and "WORKDIR" in p.stderr


def test_too_many_arguments_is_a_usage_error():
    p = run([BASH, str(SCRIPT), "a", "b"])
    assert p.returncode == 2
    assert "usage:" in p.stderr


def _as_nobody() -> list[str] | None:
    """A prefix that runs a command as an unprivileged user, or None when this process is not root."""
    if os.geteuid() != 0:
        return []
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        return None
    return [setpriv, "--reuid=65534", "--regid=65534", "--clear-groups"]


def test_refuses_without_root(tmp_path):
    prefix = _as_nobody()
    if prefix is None:
        pytest.skip("running as root without setpriv: cannot drop to an unprivileged user")
    work = tmp_path / "root-here"
    # the script on standard input: the unprivileged user need not reach the checkout or pytest's tmp folder
    p = subprocess.run([*prefix, BASH, "-s", "--", str(work)], input=SCRIPT.read_text(), capture_output=True,
                       text=True, timeout=60, cwd="/")
    assert p.returncode != 0
    assert "must run as root" in p.stderr
    assert "usage:" in p.stderr
    assert not work.exists()  # refused before touching anything


def _path_without(tmp_path: Path, missing: set[str]) -> str:
    """A PATH of one folder with symlinks to the basic tools, none of ``missing`` and no apt-get."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    tools = ["bash", "env", "id", "dirname", "pwd", "cat", "grep", "sed", "awk", "tr", "head", "mkdir", "ls",
             "chroot", "mount", "umount", "tar", "cp", "rm", "uname", "date", "tail", "modprobe", "mountpoint",
             "qemu-aarch64-static", "update-binfmts", "debootstrap", "apt-get"]
    for t in tools:
        if t in missing or t == "apt-get":
            continue
        found = shutil.which(t)
        if found:
            (bin_dir / t).symlink_to(found)
    return str(bin_dir)


@pytest.mark.skipif(os.geteuid() != 0, reason="the debootstrap check comes after the root check")
def test_missing_debootstrap_is_a_clear_error(tmp_path):
    env = {"PATH": _path_without(tmp_path, {"debootstrap"}), "HOME": str(tmp_path)}
    work = tmp_path / "root-here"
    p = run([BASH, str(SCRIPT), str(work)], env=env, cwd=tmp_path)
    assert p.returncode != 0
    assert "debootstrap" in p.stderr and "missing" in p.stderr
    assert "apt-get install debootstrap qemu-user-static binfmt-support" in p.stderr
    assert not work.exists()  # refused before any mount, download or root


@pytest.mark.skipif(os.geteuid() != 0, reason="the debootstrap check comes after the root check")
def test_no_install_refuses_even_with_apt_get(tmp_path):
    """VERIFY_ARM64_INSTALL=0: a missing tool is an error, never an apt-get install."""
    bin_dir = Path(_path_without(tmp_path, {"debootstrap"}))
    marker = tmp_path / "apt-get-ran"
    fake = bin_dir / "apt-get"
    fake.write_text(f"#!/bin/sh\ntouch {marker}\nexit 1\n")
    fake.chmod(0o755)
    env = {"PATH": str(bin_dir), "HOME": str(tmp_path), "VERIFY_ARM64_INSTALL": "0"}
    p = run([BASH, str(SCRIPT), str(tmp_path / "root-here")], env=env, cwd=tmp_path)
    assert p.returncode != 0
    assert "missing debootstrap" in p.stderr
    assert not marker.exists()


def test_bad_source_mode_is_refused(tmp_path):
    if os.geteuid() != 0:
        pytest.skip("the source check comes after the root check")
    env = {**os.environ, "VERIFY_ARM64_SOURCE": "somewhere"}
    p = run([BASH, str(SCRIPT), str(tmp_path / "root-here")], env=env, cwd=tmp_path)
    assert p.returncode != 0
    assert "VERIFY_ARM64_SOURCE" in p.stderr
    assert not (tmp_path / "root-here").exists()
