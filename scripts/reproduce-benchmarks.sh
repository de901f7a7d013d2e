#!/usr/bin/env bash
# Reruns the benchmarks BENCHMARKS.md reports, into bench-out/ (a release build first). The
# peers of the codec benchmark need `apt-get install libnanovdb-tools xz-utils zstd zfp hyperfine time`
# and `pip install pysz` (SZ3, for the `python3` on the PATH);
# the meshes come from ../shared/models and scripts/test-meshes.py (NumPy). About an hour on a
# 2-core machine; the cube-model training it does not rerun (see docs/models.md).
set -euo pipefail
cd "$(dirname "$0")/.."
root="$PWD"
cargo build --release -p voxtau-cli
voxtau="$PWD/target/release/voxtau"
shared="$PWD/../shared/models"
out="${1:-bench-out}"
mkdir -p "$out"
cd "$out"

# The exact tracer, and its sparse walk against the dense one (the 2048³ volume from file to
# render is scripts/sparse-2048.sh: another hour, 10 GB of disk).
"$voxtau" bench trace --rays 500000 --runs 5 --mesh "$shared/stanford-bunny.obj" > trace.md
"$voxtau" bench sparse --res 256 --seed 11 --occupancy 0.05,0.2,0.6 --rays 500000 --runs 5 > sparse.md

# The voxeliser: whole commands.
hyperfine -N -w 3 -r 30 -L res 64,128,256 --export-markdown voxelize.md \
  "$voxtau -q voxelize --mesh $shared/stanford-bunny.obj --res {res} --mode solid --out bunny-{res}.vol"

# The test volumes of the codec benchmark (validation volumes are not reported).
"$voxtau" -q voxelize --mesh "$shared/stanford-bunny.obj" --res 64 --mode solid --sigma 30 --out bunny.vol
for mesh in spot teapot suzanne; do
  "$voxtau" -q voxelize --mesh "$shared/$mesh.obj" --res 64 --mode solid --sigma 3 --out "$mesh.vol"
done
"$voxtau" -q generate --shape cloud --res 64 --sigma 8 --seed 5 --out smooth.vol
"$voxtau" -q generate --shape octave-cloud --res 128 --sigma 3 --seed 3 --out oc128.vol
"$voxtau" -q generate --shape octave-cloud --res 256 --sigma 3 --seed 11 --out oc256.vol
for v in bunny spot teapot suzanne smooth oc128 oc256; do
  "$voxtau" -q bench codec --grid "$v.vol" --out "codec-$v" > /dev/null
done

# The test set no design choice looked at: the codec, and the brick model against its control
# and the linear code.
"$root/scripts/test-volumes.sh" "$PWD/test-volumes"
for v in trefoil pinched trefoil-shell cloud31 oc128s41 oc256s43; do
  "$voxtau" -q bench codec --grid "test-volumes/$v.vol" --out "codec-test-$v" > /dev/null
done
for v in trefoil pinched trefoil-shell cloud31 oc128s41; do
  for method in neural linear; do
    "$voxtau" -q compare --grid "test-volumes/$v.vol" --method "$method" --views 3 --size 256x256 --out "cmp-$v-$method"
  done
  "$voxtau" -q bench tradeoff --grid "test-volumes/$v.vol" --bricks 8 --runs 1 --compression 25,40,50,100 --out "sweep-$v"
done

# The cube models on their test set (the committed models; training is in docs/models.md).
"$voxtau" -q dataset --sizes 1,2,4,8,16 --volumes 800 --queries-per-volume 256 --seed 20261218 --out cube-test
"$voxtau" eval --model "$root/models/cube.safetensors" --data cube-test > eval-cube.md
"$voxtau" eval --model "$root/models/paper.safetensors" --data cube-test > eval-paper.md

# Tracing from the compact file: cold renders, peak memory, warm views.
"$voxtau" -q encode --grid oc256.vol --out oc256.vtx --max-error 0.001
hyperfine -N --warmup 2 --runs 15 --export-json render.json \
  "$voxtau -q render --grid oc256.vol --phi 30 --theta 60 --out a.exr" \
  "$voxtau -q render --grid oc256.vtx --phi 30 --theta 60 --out b.exr" \
  "$voxtau -q render --grid oc256.vtx --cache-bytes 8000000 --phi 30 --theta 60 --out c.exr"
for grid in "oc256.vol" "oc256.vtx" "oc256.vtx --cache-bytes 8000000"; do
  # shellcheck disable=SC2086
  /usr/bin/time -v "$voxtau" -q render --grid $grid --phi 30 --theta 60 --out d.exr 2>&1 |
    grep "Maximum resident" | sed "s|^|$grid: |"
done
# Warm: the exact render's seconds per view, 11 alternating runs, medians.
for run in $(seq 11); do
  for grid in oc256.vol oc256.vtx; do
    "$voxtau" -q compare --grid "$grid" --views 3 --size 512x512 --method linear --out "compare-$grid-$run"
  done
done
python3 - <<'PY'
import json, statistics
for grid in ["oc256.vol", "oc256.vtx"]:
    views = [[json.load(open(f"compare-{grid}-{run}/summary.json"))["views"][v]["exact_seconds"]
              for run in range(1, 12)] for v in range(3)]
    print(grid, "exact seconds per view (medians):", [round(statistics.median(v), 4) for v in views])
PY

# Compositing: run time against error as the grid grows.
for n in 64 128 256; do
  "$voxtau" -q generate --shape octave-cloud --res "$n" --sigma 3 --seed 1 --out "oc$n-seed1.vol"
  "$voxtau" -q bench tradeoff --grid "oc$n-seed1.vol" --bricks 8 --runs 3 --compression 25,40,100 --out "tradeoff-$n"
done

# The brick compositor against the exact tracer, whole commands on a 1024² render.
hyperfine -N -w 1 -r 9 --export-json render-neural.json \
  "$voxtau -q render --grid oc256.vol --phi 30 --theta 60 --size 1024x1024 --out exact.png" \
  "$voxtau -q render --grid oc256.vol --method neural --phi 30 --theta 60 --size 1024x1024 --out neural.png"

# Fuzzing, long runs.
cd "$root"
VOXTAU_FUZZ_CASES=1000000 VOXTAU_FUZZ_SEED=77 cargo test --release -p voxtau-tests --test fuzz fuzz_vtx -- --nocapture
VOXTAU_FUZZ_CASES=300000 VOXTAU_FUZZ_SEED=20261215 cargo test --release -p voxtau-tests --test fuzz -- --nocapture
