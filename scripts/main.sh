#!/usr/bin/env bash
# The main job of the README: sets up ./.venv if needed, then runs the default Cartpole job.
source "$(dirname "$0")/env.sh"
python benchmarks/causal_discovery.py --env cartpole --seeds 3 "$@"
