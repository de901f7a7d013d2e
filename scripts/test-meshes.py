# Writes the two test meshes of BENCHMARKS.md into the folder given (default: here): a tube
# around the trefoil knot and a pinched superellipsoid. Needs NumPy.
import os
import sys

import numpy as np

out = sys.argv[1] if len(sys.argv) > 1 else "."

def write(path, verts, faces):
    with open(path, "w") as f:
        for v in verts: f.write("v %.6f %.6f %.6f\n" % tuple(v))
        for a, b, c in faces: f.write("f %d %d %d\n" % (a + 1, b + 1, c + 1))

def grid_faces(nu, nv, wrap_v):
    faces = []
    for i in range(nu):
        for j in range(nv if wrap_v else nv - 1):
            a = i * nv + j; b = ((i + 1) % nu) * nv + j
            c = ((i + 1) % nu) * nv + (j + 1) % nv; d = i * nv + (j + 1) % nv
            faces += [(a, b, c), (a, c, d)]
    return faces

# Trefoil tube: parametric centre line, frame from a fixed up vector (the tangent is never vertical).
nu, nv, r = 600, 40, 0.55
t = np.linspace(0, 2 * np.pi, nu, endpoint=False)
c = np.stack([np.sin(t) + 2 * np.sin(2 * t), np.cos(t) - 2 * np.cos(2 * t), -np.sin(3 * t)], 1)
d = np.stack([np.cos(t) + 4 * np.cos(2 * t), -np.sin(t) + 4 * np.sin(2 * t), -3 * np.cos(3 * t)], 1)
T = d / np.linalg.norm(d, axis=1, keepdims=True)
N = np.cross(T, [0, 0, 1.0]); N /= np.linalg.norm(N, axis=1, keepdims=True)
B = np.cross(T, N)
s = np.linspace(0, 2 * np.pi, nv, endpoint=False)
verts = (c[:, None, :] + r * (np.cos(s)[None, :, None] * N[:, None, :] + np.sin(s)[None, :, None] * B[:, None, :])).reshape(-1, 3)
write(os.path.join(out, "trefoil.obj"), verts, grid_faces(nu, nv, True))

# Superellipsoid |x|^(2/e) + … with e = 2.6 in longitude and 0.6 in latitude: pinched, concave sides.
def spow(x, e): return np.sign(x) * np.abs(x) ** e
nu, nv = 160, 81
u = np.linspace(0, 2 * np.pi, nu, endpoint=False)
v = np.linspace(-np.pi / 2, np.pi / 2, nv)
U, Vv = np.meshgrid(u, v, indexing="ij")
e1, e2 = 0.6, 2.6
x = spow(np.cos(Vv), e1) * spow(np.cos(U), e2)
y = spow(np.cos(Vv), e1) * spow(np.sin(U), e2)
z = spow(np.sin(Vv), e1)
body = np.stack([x, y, 0.8 * z], -1)[:, 1:-1].reshape(-1, 3)  # rings without the poles
m = nv - 2
faces = grid_faces(nu, m, False)
south, north = len(body), len(body) + 1
for i in range(nu):
    i2 = (i + 1) % nu
    faces.append((south, i2 * m, i * m))
    faces.append((north, i * m + m - 1, i2 * m + m - 1))
write(os.path.join(out, "pinched.obj"), np.vstack([body, [[0, 0, -0.8], [0, 0, 0.8]]]), faces)
