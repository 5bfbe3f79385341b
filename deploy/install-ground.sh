#!/usr/bin/env bash
# Install companion on the ground station: the `companion` command (ctl, ground, the live
# view's foxglove-sdk) and the service path, the systemd units:
#   companion-router.service        the zenoh router: installed, enabled and started
#   companion-mocap-bridge.service  the mocap bridge: installed, not enabled (set mocap.bridge
#                                   first, then `systemctl enable --now companion-mocap-bridge`)
#   companion-liveview.service      the Foxglove live view on ws://127.0.0.1:8765: installed,
#                                   enabled and started; its layout for the config's agents in
#                                   /etc/companion/foxglove-layout.json
#
#   sudo deploy/install-ground.sh path/to/swarm.yaml
#
# The interactive path is `companion ground --config swarm.yaml`: it starts the router, the
# mocap bridge and the live view itself, checks the swarm's clocks and supervises them until
# Ctrl-C (docs/deploy.md, "The ground station in one command"). It and the units are
# alternatives: with the units running, `companion ground --no-router --no-bridge` adds only
# the live view and the checks.
set -euo pipefail
[ $# -eq 1 ] || { echo "usage: $0 SWARM_YAML" >&2; exit 2; }
cfg=$1
src=$(cd "$(dirname "$0")/.." && pwd)
id -u companion >/dev/null 2>&1 || useradd --system --home /var/lib/companion --shell /usr/sbin/nologin companion
install -d /opt/companion /etc/companion
python3 -m venv /opt/companion/venv
/opt/companion/venv/bin/pip install --upgrade pip
/opt/companion/venv/bin/pip install "$src[view]"
/opt/companion/venv/bin/companion config check "$cfg"
install -m 0644 "$cfg" /etc/companion/swarm.yaml
install -m 0644 "$src/systemd/companion-router.service" /etc/systemd/system/companion-router.service
install -m 0644 "$src/systemd/companion-mocap-bridge.service" /etc/systemd/system/companion-mocap-bridge.service
install -m 0644 "$src/systemd/companion-liveview.service" /etc/systemd/system/companion-liveview.service
/opt/companion/venv/bin/python -m companion.liveview --config /etc/companion/swarm.yaml \
    --write-layout /etc/companion/foxglove-layout.json
systemctl daemon-reload
systemctl enable --now companion-router
systemctl enable --now companion-liveview
ln -sf /opt/companion/venv/bin/companion /usr/local/bin/companion
echo "router running (companion-router.service); try: companion ctl status --config /etc/companion/swarm.yaml"
echo "mocap bridge: set mocap.bridge in /etc/companion/swarm.yaml, then: systemctl enable --now companion-mocap-bridge"
echo "live view (companion-liveview.service): in Foxglove, open ws://localhost:8765 and import /etc/companion/foxglove-layout.json"
echo "clock check beside the units: companion ground --config /etc/companion/swarm.yaml --no-router --no-bridge --no-view"
echo "or, instead of the units (systemctl disable --now companion-router companion-liveview first): companion ground --config /etc/companion/swarm.yaml"
