#!/usr/bin/env bash
# A volume bigger than this machine's memory from file to render: a 2048³ multi-octave cloud
# (32 GiB as dense f32) generated to a sparse .vdb, described, rendered exactly at 1024², encoded
# to a .vtx and rendered again from it, with the wMAPE between the two renders. Each step's wall
# time and peak RSS come from /usr/bin/time -v (apt-get install time). Needs about 10 GB of disk
# and 14 GB of memory (the encoder's peak); about an hour on a 2-core machine.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -p voxtau-cli
voxtau="$PWD/target/release/voxtau"
out="${1:-bench-out/sparse-2048}"
mkdir -p "$out"
cd "$out"

steps=()
step() {
  local name=$1
  shift
  /usr/bin/time -v "$@" > "$name.out" 2> "$name.time"
  local wall rss
  wall=$(sed -n 's/.*Elapsed (wall clock) time (h:mm:ss or m:ss): //p' "$name.time")
  rss=$(sed -n 's/.*Maximum resident set size (kbytes): //p' "$name.time")
  steps+=("| $name | $wall | $(awk -v k="$rss" 'BEGIN { printf "%.2f GB", k * 1024 / 1e9 }') |")
}

step generate "$voxtau" generate --shape octave-cloud --res 2048 --seed 11 --occupancy 0.15 \
  --out cloud.vdb
step info "$voxtau" info cloud.vdb
step render-exact "$voxtau" render --grid cloud.vdb --phi 30 --theta 60 --size 1024x1024 \
  --out exact.exr
step encode "$voxtau" encode --grid cloud.vdb --max-error 0.001 --out cloud.vtx
step render-vtx "$voxtau" render --grid cloud.vtx --cache-bytes 1G --phi 30 --theta 60 \
  --size 1024x1024 --out vtx.exr --against exact.exr

echo "| step | wall time | peak RSS |"
echo "| --- | --- | --- |"
printf '%s\n' "${steps[@]}"
echo
ls -l cloud.vdb cloud.vtx
grep occupancy info.out
grep against render-vtx.out
