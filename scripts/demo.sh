#!/usr/bin/env bash
# The main job: a simulated fleet (router, drones running the real model, ground station).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
exec .venv/bin/fleet-sim "${@:---drones 3 --duration 60}"
