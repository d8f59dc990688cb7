#!/usr/bin/env bash
# Side-by-side benchmark against Open3D's VoxelBlockGrid (CPU) and scikit-image marching
# cubes on the same depth maps, in one run, printing ratios and mesh quality.
# ROUNDS (default 2) alternating rounds; the summary is each system's best of them.
# Needs ../shared/data (the bunny and its ground truth). Installs the pinned peers into
# .venv-bench (pip) and Debian's libusb-1.0-0 (Open3D needs it).
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/anygs2mesh-target}"
VENV=${VENV:-.venv-bench}
if ! ldconfig -p | grep -q libusb-1.0; then
  (apt-get install -y -q libusb-1.0-0 || (apt-get update -q && apt-get install -y -q libusb-1.0-0)) >/dev/null
fi
if [ ! -x "$VENV/bin/python" ]; then
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install -q "open3d-cpu==0.19.0" "scikit-image==0.26.0" numpy
fi
cargo build --release -q --example peer_bench
BIN="$CARGO_TARGET_DIR/release"
DATA=../shared/data
SCENE=$DATA/splats/stanford_bunny_100k.ply
OUT=${OUT:-out/bench}
# Rounds alternate the systems (ours, then the peers), so a noisy period of a shared
# machine hits both; the summary takes each system's best over the rounds.
ROUNDS=${ROUNDS:-2}
for cfg in "24 640 480 256 1" "12 1600 1200 512 0"; do
  set -- $cfg
  base="$OUT/${2}x${3}_v$4"
  dirs=()
  for round in $(seq 1 "$ROUNDS"); do
    dir="$base/round$round"
    dirs+=("$dir")
    echo "== $1 views at ${2}x${3}, voxel extent/$4, round $round of $ROUNDS"
    "$BIN/examples/peer_bench" "$SCENE" "$dir" "$1" "$2" "$3" "$4" "$5"
    "$VENV/bin/python" benches/peers.py "$dir"
  done
  "$VENV/bin/python" benches/peers.py summary "${dirs[@]}"
  for m in ours ours-nearest open3d; do
    printf '%-8s mesh quality vs ground truth: ' "$m"
    "$BIN/anygs2mesh" eval "${dirs[0]}/$m.ply" --gt $DATA/gt/stanford-bunny.obj --gt-transform unit-bbox --gt-transform diag:-1,-1,1 --samples 100000 --json
  done
done
