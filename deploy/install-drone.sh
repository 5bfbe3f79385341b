#!/usr/bin/env bash
# Install companion on a drone's companion computer (Raspberry Pi, 64-bit OS:
# MAVSDK ships aarch64 wheels only) and enable the daemon for one agent id.
#
#   sudo deploy/install-drone.sh AGENT_ID path/to/swarm.yaml
set -euo pipefail
[ $# -eq 2 ] || { echo "usage: $0 AGENT_ID SWARM_YAML" >&2; exit 2; }
id=$1; cfg=$2
src=$(cd "$(dirname "$0")/.." && pwd)
[ "$(uname -m)" = aarch64 ] || [ "$(uname -m)" = x86_64 ] || { echo "needs a 64-bit OS (MAVSDK wheels: aarch64, x86_64)" >&2; exit 1; }
id -u companion >/dev/null 2>&1 || useradd --system --home /var/lib/companion --shell /usr/sbin/nologin companion
usermod -aG dialout companion
install -d -o root -g root /opt/companion /etc/companion
python3 -m venv /opt/companion/venv
/opt/companion/venv/bin/pip install --upgrade pip
/opt/companion/venv/bin/pip install "$src"
cp "$src/README.md" /opt/companion/README.md
/opt/companion/venv/bin/companion config check "$cfg"
install -m 0644 "$cfg" /etc/companion/swarm.yaml
install -m 0644 "$src/systemd/companion@.service" /etc/systemd/system/companion@.service
systemctl daemon-reload
systemctl enable --now "companion@$id"
echo "companion@$id enabled; journalctl -u companion@$id -f to follow it"
