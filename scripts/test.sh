#!/usr/bin/env bash
# Set up everything (system packages, .venv, the project) and run the full test suite, rendering included.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export VK_ICD_FILENAMES=${VK_ICD_FILENAMES:-/usr/share/vulkan/icd.d/lvp_icd.json}
# One OpenMP/BLAS thread per process: the suite's tests run on two cores beside rendering.
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
exec .venv/bin/python -m pytest "$@"
