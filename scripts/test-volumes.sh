#!/usr/bin/env bash
# Builds the test volumes of BENCHMARKS.md (the brick model's and the codec's test set: no design
# choice looked at them) into the folder given (default test-volumes/), with the release binary
# (built when missing). Needs NumPy for the meshes.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
voxtau="$here/../target/release/voxtau"
[ -x "$voxtau" ] || cargo build --release -p voxtau-cli --manifest-path "$here/../Cargo.toml"
mkdir -p "${1:-test-volumes}" && cd "${1:-test-volumes}"
python3 "$here/test-meshes.py" .
"$voxtau" -q voxelize --mesh trefoil.obj --res 64 --mode solid --sigma 3 --out trefoil.vol
"$voxtau" -q voxelize --mesh pinched.obj --res 64 --mode solid --sigma 30 --out pinched.vol
"$voxtau" -q voxelize --mesh trefoil.obj --res 64 --mode surface --sigma 3 --out trefoil-shell.vol
"$voxtau" -q generate --shape cloud --res 64 --sigma 8 --seed 31 --out cloud31.vol
"$voxtau" -q generate --shape octave-cloud --res 128 --sigma 3 --seed 41 --out oc128s41.vol
"$voxtau" -q generate --shape octave-cloud --res 256 --sigma 3 --seed 43 --out oc256s43.vol
