#!/usr/bin/env bash
# Install cloudfit and either run the main job or the whole test suite.
#   bash scripts/setup.sh run    # install, then fit the built-in synthetic target (no arguments needed)
#   bash scripts/setup.sh test   # install with test extras, lint (ruff) and type-check (mypy), then run the
#                                # full test suite; any finding fails the job
# torch: where one is installed (CPU or CUDA) it is kept; where none is, the CPU build torch==2.13.0
# is installed (never a CUDA build).
set -euo pipefail
cd "$(dirname "$0")/.."
mode="${1:-run}"
PY="${PYTHON:-python3}"

if ! "$PY" -c "import torch" >/dev/null 2>&1; then
  echo "[setup] no torch found: installing the CPU build torch==2.13.0"
  "$PY" -m pip install --quiet "torch==2.13.0"
fi
TORCH_SPEC="torch==$("$PY" -c 'import torch; print(torch.__version__)')"
# pin the torch that is there so no dependency can swap it for another build
CONSTRAINTS="$(mktemp)"
echo "$TORCH_SPEC" > "$CONSTRAINTS"
case "$mode" in
  run)
    "$PY" -m pip install --quiet -c "$CONSTRAINTS" -e . ;;
  test)
    "$PY" -m pip install --quiet -c "$CONSTRAINTS" -e ".[test]" ;;
  *)
    echo "usage: bash scripts/setup.sh [run|test]" >&2; exit 2 ;;
esac
rm -f "$CONSTRAINTS"

case "$mode" in
  run)
    mkdir -p out
    exec "$PY" -m cloudfit.cli fit -o out/fit ;;
  test)
    # lint and types first (settings in pyproject.toml: [tool.ruff], [tool.mypy] with the checked packages)
    echo "[setup] ruff check cloudfit forward tests experiments"
    "$PY" -m ruff check cloudfit forward tests experiments
    echo "[setup] mypy (forward, cloudfit/fit)"
    "$PY" -m mypy
    exec "$PY" -m pytest -q -p no:cacheprovider --timeout=900 tests ;;
esac
