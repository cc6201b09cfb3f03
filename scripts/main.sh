#!/usr/bin/env bash
# The main job of the README: sets up ./.venv if needed, then runs the Cartpole recipe with its
# defaults (extra arguments are Hydra overrides, e.g. `seed=1` or `logger.backend=csv`).
source "$(dirname "$0")/env.sh"
python recipes/cady_mbrl.py "$@"
