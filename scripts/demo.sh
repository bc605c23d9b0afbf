#!/usr/bin/env bash
# Set up everything and run the main job: a live Pick and Place session with the moving obstacle and the
# shipped policy (plant, perception, twin, planner and recorder, each its own process on a Zenoh bus),
# recorded to an MCAP log in the current folder, with a summary of what happened and how to look at it.
set -euo pipefail
here=$(pwd)
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export VK_ICD_FILENAMES=${VK_ICD_FILENAMES:-/usr/share/vulkan/icd.d/lvp_icd.json}
repo=$(pwd)
cd "$here"
exec "$repo/.venv/bin/twincell" demo "$@"
