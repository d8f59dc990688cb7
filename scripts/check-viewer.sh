#!/usr/bin/env bash
# Opens a recording (default: the demo's, out/demo.rrd) in the real Rerun viewer (PyPI
# rerun-sdk 0.36.3) under Xvfb with Mesa's software Vulkan driver, waits for it to load,
# and saves a screenshot (out/viewer.png); fails when the viewer exits early or the window
# stays blank. Not part of the test command: it needs network access for apt and pip.
#
# Why a newer lavapipe: the viewer asks for a transparent (32-bit) X11 window, and
# Debian 12's Mesa 22.3 lavapipe never presents into one (the window keeps whatever was
# on screen; with MESA_VK_WSI_DEBUG=sw it is black), while its GL driver cannot render to
# R32Float, which the viewer needs. Mesa 25 from bookworm-backports presents correctly.
# It is unpacked under $CACHE and used through VK_ICD_FILENAMES only: the system's Mesa
# (which the GPU tests run on) is not touched.
#   scripts/check-viewer.sh [RECORDING.rrd] [SCREENSHOT.png]
set -euo pipefail
cd "$(dirname "$0")/.."
RRD=${1:-out/demo.rrd}
SHOT=${2:-out/viewer.png}
WAIT=${VIEWER_WAIT_S:-45}
CACHE=${CACHE:-$HOME/.cache/anygs2mesh-viewer}
[ -f "$RRD" ] || { echo "no recording at $RRD (run: cargo run --release -- demo)" >&2; exit 1; }
need=()
for t in Xvfb:xvfb import:imagemagick xwininfo:x11-utils; do
  command -v "${t%%:*}" >/dev/null || need+=("${t#*:}")
done
if [ ${#need[@]} -gt 0 ]; then
  sudo=""; [ "$(id -u)" = 0 ] || sudo=sudo
  $sudo apt-get install -y -q "${need[@]}" >/dev/null
fi
VENV=.venv-test
if [ ! -x "$VENV/bin/rerun" ]; then
  python3 -m venv "$VENV"
  "$VENV/bin/pip" install -q "rerun-sdk==0.36.3"
fi
LIB="$CACHE/root/usr/lib/x86_64-linux-gnu"
if [ ! -f "$LIB/libvulkan_lvp.so" ]; then
  mkdir -p "$CACHE"
  tmp=$(mktemp -d)
  echo "deb http://deb.debian.org/debian bookworm-backports main" > "$tmp/bp.list"
  opts=(-o Dir::Etc::sourcelist="$tmp/bp.list" -o Dir::Etc::sourceparts=- -o Dir::State::Lists="$tmp/lists" -o Dir::Cache="$tmp/cache")
  mkdir -p "$tmp/lists/partial" "$tmp/cache/archives/partial"
  apt-get "${opts[@]}" update -q >/dev/null 2>&1
  (cd "$tmp" && apt-get "${opts[@]}" download -q mesa-vulkan-drivers/bookworm-backports libdrm2/bookworm-backports libdrm-amdgpu1/bookworm-backports >/dev/null 2>&1)
  for f in "$tmp"/*.deb; do dpkg -x "$f" "$CACHE/root"; done
  rm -rf "$tmp"
fi
sed "s|\"libvulkan_lvp.so\"|\"$LIB/libvulkan_lvp.so\"|" "$CACHE/root/usr/share/vulkan/icd.d/lvp_icd.json" > "$CACHE/lvp_icd.json"
display=:$((90 + RANDOM % 100))
Xvfb "$display" -screen 0 1280x800x24 -nolisten tcp >/dev/null 2>&1 &
xvfb=$!
viewer=""
trap 'kill $viewer $xvfb 2>/dev/null || true; rm -rf "${state:-}"' EXIT
sleep 2
# A fresh viewer state: no blueprint saved by an earlier session can stand in for the
# one the recording carries.
state=$(mktemp -d)
export DISPLAY=$display XDG_RUNTIME_DIR=$state/run XDG_DATA_HOME=$state/data XDG_CONFIG_HOME=$state/config XDG_CACHE_HOME=$state/cache
mkdir -p "$XDG_RUNTIME_DIR" && chmod 700 "$XDG_RUNTIME_DIR"
VK_ICD_FILENAMES="$CACHE/lvp_icd.json" LD_LIBRARY_PATH="$LIB" "$VENV/bin/rerun" "$RRD" > "$SHOT.log" 2>&1 &
viewer=$!
sleep "$WAIT"
kill -0 $viewer 2>/dev/null || { echo "the viewer exited early: see $SHOT.log" >&2; exit 1; }
xwininfo -root -tree | grep -q '"Rerun"' || { echo "no Rerun window on $display" >&2; exit 1; }
mkdir -p "$(dirname "$SHOT")"
import -window root "$SHOT.tmp.png"
mv "$SHOT.tmp.png" "$SHOT"
# A loaded viewer shows panels, text and the scene: far from one flat colour.
std=$(convert "$SHOT" -colorspace Gray -format '%[fx:standard_deviation]' info:)
python3 -c "import sys; s = float('$std'); print(f'screenshot {sys.argv[1]}: grey standard deviation {s:.3f}'); sys.exit(0 if s > 0.05 else 1)" "$SHOT" \
  || { echo "the viewer's window is blank (see $SHOT)" >&2; exit 1; }
grep -E "adapter backend" "$SHOT.log" | sed 's/\x1b\[[0-9;]*m//g' | sed 's/.*INFO //' || true
