#!/usr/bin/env bash
# Prove the drone install on arm64 without a Pi: build a Debian bookworm arm64 root,
# run deploy/install-drone.sh in it under qemu-user emulation, then run the drone's
# commands there (config check, stability check, the daemon on the sim vehicle for 10 s)
# and report the install size, the import time, the tick cost and which
# dependencies came as aarch64 wheels. Every timing is an emulated upper bound,
# not a Pi figure. docs/deploy.md, "arm64, verified under emulation".
#
#   sudo deploy/verify-arm64.sh [WORKDIR]        (WORKDIR: the arm64 root, default ./arm64-root)
#
# Idempotent: an existing root in WORKDIR is reused (a half-built one is finished).
# Environment:
#   DEBIAN_MIRROR         Debian mirror for debootstrap (default: the host's apt mirror when the
#                         host is Debian, else http://deb.debian.org/debian)
#   VERIFY_ARM64_SOURCE   tree (default: the working tree, as install-drone.sh installs it) or
#                         head (git archive HEAD)
#   VERIFY_ARM64_SECONDS  how long the daemon ticks once it is CONNECTED (default 10)
#   VERIFY_ARM64_STARTUP  the most its start-up may take under emulation (default 180 s)
#   VERIFY_ARM64_INSTALL  0: do not apt-get install missing host tools, fail instead
# The host's package configuration is copied into the root at run time (apt sources,
# apt's Acquire settings, /etc/pip.conf, /etc/xdg/pip, PIP_* and proxy variables, local
# CA certificates) so that apt and pip inside reach what the host reaches.
set -euo pipefail

prog=verify-arm64
usage() {
    cat >&2 <<EOF
usage: sudo $0 [WORKDIR]
  builds (or reuses) a Debian bookworm arm64 root in WORKDIR (default ./arm64-root),
  installs companion in it with deploy/install-drone.sh under qemu-user emulation
  and reports size, import time, tick cost and aarch64 wheels (emulated upper bounds).
EOF
}
die() { echo "$prog: error: $*" >&2; exit 1; }
say() { echo "== $prog: $*"; }

case "${1:-}" in -h | --help) usage; exit 0 ;; esac
[ $# -le 1 ] || { usage; exit 2; }
if [ "$(id -u)" -ne 0 ]; then
    usage
    die "must run as root (debootstrap, chroot and mounts need it): sudo $0 ${1:-}"
fi

src=$(cd "$(dirname "$0")/.." && pwd)
root=${1:-./arm64-root}
seconds=${VERIFY_ARM64_SECONDS:-10}
source_mode=${VERIFY_ARM64_SOURCE:-tree}
case "$source_mode" in tree | head) ;; *) die "VERIFY_ARM64_SOURCE must be tree or head, not '$source_mode'" ;; esac
suite=bookworm
t_start=$SECONDS
t_stage2=reused

