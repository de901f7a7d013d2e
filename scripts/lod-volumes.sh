#!/usr/bin/env bash
# Builds the volumes of BENCHMARKS.md's "Transmittance at a level of detail" into the folder
# given (default lod-volumes/), with the release binary (built when missing). Needs NumPy.
# - validation/ (where every choice of the level-of-detail methods was made): the trefoil tube
#   and the pinched superellipsoid of scripts/test-meshes.py, each at 256 voxels as a surface
#   (one voxel transmits 0.8) and as a translucent solid (σ = 3 / the mesh's extent), and two
#   multi-octave clouds at 256³ (seeds 8 and 77, σ 3);
# - test/ (reported only): the four meshes of ../shared/models and a thin closed shell (an
#   ellipsoid), both ways, two multi-octave clouds at 256³ (seeds 101 and 202, σ 3), and spot's
#   surface at 512 for time.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
voxtau="$here/../target/release/voxtau"
[ -x "$voxtau" ] || cargo build --release -p voxtau-cli --manifest-path "$here/../Cargo.toml"
out="${1:-lod-volumes}"
models="${SHARED_MODELS:-$here/../../shared/models}"
mkdir -p "$out/validation" "$out/test"
out="$(cd "$out" && pwd)"
python3 "$here/test-meshes.py" "$out/validation"
python3 - "$out/test/shell.obj" <<'PY'
# A thin closed shell: an ellipsoid of radii 1, 0.7, 0.45, a subdivided icosahedron.
import sys
import numpy as np
t = (1 + 5 ** 0.5) / 2
v = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t),
     (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
f = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4),
     (11, 10, 2), (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9),
     (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
v = [np.array(p, float) / np.linalg.norm(p) for p in v]
for _ in range(5):
    cache, nf = {}, []
    def mid(a, b):
        k = (min(a, b), max(a, b))
        if k not in cache:
            m = v[a] + v[b]
            v.append(m / np.linalg.norm(m))
            cache[k] = len(v) - 1
        return cache[k]
    for a, b, c in f:
        ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
        nf += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
    f = nf
with open(sys.argv[1], "w") as out:
    for p in v:
        out.write("v %.6f %.6f %.6f\n" % (p[0], 0.7 * p[1], 0.45 * p[2]))
    for a, b, c in f:
        out.write("f %d %d %d\n" % (a + 1, b + 1, c + 1))
PY
mesh() {  # mesh OBJ NAME DIR RES: both voxelisations
    local extent
    extent=$(python3 -c "
import sys, numpy as np
v = np.array([[float(x) for x in l.split()[1:4]] for l in open(sys.argv[1]) if l.startswith('v ')])
print((v.max(0) - v.min(0)).max())" "$1")
    "$voxtau" -q voxelize --mesh "$1" --res "$4" --mode surface \
        --sigma "$(python3 -c "import math; print(math.log(1.25) * $4 / $extent)")" --out "$3/$2_surface$4.vol"
    "$voxtau" -q voxelize --mesh "$1" --res "$4" --mode solid \
        --sigma "$(python3 -c "print(3 / $extent)")" --out "$3/$2_solid$4.vol"
}
for m in trefoil pinched; do mesh "$out/validation/$m.obj" "$m" "$out/validation" 256; done
for seed in 8 77; do
    "$voxtau" -q generate --shape octave-cloud --res 256 --sigma 3 --seed "$seed" --out "$out/validation/cloud$seed.vol"
done
for m in stanford-bunny spot teapot suzanne; do mesh "$models/$m.obj" "$m" "$out/test" 256; done
mesh "$out/test/shell.obj" shell "$out/test" 256
for seed in 101 202; do
    "$voxtau" -q generate --shape octave-cloud --res 256 --sigma 3 --seed "$seed" --out "$out/test/cloud$seed.vol"
done
mesh "$models/spot.obj" spot "$out/test" 512
rm -f "$out/test/spot_solid512.vol"
