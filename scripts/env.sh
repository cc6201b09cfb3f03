# Sourced by scripts/main.sh, scripts/test.sh and scripts/docs.sh: create or reuse ./.venv with the package installed.
# Reinstalls only when pyproject.toml or constraints.txt changed since the last install.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${TORCHRL_CADY_VENV:-$ROOT/.venv}"
PY="${PYTHON:-python3}"
if [ ! -x "$VENV/bin/python" ]; then
    "$PY" -m venv "$VENV"
fi
STAMP="$VENV/.torchrl_cady-installed"
WANT="$(cat "$ROOT/pyproject.toml" "$ROOT/constraints.txt" | sha256sum | cut -d' ' -f1)"
if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$WANT" ]; then
    PIP=("$VENV/bin/python" -m pip install --quiet --disable-pip-version-check -c "$ROOT/constraints.txt")
    # torch first and pinned: the CPU wheel on disk; anything looser downloads a CUDA build.
    "${PIP[@]}" "torch==2.13.0"
    "${PIP[@]}" -e "$ROOT[dev,recipes,sweep,docs]"
    echo "$WANT" > "$STAMP"
fi
export PATH="$VENV/bin:$PATH"
export WANDB_MODE="${WANDB_MODE:-offline}"
export WANDB_SILENT="${WANDB_SILENT:-true}"
cd "$ROOT"
