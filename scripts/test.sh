#!/usr/bin/env bash
# Set up everything (system packages, .venv, the project) and run the full test suite, rendering included.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export VK_ICD_FILENAMES=${VK_ICD_FILENAMES:-/usr/share/vulkan/icd.d/lvp_icd.json}
# Under the numerics profile (twincell/numerics.py: the same CPU code paths on every x86-64 machine, one
# BLAS/OpenMP thread), which glibc and numpy read when a process starts: set before pytest starts.
exec .venv/bin/python -m twincell.numerics exec -- .venv/bin/python -m pytest "$@"
