#!/usr/bin/env bash
# All tests, on a fresh machine too: installs what the tests need (a Python venv with
# PyPI iceoryx2 and numpy for the trainer-publisher example), then runs cargo's tests.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=.venv-test
if ! "$VENV/bin/python" -c "import iceoryx2, numpy" 2>/dev/null; then
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install -q "iceoryx2==0.10.0" numpy
fi
export ANYGS2MESH_PYTHON="$PWD/$VENV/bin/python"
cargo test --release --all-targets "$@"