# --- host tools ---------------------------------------------------------------------
need_pkgs=()
command -v debootstrap >/dev/null 2>&1 || need_pkgs+=(debootstrap)
command -v qemu-aarch64-static >/dev/null 2>&1 || need_pkgs+=(qemu-user-static)
command -v update-binfmts >/dev/null 2>&1 || need_pkgs+=(binfmt-support)
if [ ${#need_pkgs[@]} -gt 0 ]; then
    if [ "${VERIFY_ARM64_INSTALL:-1}" = 0 ] || ! command -v apt-get >/dev/null 2>&1; then
        die "missing ${need_pkgs[*]} (Debian packages: debootstrap qemu-user-static binfmt-support);" \
            "install them (apt-get install debootstrap qemu-user-static binfmt-support) and run again"
    fi
    say "installing ${need_pkgs[*]} on the host"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq debootstrap qemu-user-static binfmt-support >/dev/null
    for t in debootstrap qemu-aarch64-static update-binfmts; do
        command -v "$t" >/dev/null 2>&1 || die "$t still missing after apt-get install"
    done
fi
for t in chroot mount umount tar; do command -v "$t" >/dev/null 2>&1 || die "$t not found"; done
qemu=$(command -v qemu-aarch64-static)

# --- binfmt_misc: aarch64 programs must start aarch64 programs (dpkg, pip, sh) -----------
binfmt=/proc/sys/fs/binfmt_misc
binfmt_fail() {
    die "aarch64 binaries do not run through qemu here: $1." \
        "debootstrap's second stage, dpkg and pip start aarch64 programs from aarch64 programs, and" \
        "qemu-aarch64-static run by hand (qemu-aarch64-static -L ROOT ROOT/bin/sh) cannot follow such an" \
        "exec, so this needs binfmt_misc: modprobe binfmt_misc; mount -t binfmt_misc binfmt_misc $binfmt;" \
        "update-binfmts --enable qemu-aarch64 (in a container: on the host, with the F flag)"
}
if [ ! -e "$binfmt/register" ]; then
    mount -t binfmt_misc binfmt_misc "$binfmt" 2>/dev/null ||
        { modprobe binfmt_misc 2>/dev/null && mount -t binfmt_misc binfmt_misc "$binfmt" 2>/dev/null; } ||
        binfmt_fail "binfmt_misc is not mounted and cannot be mounted on $binfmt"
fi
if [ ! -e "$binfmt/qemu-aarch64" ]; then
    update-binfmts --enable qemu-aarch64 >/dev/null 2>&1 || true
fi
if [ ! -e "$binfmt/qemu-aarch64" ]; then  # register by hand, F: the interpreter is opened now, so no copy in the root is needed
    echo ':qemu-aarch64:M::\x7fELF\x02\x01\x01\x00\x00\x00\x00\x00\x00\x00\x00\x00\x02\x00\xb7\x00:\xff\xff\xff\xff\xff\xff\xff\x00\xff\xff\xff\xff\xff\xff\xff\xff\xfe\xff\xff\xff:'"$qemu"':F' \
        >"$binfmt/register" 2>/dev/null || binfmt_fail "cannot register qemu-aarch64 in $binfmt"
fi
[ "$(cat "$binfmt/status")" = enabled ] || echo 1 >"$binfmt/status" 2>/dev/null || binfmt_fail "binfmt_misc is disabled"
grep -q '^enabled' "$binfmt/qemu-aarch64" || echo 1 >"$binfmt/qemu-aarch64" 2>/dev/null ||
    binfmt_fail "the qemu-aarch64 entry is disabled"

# --- the root -----------------------------------------------------------------------
host_mirror() {  # the host's Debian mirror, read from its apt sources (not the security one)
    grep -shE '^\s*URIs:' /etc/apt/sources.list.d/*.sources | sed -E 's/^\s*URIs:\s*//' | tr ' ' '\n'
    grep -shE '^\s*deb\s' /etc/apt/sources.list /etc/apt/sources.list.d/*.list |
        sed -E 's/^\s*deb\s+(\[[^]]*\]\s+)?//' | awk '{print $1}'
}
host_is_debian_suite() { (. /etc/os-release 2>/dev/null && [ "${ID:-}" = debian ] && [ "${VERSION_CODENAME:-}" = "$suite" ]); }
mirror=${DEBIAN_MIRROR:-}
if [ -z "$mirror" ] && grep -qs '^ID=debian' /etc/os-release; then
    mirror=$(host_mirror | grep -v -- '-security' | grep -E '^https?://' | head -n1 || true)
fi
mirror=${mirror:-http://deb.debian.org/debian}

mkdir -p "$root"
root=$(cd "$root" && pwd)
[ "$root" != / ] || die "WORKDIR must not be /"
if [ -x "$root/usr/bin/apt-get" ] && [ ! -d "$root/debootstrap" ]; then
    say "reusing the arm64 root in $root"
else
    if [ ! -d "$root/debootstrap" ]; then
        [ -z "$(ls -A "$root")" ] || die "$root is neither empty nor an arm64 root made by this script"
        say "debootstrap --foreign: Debian $suite arm64 into $root (mirror $mirror)"
        debootstrap --arch=arm64 --foreign --variant=minbase "$suite" "$root" "$mirror"
    fi
    cp "$qemu" "$root/usr/bin/qemu-aarch64-static"  # for a binfmt entry without F that looks it up in the root
    chroot "$root" /bin/true 2>/dev/null || binfmt_fail "chroot $root /bin/true fails"
    say "debootstrap --second-stage (under emulation)"
    t=$SECONDS
    chroot "$root" /debootstrap/debootstrap --second-stage
    t_stage2="$((SECONDS - t)) s"
    say "second stage took $t_stage2"
fi
cp "$qemu" "$root/usr/bin/qemu-aarch64-static"
chroot "$root" /bin/true 2>/dev/null || binfmt_fail "chroot $root /bin/true fails"
[ "$(chroot "$root" uname -m)" = aarch64 ] || die "chroot $root uname -m is not aarch64"

# --- mounts (undone at exit) --------------------------------------------------------
mounted=()
cleanup() {
    local i
    for ((i = ${#mounted[@]} - 1; i >= 0; i--)); do umount -l "${mounted[i]}" 2>/dev/null || true; done
}
trap cleanup EXIT
mnt() {  # mnt TARGET mount-args...: mount unless something is mounted there already
    local target=$1; shift
    mkdir -p "$target"
    if ! mountpoint -q "$target"; then mount "$@" "$target"; mounted+=("$target"); fi
}
mnt "$root/proc" -t proc proc
mnt "$root/sys" -t sysfs sysfs
mnt "$root/dev" --bind /dev
mnt "$root/dev/pts" --bind /dev/pts
mnt "$root/dev/shm" -t tmpfs tmpfs  # zenoh keeps files in /dev/shm

# --- the host's package configuration, copied at run time -----------------------------
cp -L /etc/resolv.conf "$root/etc/resolv.conf" 2>/dev/null || true
if host_is_debian_suite && [ -z "${DEBIAN_MIRROR:-}" ]; then  # the same suite: the host's sources as they are
    rm -f "$root/etc/apt/sources.list" "$root/etc/apt/sources.list.d/"*
    for f in /etc/apt/sources.list /etc/apt/sources.list.d/*.list /etc/apt/sources.list.d/*.sources; do
        [ -f "$f" ] && cp "$f" "$root$f"
    done
    mkdir -p "$root/etc/apt/trusted.gpg.d" "$root/etc/apt/keyrings"
    cp -r /etc/apt/trusted.gpg.d/. "$root/etc/apt/trusted.gpg.d/" 2>/dev/null || true
    cp -r /etc/apt/keyrings/. "$root/etc/apt/keyrings/" 2>/dev/null || true
else
    printf 'deb %s %s main\ndeb %s %s-updates main\n' "$mirror" "$suite" "$mirror" "$suite" >"$root/etc/apt/sources.list"
fi
for f in /etc/apt/apt.conf /etc/apt/apt.conf.d/*; do  # proxies, Check-Valid-Until for a snapshot mirror
    [ -f "$f" ] && grep -qE '^\s*Acquire(::|\s*\{)' "$f" && cp "$f" "$root$f"
done
[ -d /etc/apt/auth.conf.d ] && mkdir -p "$root/etc/apt/auth.conf.d" && cp -r /etc/apt/auth.conf.d/. "$root/etc/apt/auth.conf.d/"
[ -f /etc/pip.conf ] && cp /etc/pip.conf "$root/etc/pip.conf"
[ -d /etc/xdg/pip ] && mkdir -p "$root/etc/xdg/pip" && cp -r /etc/xdg/pip/. "$root/etc/xdg/pip/"
if [ -d /usr/local/share/ca-certificates ]; then  # a local CA (a proxy's) that pip must trust as the host does
    mkdir -p "$root/usr/local/share/ca-certificates"
    cp -r /usr/local/share/ca-certificates/. "$root/usr/local/share/ca-certificates/"
fi

# Commands in the root get a clean environment plus the host's pip and proxy settings.
envs=(HOME=/root PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin LANG=C.UTF-8
      DEBIAN_FRONTEND=noninteractive PYTHONUNBUFFERED=1)
while IFS='=' read -r name _; do
    case "$name" in PIP_* | http_proxy | https_proxy | no_proxy | HTTP_PROXY | HTTPS_PROXY | NO_PROXY)
        envs+=("$name=${!name}") ;;
    esac
done < <(env)
inroot() { chroot "$root" /usr/bin/env -i "${envs[@]}" "$@"; }

out=/var/log/verify-arm64  # inside the root
mkdir -p "$root$out"
log=$root$out

# --- 2. python3, python3-venv and the drone install -----------------------------------
say "apt-get install python3 python3-venv ca-certificates (under emulation)"
t=$SECONDS
inroot apt-get update -qq
inroot apt-get install -y -qq --no-install-recommends python3 python3-venv ca-certificates >"$log/apt.log"
inroot update-ca-certificates >>"$log/apt.log" 2>&1
t_apt=$((SECONDS - t))

say "copying the project ($source_mode) into $root/opt/companion-src"
rm -rf "$root/opt/companion-src"
mkdir -p "$root/opt/companion-src"
if [ "$source_mode" = head ]; then
    git -C "$src" archive HEAD | tar -x -C "$root/opt/companion-src"
else
    excl=(--exclude=./.git --exclude=./.venv --exclude=./build --exclude='*.egg-info' --exclude=__pycache__
          --exclude=.pytest_cache --exclude=.hypothesis --exclude=.benchmarks --exclude=./out --exclude=./records)
    case "$root/" in "$src"/*) excl+=("--exclude=./${root#"$src"/}") ;; esac  # a WORKDIR inside the tree
    tar -C "$src" "${excl[@]}" -cf - . | tar -x -C "$root/opt/companion-src"
fi

# install-drone.sh as it is; only systemctl is a stub (no systemd runs in a chroot)
mkdir -p "$root/opt/verify-arm64/bin"
cat >"$root/opt/verify-arm64/bin/systemctl" <<'EOF'
#!/bin/sh
echo "systemctl $* (skipped: no systemd in the verification root)"
EOF
chmod +x "$root/opt/verify-arm64/bin/systemctl"
say "deploy/install-drone.sh 1 deploy/swarm.yaml (under emulation; pip's output in $log/install.log)"
t=$SECONDS
if ! inroot /usr/bin/env PATH=/opt/verify-arm64/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    bash /opt/companion-src/deploy/install-drone.sh 1 /opt/companion-src/deploy/swarm.yaml >"$log/install.log" 2>&1; then
    tail -n 30 "$log/install.log" >&2
    die "install-drone.sh failed in the arm64 root (all of it: $log/install.log)"
fi
t_install=$((SECONDS - t))
grep -E '^(companion@|systemctl|deploy/swarm|/opt/companion-src/deploy/swarm)' "$log/install.log" || true

venv=/opt/companion/venv
vpy() { inroot "$venv/bin/python" "$@"; }

# --- 3. the drone's commands under emulation -------------------------------------------
say "companion config check deploy/swarm.yaml"
inroot "$venv/bin/companion" config check /opt/companion-src/deploy/swarm.yaml
say "companion check --config examples/paper_section4.yaml"
inroot "$venv/bin/companion" check --config /opt/companion-src/examples/paper_section4.yaml >"$log/check.log" 2>&1 ||
    { cat "$log/check.log" >&2; die "companion check failed"; }
tail -n 1 "$log/check.log"

run=/var/lib/companion/verify-arm64  # the daemon's working directory, as the unit's (records would go here)
mkdir -p "$root$run"
vpy - /opt/companion-src/examples/paper_section4.yaml "$run/paper_section4.yaml" <<'EOF'
import sys, yaml
cfg = yaml.safe_load(open(sys.argv[1]))
cfg.setdefault("logging", {})["record"] = False
yaml.safe_dump(cfg, open(sys.argv[2], "w"), sort_keys=False)
EOF
chroot "$root" chown -R companion:companion "$run"
# Under emulation the daemon needs longer than 10 s to start (seen: ~14 s from exec to CONNECTED), so a bare
# `timeout -s TERM 10 companion ...` ends it before its first tick. It gets its start-up (at most
# VERIFY_ARM64_STARTUP s) and then $seconds s of ticking, ended by SIGTERM as systemd ends it; `timeout`
# stays as the outer bound. Exit 0 (the daemon's own on SIGTERM on the ground) or 124 counts.
startup_max=${VERIFY_ARM64_STARTUP:-180}
cat >"$root/opt/verify-arm64/bin/run-daemon" <<'EOF'
#!/bin/sh
# run-daemon DIR SECONDS STARTUP_MAX COMMAND...: start COMMAND in DIR (log: DIR/daemon.log), wait until it
# is CONNECTED, let it tick SECONDS s, SIGTERM it; prints the start-up time to DIR/startup_s
dir=$1 seconds=$2 startup_max=$3; shift 3
cd "$dir" || exit 1
rm -f startup_s
t0=$(date +%s.%N)
HOME=$dir "$@" >daemon.log 2>&1 &
pid=$!
deadline=$(( $(date +%s) + startup_max ))
until grep -q -- '-> CONNECTED' daemon.log; do
    if ! kill -0 "$pid" 2>/dev/null; then wait "$pid"; rc=$?; echo "run-daemon: the daemon exited $rc at start-up"; exit "$rc"; fi
    if [ "$(date +%s)" -ge "$deadline" ]; then
        echo "run-daemon: not CONNECTED after ${startup_max} s"; kill -TERM "$pid"; wait "$pid"; exit 125
    fi
    sleep 0.5
done
t1=$(date +%s.%N)
echo "$t0 $t1" | awk '{printf "%.1f\n", $2 - $1}' >startup_s
sleep "$seconds"
kill -TERM "$pid"
wait "$pid"
EOF
chmod +x "$root/opt/verify-arm64/bin/run-daemon"
say "the daemon on the sim vehicle: companion --id 1 (as user companion), ${seconds} s once CONNECTED"
rc=0
inroot timeout -s TERM $((startup_max + seconds + 60)) /opt/verify-arm64/bin/run-daemon "$run" "$seconds" "$startup_max" \
    setpriv --reuid=companion --regid=companion --init-groups \
    "$venv/bin/companion" --id 1 --config "$run/paper_section4.yaml" || rc=$?
cp "$root$run/daemon.log" "$log/daemon.log" 2>/dev/null || true
[ "$rc" = 0 ] || [ "$rc" = 124 ] || { tail -n 30 "$log/daemon.log" >&2; die "the daemon exited $rc (log: $log/daemon.log)"; }
grep -q ' exit: {' "$log/daemon.log" || { tail -n 30 "$log/daemon.log" >&2; die "the daemon logged no exit line"; }
t_daemon_startup=$(cat "$root$run/startup_s" 2>/dev/null || echo '?')

# --- 4. the numbers ----------------------------------------------------------------------
say "python -X importtime -c 'import companion.daemon' (one warm-up run, then the measured one)"
# the wall time of the whole process (interpreter start + import), taken inside the root
import_wall=$(inroot /bin/sh -c "$venv/bin/python -c 'import companion.daemon' && a=\$(date +%s.%N) &&
    $venv/bin/python -c 'import companion.daemon' && b=\$(date +%s.%N) && echo \"\$a \$b\" | awk '{printf \"%.2f\", \$2 - \$1}'")
vpy -X importtime -c "import companion.daemon" 2>"$log/importtime.log"

say "aarch64 wheels: pip download --only-binary=:all: of each dependency at its installed version"
vpy - <<'EOF' >"$log/wheels.txt" 2>&1 || true
import glob, importlib.metadata as md, os, subprocess, sys, tempfile
names = ["numpy", "pydantic", "pydantic-core", "PyYAML", "eclipse-zenoh", "mavsdk", "mcap", "cryptography", "zstandard"]
with tempfile.TemporaryDirectory() as d:
    for n in names:
        try:
            v = md.version(n)
        except md.PackageNotFoundError:
            print(f"{n}: not installed")
            continue
        p = subprocess.run([sys.executable, "-m", "pip", "download", "--quiet", "--no-deps", "--only-binary=:all:",
                            "--dest", d, f"{n}=={v}"], capture_output=True, text=True)
        if p.returncode != 0:
            print(f"{n} {v}: NO wheel for this platform (pip would build it from source)")
            continue
        key = n.lower().replace("-", "_")
        files = [os.path.basename(f) for f in glob.glob(os.path.join(d, "*.whl")) if os.path.basename(f).lower().startswith(key + "-")]
        print(f"{n} {v}: wheel {files[0] if files else '?'}")
EOF

say "report"
vpy - "$venv" "$out" "$((SECONDS - t_start))" "$t_stage2" "$t_apt" "$t_install" "$import_wall" \
    "$t_daemon_startup" "$seconds" <<'EOF' |
import glob, json, os, re, subprocess, sys, sysconfig
venv, log, total_s, stage2, apt_s, install_s, import_wall, startup_s, seconds = sys.argv[1:10]
site = glob.glob(f"{venv}/lib/python3*/site-packages")[0]
du = lambda p: int(subprocess.run(["du", "-sk", p], capture_output=True, text=True).stdout.split()[0]) / 1024
print("arm64 (aarch64) under qemu-user emulation: every time below is an EMULATED UPPER BOUND, not a Pi figure")
print(f"python {sys.version.split()[0]} on {os.uname().machine}, {sysconfig.get_platform()}")
print(f"install size: site-packages {du(site):.0f} MB, whole venv {du(venv):.0f} MB")
self_us = [int(m.group(1)) for m in (re.match(r"import time:\s+(\d+) \|", l) for l in open(f"{log}/importtime.log")) if m]
print(f"import companion.daemon: {sum(self_us) / 1e6:.2f} s total (importtime, {len(self_us)} modules); "
      f"python -c 'import companion.daemon', the whole process: {import_wall} s")
line = next(l for l in reversed(open(f"{log}/daemon.log").read().splitlines()) if " exit: {" in l)
e = json.loads(line.split(" exit: ", 1)[1])
c, j = e["compute_ms"], e["jitter_ms"]
print(f"daemon start-up, exec to CONNECTED: {startup_s} s; then {seconds} s ticking")
print(f"daemon: {e['ticks']} ticks, {e['missed_deadlines']} missed deadlines; compute_ms p50 {c['p50']:.2f} p99 {c['p99']:.2f}; "
      f"jitter_ms p50 {j['p50']:.2f} p99 {j['p99']:.2f} max {j['max']:.2f} (T = 50 ms)")
if not e["ticks"] > 0:
    print("FAIL: the daemon did not tick"); sys.exit(1)
print("dependencies (installed WHEEL tags; a plain linux_aarch64 tag would mean built here):")
for meta in sorted(glob.glob(f"{site}/*.dist-info/WHEEL")):
    dist = os.path.basename(os.path.dirname(meta))[: -len(".dist-info")]
    tags = [l.split(":", 1)[1].strip() for l in open(meta) if l.startswith("Tag:")]
    direct = os.path.exists(os.path.join(os.path.dirname(meta), "direct_url.json"))
    how = "built here from the project source" if direct else (
        "built here from an sdist" if any(re.search(r"-linux_aarch64$", t) for t in tags) else "wheel")
    print(f"  {dist}: {how} ({', '.join(tags)})")
built = sorted(set(re.findall(r"Building wheel for (\S+)", open(f"{log}/install.log").read())) - {"companion"})
print("dependencies built from source by this run's pip install:", ", ".join(built) if built else "none",
      "(companion itself is always built from its source tree)")
print("pip download --only-binary=:all: check:")
print("".join("  " + l for l in open(f"{log}/wheels.txt")), end="")
print(f"times (emulated): debootstrap --second-stage {stage2}, apt-get {apt_s} s, install-drone.sh {install_s} s; "
      f"whole script so far {total_s} s")
EOF
    tee "$log/report.txt"
say "done in $((SECONDS - t_start)) s; logs in $log"
