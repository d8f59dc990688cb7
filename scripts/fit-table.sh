#!/usr/bin/env bash
# The fitted-scene table of the README: for each object, a photometric scene (textured
# object in a room, 64 views at 256x256) fitted with `fit`, then meshed with the median and
# the expected depth, scored cropped to the object; the same for the object's
# mesh-to-splat version. Outputs are cached under $OUT (default ~/.cache/anygs2mesh-fit-table):
# a rerun skips finished steps and resumes an interrupted fit.
#   scripts/fit-table.sh [ITERATIONS] [OBJECT ...]    objects: "sample" or mesh paths
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/anygs2mesh-target}"
OUT=${OUT:-$HOME/.cache/anygs2mesh-fit-table}
mkdir -p "$OUT"
ITERS=${1:-3000}
shift || true
OBJECTS=("$@")
[ ${#OBJECTS[@]} -gt 0 ] || OBJECTS=(sample ../shared/data/gt/train/cow.obj ../shared/data/gt/train/suzanne.obj)
cargo build --release -q
BIN="$CARGO_TARGET_DIR/release/anygs2mesh"
MESH_OPTS=(--voxel-size 0.005 --depth-max 2.7 --max-blocks 400000)
printf '| object | Gaussians | held-out PSNR | SSIM | fit time | median (plane) Chamfer | F@0.01 | median (centre) Chamfer | F@0.01 | expected Chamfer | F@0.01 | consistent (plane) Chamfer | F@0.01 | consistent (centre) Chamfer | F@0.01 | mesh2splat median Chamfer | F@0.01 |\n'
for obj in "${OBJECTS[@]}"; do
  name=$(basename "$obj" .obj)
  d="$OUT/$name-$ITERS"
  if [ ! -f "$d/scene.ply" ]; then
    "$BIN" photo-scene --mesh "$obj" -o "$d" --views 64 --resolution 256x256 --iterations "$ITERS" --json > "$d.log" 2>&1 || { echo "fit of $name failed, see $d.log" >&2; exit 1; }
  fi
  row="| $name |"
  row+=$(python3 -c "import json; r=json.load(open('$d/scene.fit.json')); print(f\" {r['gaussians']} | {r['test_views']['mean_psnr']:.2f} dB | {r['test_views']['mean_ssim']:.3f} | {r['seconds']/60:.1f} min |\", end='')")
  for run in scene:median:plane scene:median:center scene:expected:plane scene:consistent:plane scene:consistent:center mesh2splat:median:plane; do
      IFS=: read -r scene depth gdepth <<< "$run"
      m="$d/mesh_${scene}_${depth}_$gdepth.ply"
      [ -f "$m" ] || "$BIN" mesh "$d/$scene.ply" --cameras "$d/cameras.json" --depth "$depth" --gaussian-depth "$gdepth" "${MESH_OPTS[@]}" -o "$m" > /dev/null 2>&1
      j=$("$BIN" eval "$m" --gt "$d/gt.obj" --crop-to-gt 0.05 --threshold 0.01 --samples 100000 --json 2>/dev/null)
      row+=$(python3 -c "import json,sys; r=json.loads(sys.argv[1]); print(f\" {r['chamfer']:.5f} | {r['fscore']:.3f} |\", end='')" "$j")
  done
  echo "$row"
done
