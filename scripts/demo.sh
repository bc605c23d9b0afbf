#!/usr/bin/env bash
# Set up everything and run the main job: the geometry planner over all five tasks, with and without the obstacle.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/twincell scripted --task all --episodes 100 --no-obstacle
.venv/bin/twincell scripted --task all --episodes 100
