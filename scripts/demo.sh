#!/usr/bin/env bash
# The main job: a simulated fleet (router, drones running the real model, ground station).
# Arguments go to fleet-sim; without any it flies 3 drones for 60 s.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
[[ $# -eq 0 ]] && set -- --drones 3 --duration 60
exec .venv/bin/fleet-sim "$@"
