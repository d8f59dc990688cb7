#!/usr/bin/env bash
# The region-of-interest table of the README: a fitted photometric scene (the sample
# object in its room, 64 views at 256x256, `photo-scene` defaults) meshed with the product
# defaults (region from the cameras, coarse background), the other background modes, the
# previous default (the Gaussians' bounds, one uniform grid) and the hand-set options of the
# fitted-scene table; scored cropped to the object (+5 %), F-score at 0.01.
# Outputs are cached under $OUT (default ~/.cache/anygs2mesh-roi): a rerun skips the fit.
#   scripts/background-table.sh [OBJECT]    object: "sample" (default) or a mesh path
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/anygs2mesh-target}"
OUT=${OUT:-$HOME/.cache/anygs2mesh-roi}
OBJ=${1:-sample}
name=$(basename "$OBJ" .obj)
d="$OUT/$name"
mkdir -p "$OUT"
cargo build --release -q
BIN="$CARGO_TARGET_DIR/release/anygs2mesh"
if [ ! -f "$d/scene.ply" ]; then
  "$BIN" photo-scene --mesh "$OBJ" -o "$d" --views 64 --resolution 256x256 --iterations 3000 --json > "$d.log" 2>&1 || { echo "fit of $name failed, see $d.log" >&2; exit 1; }
fi
printf '| meshing | voxel | triangles | seconds | object Chamfer | F@0.01 |\n|---|---|---|---|---|---|\n'
run() {
  local label=$1 tag=$2; shift 2
  local m="$d/mesh_$tag.ply" log="$d/mesh_$tag.log"
  local t0=$SECONDS
  "$BIN" mesh "$d/scene.ply" --cameras "$d/cameras.json" "$@" -o "$m" > "$log" 2>&1 || { echo "| $label | failed: $(tail -1 "$log") |"; return; }
  local secs=$((SECONDS - t0))
  local voxel tris
  voxel=$(grep -o 'voxel [0-9][0-9.]*' "$log" | head -1 | cut -d' ' -f2)
  tris=$(grep -o '[0-9]* triangles' "$log" | tail -1 | cut -d' ' -f1)
  j=$("$BIN" eval "$m" --gt "$d/gt.obj" --crop-to-gt 0.05 --threshold 0.01 --samples 100000 --json 2>/dev/null)
  python3 -c "import json,sys; r=json.loads(sys.argv[1]); print(f'| $label | $voxel | $tris | $secs | {r[\"chamfer\"]:.5f} | {r[\"fscore\"]:.3f} |')" "$j"
}
run "defaults (cameras, coarse)" default
run "--background drop" drop --background drop
run "--background keep" keep --background keep
run "previous default: --bounds-from gaussians --background keep" old --bounds-from gaussians --background keep
run "fitted-scene table: --voxel-size 0.005 --depth-max 2.7" table --voxel-size 0.005 --depth-max 2.7 --max-blocks 400000 --background keep --bounds-from gaussians
