#!/usr/bin/env bash
# Install companion on the ground station: the zenoh router service and the
# `companion ctl` tools.
#
#   sudo deploy/install-ground.sh path/to/swarm.yaml
set -euo pipefail
[ $# -eq 1 ] || { echo "usage: $0 SWARM_YAML" >&2; exit 2; }
cfg=$1
src=$(cd "$(dirname "$0")/.." && pwd)
id -u companion >/dev/null 2>&1 || useradd --system --home /var/lib/companion --shell /usr/sbin/nologin companion
install -d /opt/companion /etc/companion
python3 -m venv /opt/companion/venv
/opt/companion/venv/bin/pip install --upgrade pip
/opt/companion/venv/bin/pip install "$src"
/opt/companion/venv/bin/companion config check "$cfg"
install -m 0644 "$cfg" /etc/companion/swarm.yaml
install -m 0644 "$src/systemd/companion-router.service" /etc/systemd/system/companion-router.service
systemctl daemon-reload
systemctl enable --now companion-router
ln -sf /opt/companion/venv/bin/companion /usr/local/bin/companion
echo "router running; try: companion ctl status --config /etc/companion/swarm.yaml"
