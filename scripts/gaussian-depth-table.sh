#!/usr/bin/env bash
# Which definition of a Gaussian's depth meshes fitted 3DGS best under the product
# defaults (`mesh` with only --gaussian-depth changed): plane, center, peak and either,
# on the fitted scenes of scripts/gen-fitted-scenes.sh (train/val/eval splits; the
# choice is made on train and val, eval is reported), plus the mesh-to-splat bunny.
# Scored cropped to the object's box + 5 % (Chamfer, F-score at 0.005 and 0.01, object
# units). Meshes are cached under $OUT (default ~/.cache/anygs2mesh-gdepth).
#   scripts/gaussian-depth-table.sh [SCENE_DIR ...]   (default: every fitted scene found)
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/anygs2mesh-target}"
OUT=${OUT:-$HOME/.cache/anygs2mesh-gdepth}
FITTED=${FITTED:-$HOME/.cache/anygs2mesh-fitted}
[ -n "${NO_BUILD:-}" ] || cargo build --release -q
BIN="$CARGO_TARGET_DIR/release/anygs2mesh"
SCENES=("$@")
[ ${#SCENES[@]} -gt 0 ] || SCENES=($(ls -d "$FITTED"/{train,val,eval}/*/ 2>/dev/null | sed 's:/$::'))
mkdir -p "$OUT"
score() { python3 -c "import json,sys; r=json.loads(sys.argv[1]); f=[x['fscore'] for x in r['fscores']]; print(f\" {r['chamfer']:.5f} | {f[0]:.3f} | {f[1]:.3f} |\", end='')" "$1"; }
printf '| scene | plane Chamfer | F@0.005 | F@0.01 | center Chamfer | F@0.005 | F@0.01 | peak Chamfer | F@0.005 | F@0.01 | either Chamfer | F@0.005 | F@0.01 |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|\n'
for d in "${SCENES[@]}"; do
  [ -f "$d/scene.ply" ] || continue
  name="$(basename "$(dirname "$d")")/$(basename "$d")"
  row="| $name |"
  for g in plane center peak either; do
    m="$OUT/${name//\//_}_$g.ply"
    [ -f "$m" ] || "$BIN" mesh "$d/scene.ply" --cameras "$d/cameras.json" --gaussian-depth "$g" -o "$m" > "$m.log" 2>&1
    row+=$(score "$("$BIN" eval "$m" --gt "$d/gt.obj" --crop-to-gt 0.05 --thresholds 0.005,0.01 --samples 100000 --json 2>/dev/null)")
  done
  echo "$row"
done
row="| bunny 100k (mesh-to-splat, 48 orbit views at 256x256) |"
for g in plane center peak either; do
  m="$OUT/bunny100k_$g.ply"
  [ -f "$m" ] || "$BIN" mesh ../shared/data/splats/stanford_bunny_100k.ply --orbit 48 --resolution 256x256 --gaussian-depth "$g" -o "$m" > "$m.log" 2>&1
  row+=$(score "$("$BIN" eval "$m" --gt ../shared/data/gt/stanford-bunny.obj --gt-transform unit-bbox --gt-transform diag:-1,-1,1 --thresholds 0.005,0.01 --json 2>/dev/null)")
done
echo "$row"
