#!/bin/sh
# Images of each method made by the product (CLI, GPU path on lavapipe).
set -e
# Run from the repository root after `cargo build -p renderer --bin renderer`.
B=target/debug/renderer
D=renderer/docs
mkdir -p $D
export XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-/tmp}
for m in raycast raycast-phong ics scs pi-ics pi-scs; do
  $B render --phantom heart --clean --phantom-size 128 --scene renderer/scenes/heart-soft.toml --method $m --slice-distance 1 --subsamples 2 --width 192 --height 192 --out $D/heart-$m.png 2>&1 | grep -v XDG | tail -1
done
$B render --phantom sphere-plane --clean --phantom-size 96 --scene renderer/scenes/sphere-plane.toml --width 192 --height 192 --out $D/sphere-plane-ics.png 2>&1 | grep -v XDG | tail -1
$B render --phantom sphere-plane --clean --phantom-size 96 --scene renderer/scenes/sphere-plane.toml --method pi-scs --slice-distance 2 --width 192 --height 192 --out $D/sphere-plane-pi-scs-d2.png 2>&1 | grep -v XDG | tail -1
$B render --phantom marschner-lobb --clean --phantom-size 64 --scene renderer/scenes/marschner-lobb.toml --width 192 --height 192 --out $D/marschner-lobb-ics.png 2>&1 | grep -v XDG | tail -1
$B render --phantom shell --clean --phantom-size 96 --scene renderer/scenes/shell.toml --width 192 --height 192 --out $D/shell-scs-backlight.png 2>&1 | grep -v XDG | tail -1
ls -la $D
