#!/usr/bin/env bash
# The network table of the README (issue 10): every evaluation scene of
# gen-fitted-scenes.sh (fitted photometric 3DGS, shapes never trained on) meshed with each
# depth source, everything else equal, scored cropped to the object (box + 5 %) with
# Chamfer and F-score at 0.005 and 0.01 (object units: longest side 1), plus seconds per
# view of the whole `mesh` run. Meshes and scores are cached beside the scenes; a rerun
# only computes what is missing (delete $OUT/eval/*/eval-net-* to redo).
#   [SPLIT=val] [MODEL_ROWS=rules|prior] [NONLEARNED="median ..."] [BASELINES="consistent@1.5 ..."] scripts/eval-fitted.sh WEIGHTS [INIT_WEIGHTS]
# (SPLIT: eval (default) or val, the model-selection scenes; BASELINES: more non-learned
# rows, DEPTH@W meshing with --min-weight W; any row with a "+carve" suffix, here or in
# ROWS, fuses with --free-space carve; every row runs with --splat surface, the fusion
# settings as they were before they adapted to the splat, unless it ends with "+auto":
# the product's automatic settings, e.g. "consistent+auto" is the default `mesh`;
# SPLAT=mesh2splat meshes each scene's mesh-to-splat
# version, mesh2splat.ply beside scene.ply: the same object and cameras as surface disks,
# cached under eval-m2s-*)
# WEIGHTS: trained weights (run whole and ablated), or "none" for the non-learned rows only;
# INIT_WEIGHTS: the untrained initialisation of the same config (`weights init`).
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/anygs2mesh-target}"
OUT=${OUT:-$HOME/.cache/anygs2mesh-fitted}
WEIGHTS=${1:?usage: eval-fitted.sh WEIGHTS [INIT_WEIGHTS]}
INIT=${2:-}
BIN=${BIN:-$CARGO_TARGET_DIR/release/anygs2mesh}
[ -x "$BIN" ] || cargo build --release -q
MESH_OPTS=(--voxel-size 0.005 --depth-max 2.7 --max-blocks 400000)
tag=$(basename "$WEIGHTS" .safetensors)
# NONLEARNED: the non-learned rows (default: median expected consistent photometric; empty
# runs only BASELINES and the model rows, when those numbers are known: the generator is
# deterministic).
runs=(${NONLEARNED-median expected consistent photometric} ${BASELINES:-})
# model runs: weights, ablation, the depth fused (prior = the network as a filter, or its
# refined D*), the confidence threshold and the multi-view check of the kept pixels
# (none, or consistent); the product default is prior at 0.5 with the consistent check.
# (At 0.3 the shipped and the untrained confidence keep every pixel: those rows equal the
# median's, measured last round, so they are not run.)
# MODEL_ROWS=rules runs only the four fuse rules (no ablations), MODEL_ROWS=prior only the
# two that fuse the prior (the `--depth model` default and it without the check): quicker
# looks at new weights.
# ROWS="fuse:conf:check[:agreement-or-reach[:weight[:rejected]]] ..." runs exactly those model rows (full
# network), e.g. ROWS="refined-on-prior:0.5:consistent prior-where-agreeing:0.5:consistent:0.02
# prior:0.5:consistent::confidence swept:0.5:consistent-keep-unseen::relative:discounted
# refined-one-sided:0.3:consistent-keep-unseen:0.0025+auto" (the `--depth model` default rule;
# the fourth field of refined-near-prior, refined-where-doubted and refined-one-sided is the
# trust region, --model-reach)
# (weight: --model-weight, uniform when empty; rejected: --model-rejected, dropped when empty;
# a row ending "@W" meshes with --min-weight W, "+carve" after that with --free-space carve). A row
# "ABLATION/fuse:..." runs the network with that part off (without3d, without-shdr).
if [ "$WEIGHTS" != none ] && [ -n "${ROWS:-}" ]; then
  for r in $ROWS; do
    case $r in
      */*) runs+=("model:$WEIGHTS:${r%%/*}:${r#*/}") ;;
      *) runs+=("model:$WEIGHTS:full:$r") ;;
    esac
  done
elif [ "$WEIGHTS" != none ]; then
  rows_kind=${MODEL_ROWS:-all}
  runs+=("model:$WEIGHTS:full:prior:0.5:consistent" "model:$WEIGHTS:full:prior:0.5:none")
  [ "$rows_kind" = prior ] || runs+=("model:$WEIGHTS:full:refined:0.5:none" "model:$WEIGHTS:full:refined:0.5:consistent" "model:$WEIGHTS:full:refined-on-prior:0.5:consistent")
  [ "$rows_kind" != all ] || runs+=("model:$WEIGHTS:without3d:prior:0.5:none" "model:$WEIGHTS:without-shdr:refined:0.5:none")
