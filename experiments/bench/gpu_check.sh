#!/usr/bin/env bash
# The GPU check (experiments/bench/gpu_check.py): the paper-config meta-step, peak device
# memory and the first 50 training steps of paper and houses_paper, in under 5 minutes
# on one GPU. `--dry-run` runs it at toy size on any backend; `--out FILE.json` keeps
# the figures. Run from the repository root, after `make install` (or with jmandril
# installed in the Python that PYTHON names).
set -euo pipefail
cd "$(dirname "$0")/../.."
PYTHON="${PYTHON:-$( [ -x .venv/bin/python ] && echo .venv/bin/python || echo python3 )}"
exec "$PYTHON" experiments/bench/gpu_check.py "$@"
