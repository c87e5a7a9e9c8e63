#!/usr/bin/env bash
# Creates .venv at the repository root and installs the project into it (idempotent).
# CPU torch 2.13.0 is installed first and explicitly; a CUDA user installs the torch build of
# their choice into .venv before running this (e.g. pip install torch==2.13.0 --index-url
# https://download.pytorch.org/whl/cu128) and sets TORCH_SPEC to that exact version.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
stamp=.venv/.installed-$(sha1sum pyproject.toml | cut -c1-12)
if [[ -f "$stamp" ]]; then exit 0; fi
python3 -m venv .venv
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet "${TORCH_SPEC:-torch==2.13.0}"
.venv/bin/python -m pip install --quiet -e ".[train,test]"
rm -f .venv/.installed-*
touch "$stamp"
