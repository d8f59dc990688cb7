#!/usr/bin/env bash
# Regenerates recordings/sample.mcap, the recording `demo` replays: a fitted 3DGS of the
# sample object (`photo-scene --mesh sample`: the shipped sphere, box and torus, textured,
# in a textured room; 64 views at 320x240 rendered, then fitted for 1500 iterations, SH
# degree 1, pruned to 40,000 Gaussians) and its 64 cameras, without priors: `demo` renders
# each view's priors from the recorded scene, the form the network was trained on.
# About 6 min on 2 cores; the fit is cached under $OUT (default ~/.cache/anygs2mesh-sample).
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/anygs2mesh-target}"
OUT=${OUT:-$HOME/.cache/anygs2mesh-sample}
[ -n "${BIN:-}" ] || cargo build --release -q
BIN=${BIN:-$CARGO_TARGET_DIR/release/anygs2mesh}
mkdir -p "$OUT"
"$BIN" photo-scene --mesh sample -o "$OUT/fitted-sample64" --views 64 --resolution 320x240 --iterations 1500 \
  --max-gaussians 40000 --sh-degree 1 --seed 4242 --json > "$OUT/photo-scene.log" 2>&1 || { echo "photo-scene failed: see $OUT/photo-scene.log" >&2; exit 1; }
tail -1 "$OUT/photo-scene.log"
"$BIN" record "$OUT/fitted-sample64/scene.ply" --cameras "$OUT/fitted-sample64/cameras.json" --no-priors -o recordings/sample.mcap
