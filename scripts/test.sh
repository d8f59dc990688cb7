#!/usr/bin/env bash
# All tests, on a fresh machine too: installs what the tests need (a Python venv with
# PyPI iceoryx2 and numpy for the trainer-publisher example), then runs cargo's tests.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=.venv-test
# PyPI iceoryx2 + numpy: the trainer-publisher example; mcap + mcap-protobuf-support:
# decoding our recordings with the standard MCAP tools (schemas embedded in the file);
# rerun-sdk: decoding our .rrd files with the viewer's own reader (regions, blueprint).
if ! "$VENV/bin/python" -c "import iceoryx2, numpy, mcap_protobuf, rerun" 2>/dev/null; then
  rm -rf "$VENV"
  if ! python3 -m venv "$VENV" 2>/dev/null; then
    # Debian ships venv separately.
    rm -rf "$VENV"
    (apt-get install -y -q python3-venv || (apt-get update -q && apt-get install -y -q python3-venv)) >/dev/null
    python3 -m venv "$VENV"
  fi
  "$VENV/bin/pip" install -q "iceoryx2==0.10.0" numpy "mcap==1.6.0" "mcap-protobuf-support==0.6.0" "protobuf==7.37.0" "rerun-sdk==0.36.3"
fi
export ANYGS2MESH_PYTHON="$PWD/$VENV/bin/python"
# The GPU tests (tests/gpu.rs) run on every machine: without a GPU driver, Mesa's lavapipe
# (Vulkan on the CPU, Debian mesa-vulkan-drivers) is the adapter.
if ! ls /usr/share/vulkan/icd.d/*.json /etc/vulkan/icd.d/*.json >/dev/null 2>&1; then
  (apt-get install -y -q --no-install-recommends mesa-vulkan-drivers || (apt-get update -q && apt-get install -y -q --no-install-recommends mesa-vulkan-drivers)) >/dev/null
fi
# Formatting (rustfmt.toml): a diff fails the run before anything is built.
cargo fmt --version >/dev/null 2>&1 || rustup component add rustfmt
cargo fmt --check
# Lints ([lints] in Cargo.toml) and the API docs (broken links fail), then the tests.
cargo clippy --version >/dev/null 2>&1 || rustup component add clippy
cargo clippy --release --all-targets --locked -- -D warnings
RUSTDOCFLAGS="-D warnings" cargo doc --release --no-deps --locked
cargo test --release --all-targets --locked "$@"
