#!/usr/bin/env bash
# The test command of the README: sets up ./.venv if needed, then runs the whole suite.
source "$(dirname "$0")/env.sh"
set +e
python -m pytest "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
    # pytest's 5 means it collected no test: for this project that is a broken suite, not a pass.
    echo "pytest collected no tests: failing on purpose" >&2
    exit 1
fi
exit "$rc"