fi
[ -n "$INIT" ] && runs+=("model:$INIT:full:prior:0.5:none")
rows=()
SPLIT=${SPLIT:-eval}
for d in "$OUT"/"$SPLIT"/*/; do
  d=${d%/}
  splat=$d/${SPLAT:-scene}.ply
  [ -f "$splat" ] || continue
  prefix=; [ "${SPLAT:-scene}" = scene ] || prefix="m2s-"
  name=$(basename "$d")
  for run in "${runs[@]}"; do
    # A "+auto" suffix (any row) keeps the automatic settings (no --splat surface); a
    # "+carve" suffix fuses with --free-space carve.
    auto=
    case $run in *+auto) run=${run%+auto}; auto=1 ;; esac
    carve=
    case $run in *+carve) run=${run%+carve}; carve=1 ;; esac
    # A model row with an "@W" suffix meshes with --min-weight W.
    mw=
    case $run in model:*@*) mw=${run##*@}; run=${run%@*} ;; esac
    IFS=: read -r depth w abl fuse conf check agree weight rejected <<< "$run"
    if [ "$depth" = model ]; then
      label="model $(basename "$w" .safetensors) $abl, $fuse depth, confidence >= $conf"; key="net-$(basename "$w" .safetensors)-$abl-$fuse-$conf"
      [ "$check" = none ] || { label+=", $check check"; key+="-$check"; }
      extra=(--depth model --weights "$w" --ablation "$abl" --model-fuse "$fuse" --min-confidence "$conf" --model-check "$check")
      # The fourth field: the agreement of prior-where-agreeing, or the trust region
      # (--model-reach) of the rules that move the prior by D*.
      case $fuse in
        refined-near-prior|refined-where-doubted|refined-one-sided)
          [ -z "${agree:-}" ] || { label+=", trust region $agree"; key+="-reach$agree"; extra+=(--model-reach "$agree"); } ;;
        *) [ -z "${agree:-}" ] || { label+=", agreement $agree"; key+="-agree$agree"; extra+=(--model-agreement "$agree"); } ;;
      esac
      weight=${weight:-uniform}
      extra+=(--model-weight "$weight")
      [ "$weight" = uniform ] || { label+=", $weight weights"; key+="-w$weight"; }
      rejected=${rejected:-dropped}
      extra+=(--model-rejected "$rejected")
      [ "$rejected" = dropped ] || { label+=", rejected pixels as $rejected"; key+="-r$rejected"; }
    else
      # "DEPTH@W": the depth source with the mesh's weight threshold at W (--min-weight),
      # the fair baseline for confidence weights (up to 2 a pixel).
      case $depth in
        *@*) label="$depth (--min-weight ${depth#*@})"; key="${depth%@*}-mw${depth#*@}"; extra=(--depth "${depth%@*}" --min-weight "${depth#*@}") ;;
        *) label=$depth; key=$depth; extra=(--depth "$depth") ;;
      esac
    fi
    [ -z "$mw" ] || { label+=", --min-weight $mw"; key+="-mw$mw"; extra+=(--min-weight "$mw"); }
    [ -z "$carve" ] || { label+=", free space carved"; key+="-carve"; extra+=(--free-space carve); }
    if [ -n "$auto" ]; then label+=", automatic settings"; key+="-auto"; else extra+=(--splat surface); fi
    m="$d/eval-$prefix$key.ply"; s="$d/eval-$prefix$key.json"
    if [ ! -f "$s" ]; then
      t0=$(date +%s.%N)
      "$BIN" mesh "$splat" --cameras "$d/cameras.json" "${extra[@]}" "${MESH_OPTS[@]}" -o "$m" > "$d/eval-$prefix$key.log" 2>&1 \
        || { echo "mesh $name $label failed: see $d/eval-$prefix$key.log" >&2; exit 1; }
      t1=$(date +%s.%N)
      views=$(python3 -c "import json; print(len(json.load(open('$d/cameras.json'))))" 2>/dev/null || echo 64)
      a=$("$BIN" eval "$m" --gt "$d/gt.obj" --crop-to-gt 0.05 --thresholds 0.005,0.01 --samples 100000 --json 2>/dev/null)
      b=$("$BIN" eval "$m" --gt "$d/gt.obj" --crop-to-gt 0.05 --thresholds 0.005,0.01 --samples 100000 --seen-from "$d/cameras.json" --json 2>/dev/null)
      python3 - "$a" "$b" "$t0" "$t1" "$views" > "$s.tmp" <<'PY'
import json, sys
a, b = json.loads(sys.argv[1]), json.loads(sys.argv[2])
t = (float(sys.argv[4]) - float(sys.argv[3])) / int(sys.argv[5])
f = lambda r: [x["fscore"] for x in r["fscores"]]
print(json.dumps({"chamfer": a["chamfer"], "f005": f(a)[0], "f01": f(a)[1], "chamfer_seen": b["chamfer"], "f01_seen": f(b)[1], "s_per_view": t}))
PY
      mv "$s.tmp" "$s"
    fi
    rows+=("$name|$label|$(cat "$s")")
  done
done
python3 - "${rows[@]}" <<'PY'
import json, sys
from collections import defaultdict
rows = [r.split("|", 2) for r in sys.argv[1:]]
by = defaultdict(dict)
labels = []
for scene, label, js in rows:
    by[scene][label] = json.loads(js)
    if label not in labels:
        labels.append(label)
print("| depth | " + " | ".join(f"{s} Chamfer | F@0.005 | F@0.01" for s in by) + " | mean Chamfer | mean F@0.005 | mean F@0.01 | mean seen Chamfer | mean seen F@0.01 | s/view |")
print("|---" * (2 + 3 * len(by) + 5) + "|")
for l in labels:
    cells, ch, f5, f1, t, cs, fs = [], [], [], [], [], [], []
    for s in by:
        r = by[s].get(l)
        if r is None:
            cells.append("- | - | -"); continue
        cells.append(f"{r['chamfer']:.5f} | {r['f005']:.3f} | {r['f01']:.3f}")
        ch.append(r["chamfer"]); f5.append(r["f005"]); f1.append(r["f01"]); t.append(r["s_per_view"])
        if "chamfer_seen" in r:
            cs.append(r["chamfer_seen"]); fs.append(r["f01_seen"])
    m = lambda v: sum(v) / len(v) if v else float("nan")
    print(f"| {l} | " + " | ".join(cells) + f" | {m(ch):.5f} | {m(f5):.3f} | {m(f1):.3f} | {m(cs):.5f} | {m(fs):.3f} | {m(t):.2f} |")
PY
