#!/usr/bin/env bash
# Create .venv with slfm, its test and documentation tools, D4RL Kitchen's simulator and the example method and
# task plugins. torch is installed first and pinned: a bare `torch` requirement on a machine without it would
# pull a multi-GB CUDA build.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q "torch==2.13.0"  # the pin in pyproject.toml
# docs: mkdocs, for the site CI builds; ray: the multi-node sweep tests (tests/test_sweep_ray.py); kitchen:
# FrankaKitchen-v1 and Minari (D4RL Kitchen, Minari datasets)
.venv/bin/python -m pip install -q -e ".[dev,docs,ray,kitchen]"
# the example method plugin: the tests run it through the method contract and the commands
.venv/bin/python -m pip install -q -e examples/slfm-noise-scaled
# the example task plugin: a gymnasium env with a LeRobotDataset, run through the task contract and the commands
.venv/bin/python -m pip install -q -e examples/slfm-forks
