#!/usr/bin/env bash
# Build the documentation site: sets up ./.venv if needed, then Sphinx with warnings as errors.
#   bash scripts/docs.sh              # into docs/_build/html (open docs/_build/html/index.html)
#   bash scripts/docs.sh OUT_DIR      # somewhere else (tests/test_docs.py builds into a temporary folder)
# The build reads no network (intersphinx uses docs/_inv/) and runs the tutorials in docs/tutorials_src/.
source "$(dirname "$0")/env.sh"
OUT="${1:-docs/_build/html}"
exec python -m sphinx -W --keep-going -b html docs "$OUT"
