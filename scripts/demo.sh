#!/usr/bin/env bash
# Set up, then reproduce the paper's Section 4 on the embedded scenario:
# out/paper/report.md, and summary.json, trajectory.csv and Figs 5-8 per run.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/sim-harness paper --out "${1:-out/paper}"
