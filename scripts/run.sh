#!/usr/bin/env bash
# Set everything up on a fresh Debian 12 machine (as root) and run the main job.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
exec make -s run
