#!/usr/bin/python3
"""Writes the .vdb fixtures voxtau's OpenVDB reader is tested against, with OpenVDB itself.

Run with Debian's system Python, which has the reference implementation's bindings:

    apt-get install python3-openvdb
    /usr/bin/python3 voxel-grid/tests/data/vdb/make_fixtures.py

For each fixture NAME.vdb it writes, it also writes what OpenVDB reads back from that file, so the
expectations come from the reference implementation and not from voxtau:

NAME.json: per grid, the active bounding box (index space, inclusive), the world-space box of
those voxels (voxel centres at integer index coordinates, so the box runs from
index_to_world(min - 0.5) to index_to_world(max + 0.5)), the background, and every stored value
that is not the background, as [index min, index max, value] (a voxel, or a tile's box).

Seeded: running it twice writes the same arrays (the .vdb bytes hold a random UUID).
"""
import json
import os

import numpy as np
import pyopenvdb as vdb

HERE = os.path.dirname(os.path.abspath(__file__))
rng = np.random.default_rng(20261217)


def grid_from_array(name, array_xyz, origin=(0, 0, 0), voxel_size=1.0, translation=(0, 0, 0),
                    half=False, background=0.0):
    """A FloatGrid holding array_xyz[i, j, k] at index (origin + (i, j, k)); zeros inactive."""
    grid = vdb.FloatGrid(background)
    grid.copyFromArray(array_xyz.astype(np.float32), ijk=origin, tolerance=0.0)
    grid.name = name
    xform = vdb.createLinearTransform(voxelSize=voxel_size)
    xform.translate(translation)
    grid.transform = xform
    grid.saveFloatAsHalf = half
    return grid


def expectations(path):
    """What OpenVDB reads back from path, per grid: its boxes, background, and every value that
    differs from the background (leaf voxels and tiles, active or not) as an index box."""
    out = {}
    for grid in vdb.readAll(path)[0]:
        lo, hi = grid.evalActiveVoxelBoundingBox()
        values = [[list(item["min"]), list(item["max"]), item["value"]]
                  for item in grid.citerAllValues() if item["value"] != grid.background]
        out[grid.name] = {
            "index_min": list(lo), "index_max": list(hi),
            "world_min": list(grid.transform.indexToWorld(tuple(c - 0.5 for c in lo))),
            "world_max": list(grid.transform.indexToWorld(tuple(c + 0.5 for c in hi))),
            "active_voxels": grid.activeVoxelCount(),
            "background": grid.background,
            "values": values,
        }
    return out


def write(name, grids):
    path = os.path.join(HERE, f"{name}.vdb")
    vdb.write(path, grids=grids)
    with open(os.path.join(HERE, f"{name}.json"), "w") as f:
        json.dump(expectations(path), f, sort_keys=True)
        f.write("\n")


# Dense-ish: a 13x9x6 block of random σ (some zeros), one leaf boundary crossed per axis.
block = rng.uniform(0.0, 4.0, (13, 9, 6)) * (rng.uniform(size=(13, 9, 6)) > 0.2)
write("block", [grid_from_array("density", block, origin=(3, 5, 6), voxel_size=0.25)])

# Sparse: a few voxels far apart, in different leaves, internal nodes and root children,
# negative coordinates included.
sparse = vdb.FloatGrid(0.0)
sparse.name = "density"
acc = sparse.getAccessor()
for ijk, value in [((0, 0, 0), 1.5), ((40, 3, 17), 2.25), ((-9, 130, 5), 0.75),
                   ((200, -70, 300), 3.0), ((7, 7, 7), 0.125)]:
    acc.setValueOn(ijk, value)
write("sparse", [sparse])

# Several grids in one file, the one voxtau reads by default not first.
temperature = grid_from_array("temperature", rng.uniform(300, 400, (4, 4, 4)), background=293.0)
density = grid_from_array("density", rng.uniform(0, 2, (5, 3, 7)), origin=(-2, 0, 1))
smoke = grid_from_array("smoke", rng.uniform(0, 1, (2, 2, 9)), origin=(10, 10, 10))
write("several", [temperature, density, smoke])

# Half precision on disk.
write("half", [grid_from_array("density", rng.uniform(0, 8, (10, 11, 12)), half=True)])

# A translated transform with a voxel size that is not a power of two, and an active tile:
# an 8^3 region of constant σ that OpenVDB prunes into a tile of a level-1 node.
tiled = grid_from_array("density", rng.uniform(0.5, 1.0, (3, 4, 5)), origin=(-20, -3, 2),
                        voxel_size=0.1, translation=(1.5, -2.0, 0.25))
tiled.fill((8, 8, 8), (15, 15, 15), 2.5, active=True)
tiled.prune()
write("translated", [tiled])

# What voxtau refuses: a rotated transform, and a vector grid.
rotated = grid_from_array("density", np.ones((2, 2, 2)))
xform = vdb.createLinearTransform(voxelSize=0.5)
xform.rotate(0.3, vdb.Axis.Z)
rotated.transform = xform
vdb.write(os.path.join(HERE, "rotated.vdb"), grids=[rotated])
vector = vdb.Vec3SGrid()
vector.name = "density"
vector.getAccessor().setValueOn((1, 2, 3), (1.0, 2.0, 3.0))
vdb.write(os.path.join(HERE, "vector.vdb"), grids=[vector])

# Far from the origin: a 10x12x14 block of voxel size 0.1 at index z = -2,000,000, whose world
# box (z near -200,000) f32 cannot hold to the voxel size.
far = rng.uniform(0.5, 3.0, (10, 12, 14))
write("far", [grid_from_array("density", far, origin=(0, 0, -2000000), voxel_size=0.1)])

# One active root tile (4096³ voxels of σ 1): no leaves, no internal nodes.
root = vdb.FloatGrid(0.0)
root.name = "density"
root.fill((0, 0, 0), (4095, 4095, 4095), 1.0, True)
write("roottile", [root])
