#!/usr/bin/env bash
# The GPU tests alone (tests/gpu_model.rs: the network on burn's wgpu backend against the
# CPU; tests/gpu.rs: rasterizer, TSDF, meshing, fit). scripts/test.sh runs them too (the
# `gpu` feature is on by default since 2026-12-24); this script is for the larger settings below.
# On a machine without a GPU, Mesa's lavapipe is the adapter (installed here if missing).
# `ANYGS2MESH_PAPER_FULL=1` runs the full-width `paper` preset (a real GPU);
# `ANYGS2MESH_GPU_MODEL_VIEWS=5@640x480` streams five views at the product's size (about 11 min
# on lavapipe with 2 cores) instead of three at 128x96.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! ls /usr/share/vulkan/icd.d/*.json /etc/vulkan/icd.d/*.json >/dev/null 2>&1; then
  (apt-get install -y -q --no-install-recommends mesa-vulkan-drivers || (apt-get update -q && apt-get install -y -q --no-install-recommends mesa-vulkan-drivers)) >/dev/null
fi
cargo test --release --locked --test gpu_model --test gpu "$@"
