"""The Python module against the CLI on the same inputs: the exact tracer bit for bit, the
compositor and the renderer to the CLI's answers, and NumPy round trips through every format."""

import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

import voxtau

ROOT = Path(__file__).resolve().parents[2]


def cli() -> str:
    """The voxtau binary: $VOXTAU_BIN, or one the workspace built."""
    if os.environ.get("VOXTAU_BIN"):
        return os.environ["VOXTAU_BIN"]
    for profile in ("release", "debug"):
        p = ROOT / "target" / profile / "voxtau"
        if p.exists():
            return str(p)
    found = shutil.which("voxtau")
    if found is None:
        pytest.fail("no voxtau binary: build it with cargo or set VOXTAU_BIN")
    return found


def run(*args) -> None:
    subprocess.run([cli(), "--quiet", *map(str, args)], check=True)


def varied_sigma(shape, seed=1):
    rng = np.random.default_rng(seed)
    sigma = rng.uniform(0.0, 6.0, shape).astype(np.float32)
    sigma[rng.uniform(size=shape) < 0.3] = 0.0
    return sigma


def rays_through(lo, hi, n=2000, seed=2):
    rng = np.random.default_rng(seed)
    lo, hi = np.array(lo, float), np.array(hi, float)
    target = lo + (hi - lo) * rng.uniform(size=(n, 3))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    origin = target - 3.0 * np.linalg.norm(hi - lo) * d
    return np.hstack([origin, d])


@pytest.fixture
def grid():
    return voxtau.Grid(varied_sigma((12, 10, 16)), lo=(-1.0, 0.5, 2.0), hi=(1.0, 1.75, 3.5))


def test_exact_trace_is_bit_identical_to_the_cli(tmp_path, grid):
    grid.write(tmp_path / "g.vol")
    rays = rays_through(grid.lo, grid.hi)
    np.save(tmp_path / "rays.npy", rays)
    run("trace", "--grid", tmp_path / "g.vol", "--rays", tmp_path / "rays.npy",
        "--out", tmp_path / "out.npy")
    want = np.load(tmp_path / "out.npy")
    got = grid.trace(rays)
    assert got.shape == (len(rays), 3) and got.dtype == np.float64
    assert np.array_equal(got, want)
    # Beer-Lambert holds on the columns, and some rays cross the grid.
    assert np.allclose(got[:, 0], np.exp(-got[:, 1]))
    assert got[:, 2].sum() > 100
    # float32 rays are read as the CLI reads a float32 .npy.
    np.save(tmp_path / "rays32.npy", rays.astype(np.float32))
    run("trace", "--grid", tmp_path / "g.vol", "--rays", tmp_path / "rays32.npy",
        "--out", tmp_path / "out32.npy")
    assert np.array_equal(grid.trace(rays.astype(np.float32)), np.load(tmp_path / "out32.npy"))


def test_compositor_answers_as_the_cli(tmp_path):
    grid = voxtau.Grid(varied_sigma((32, 32, 32), seed=5) * 0.5)
    grid.write(tmp_path / "g.vol")
    rays = rays_through(grid.lo, grid.hi, n=3000)
    np.save(tmp_path / "rays.npy", rays)
    for method, kwargs, flags in [
        ("neural", {}, []),
        ("neural", {"latent_bits": 32, "max_bytes": 0}, ["--latent-bits", "32", "--max-bytes", "0"]),
        ("linear", {"brick": 4}, ["--brick", "4"]),
    ]:
        run("trace", "--grid", tmp_path / "g.vol", "--rays", tmp_path / "rays.npy",
            "--out", tmp_path / "out.npy", "--method", method, *flags)
        comp = voxtau.Compositor(grid, method=method, **kwargs)
        assert np.array_equal(comp.trace(rays), np.load(tmp_path / "out.npy")), (method, kwargs)
        stats = comp.stats
        assert stats["dense_bytes"] == 32 ** 3 * 4 and stats["bricks"] > 0
        assert 0 < stats["representation_bytes"] < stats["dense_bytes"]


def test_render_matches_the_cli_exr(tmp_path, grid):
    import mitsuba as mi  # reads the EXR; installed by .ci/run

    mi.set_variant("scalar_rgb")
    grid.write(tmp_path / "g.vol")
    run("render", "--grid", tmp_path / "g.vol", "--phi", 30, "--theta", 60, "--size", "40x24",
        "--out", tmp_path / "v.exr")
    want = np.array(mi.Bitmap(str(tmp_path / "v.exr")), dtype=np.float32)
    got = grid.render(30.0, 60.0, 40, 24)
    assert got.shape == (24, 40)
    assert np.array_equal(got, want.reshape(24, 40, -1)[:, :, 0])


def beams_through(lo, hi, width, n=300, seed=4):
    rays = rays_through(lo, hi, n=n, seed=seed)
    return np.hstack([rays, np.full((n, 1), width)])


def test_beams_answer_as_the_cli_for_every_method(tmp_path):
    # A grid of cubic voxels (the level-of-detail methods need them) in a box f32 holds exactly
    # (a .vol stores it in f32), beams 3 voxels wide.
    grid = voxtau.Grid(varied_sigma((24, 24, 24), seed=7), lo=(0, 0, 0), hi=(1.5, 1.5, 1.5))
    grid.write(tmp_path / "g.vol")
    beams = beams_through(grid.lo, grid.hi, width=0.1875)
    np.save(tmp_path / "beams.npy", beams)
    trace = ["trace", "--grid", tmp_path / "g.vol", "--rays", tmp_path / "beams.npy"]
    run(*trace, "--samples", 3, "--out", tmp_path / "exact.npy")
    got = grid.trace(beams, samples=3)
    assert np.array_equal(got, np.load(tmp_path / "exact.npy"))
    # The mean τ of 3 × 3 rays lies in [0, 1]; the occluded fraction is a ninth at a time.
    assert np.all((got[:, 0] >= 0) & (got[:, 0] <= 1))
    assert np.allclose(got[:, 2] * 9, np.round(got[:, 2] * 9))
    for method in ("lod", "lod-learned", "lod-mip", "lod-table", "lod-gamma"):
        run(*trace, "--method", method, "--out", tmp_path / f"{method}.npy")
        lod = voxtau.Lod(grid, method=method)
        assert np.array_equal(lod.trace(beams), np.load(tmp_path / f"{method}.npy")), method
    # Rays (six columns) through a level-of-detail method are traced exactly.
    rays = beams[:, :6]
    assert np.array_equal(voxtau.Lod(grid, method="lod-mip").trace(rays), grid.trace(rays))


def test_lod_render_matches_the_cli_exr(tmp_path):
    import mitsuba as mi

    mi.set_variant("scalar_rgb")
    grid = voxtau.Grid(varied_sigma((32, 32, 32), seed=8) * 0.3)
    grid.write(tmp_path / "g.vol")
    run("render", "--grid", tmp_path / "g.vol", "--phi", 30, "--theta", 60, "--footprint", 4,
        "--method", "lod-learned", "--out", tmp_path / "v.exr")
    want = np.array(mi.Bitmap(str(tmp_path / "v.exr")), dtype=np.float32)
    got = voxtau.Lod(grid, method="lod-learned").render(30.0, 60.0, footprint=4.0)
    assert got.shape == want.shape[:2]
    assert np.array_equal(got, want[:, :, 0])
    with pytest.raises(ValueError, match="footprint"):
        voxtau.Lod(grid).render(30.0, 60.0, 40)


def test_voxelize_matches_the_cli(tmp_path):
    mesh = tmp_path / "tetra.obj"
    mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    run("voxelize", "--mesh", mesh, "--res", 12, "--sigma", 2.5, "--out", tmp_path / "v.vol")
    want = voxtau.read_grid(tmp_path / "v.vol")
    got = voxtau.voxelize(mesh, 12, sigma=2.5)
    assert np.array_equal(got.sigma, want.sigma)
    assert (got.lo, got.hi) == (want.lo, want.hi)
    assert got.sigma.max() == np.float32(2.5) and (got.sigma > 0).sum() > 20


def test_numpy_round_trips_through_every_format(tmp_path):
    sigma = varied_sigma((5, 6, 7), seed=9) + np.float32(0.25)  # all positive: no empty border
    g = voxtau.Grid(sigma, lo=(0.0, 0.0, 0.0), hi=(1.75, 1.5, 1.25))
    assert g.resolution == (7, 6, 5)
    assert np.array_equal(g.sigma, sigma)
    # float64 and non-contiguous views are read in logical order, rounded to float32.
    wide = voxtau.Grid(sigma.astype(np.float64).transpose(0, 1, 2)[:, :, ::-1])
    assert np.array_equal(wide.sigma, sigma[:, :, ::-1])
    for name in ["g.vol", "g.npy", "g.vdb", "g.vtx"]:
        g.write(tmp_path / name)
        bounds = (0.0, 0.0, 0.0, 1.75, 1.5, 1.25) if name.endswith(".npy") else None
        back = voxtau.read_grid(tmp_path / name, bounds=bounds)
        assert np.array_equal(back.sigma, sigma), name
        assert np.allclose(back.lo, g.lo, atol=1e-6) and np.allclose(back.hi, g.hi, atol=1e-6)
    fixture = ROOT / "voxel-grid" / "tests" / "data" / "vdb" / "several.vdb"
    smoke = voxtau.read_grid(fixture, vdb_grid="smoke")
    assert smoke.resolution == (2, 2, 9)


def test_a_compact_file_reads_back_as_the_cli_encodes_and_decodes_it(tmp_path):
    rng = np.random.default_rng(4)
    sigma = (rng.uniform(0.0, 3.0, (24, 20, 18)) * (rng.uniform(size=(24, 20, 18)) < 0.6))
    g = voxtau.Grid(sigma.astype(np.float32), lo=(0.0, -1.0, 0.5), hi=(0.875, 0.0, 1.75))
    g.write(tmp_path / "g.vol")
    report = g.encode(tmp_path / "py.vtx", max_error=0.003)
    assert report["bytes"] == (tmp_path / "py.vtx").stat().st_size
    assert 0.0 < report["probe_wmape"] <= 0.003
    run("encode", "--grid", tmp_path / "g.vol", "--out", tmp_path / "cli.vtx", "--max-error", 0.003)
    assert (tmp_path / "py.vtx").read_bytes() == (tmp_path / "cli.vtx").read_bytes()
    run("convert", tmp_path / "cli.vtx", tmp_path / "decoded.vol")
    decoded = voxtau.read_grid(tmp_path / "py.vtx")
    assert np.array_equal(decoded.sigma, voxtau.read_grid(tmp_path / "decoded.vol").sigma)
    assert np.array_equal(decoded.sigma > 0, g.sigma > 0)  # occupancy is kept exactly
    assert not np.array_equal(decoded.sigma, g.sigma)  # but the values are quantised
    with pytest.raises(ValueError, match="exactly one"):
        g.encode(tmp_path / "x.vtx", max_bytes=1000, lossless=True)
    cut = tmp_path / "cut.vtx"
    cut.write_bytes((tmp_path / "py.vtx").read_bytes()[:-9])
    with pytest.raises(ValueError, match="truncated"):
        voxtau.read_grid(cut)


def test_a_grid_too_big_to_densify_is_held_sparse_and_traced_the_same(tmp_path):
    # Under a 900 KiB budget a 64³ grid's dense array (1 MiB) does not fit: it is read
    # sparse, traced and rendered as the dense grid is, and `.sigma` names the bytes it needs.
    sigma = np.zeros((64, 64, 64), np.float32)
    sigma[10:20, 30:50, 5:60] = varied_sigma((10, 20, 55), seed=3) + np.float32(0.5)
    sigma[40:64, 0:64, 0:64] = 1.5  # constant bricks
    dense = voxtau.Grid(sigma)
    dense.write(tmp_path / "g.vol")
    rays = rays_through((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), n=3000)
    np.save(tmp_path / "rays.npy", rays)
    script = f"""
import numpy as np, voxtau, sys
g = voxtau.read_grid({str(tmp_path / "g.vol")!r})
assert g.storage == "sparse", g.storage
np.save({str(tmp_path / "got.npy")!r}, g.trace(np.load({str(tmp_path / "rays.npy")!r})))
np.save({str(tmp_path / "img.npy")!r}, g.render(20.0, 50.0, 32, 24))
g.write({str(tmp_path / "back.vdb")!r})
try:
    g.sigma
except ValueError as e:
    print(e)
"""
    env = dict(os.environ, VOXTAU_MEMORY_LIMIT="900K")
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "1048576 bytes" in out.stdout, out.stdout
    assert dense.storage == "dense"
    assert np.array_equal(np.load(tmp_path / "got.npy"), dense.trace(rays))
    assert np.array_equal(np.load(tmp_path / "img.npy"), dense.render(20.0, 50.0, 32, 24))
    back = voxtau.read_grid(tmp_path / "back.vdb")  # its active box: from z = 10
    assert np.array_equal(back.sigma, sigma[10:]) and back.lo == (0.0, 0.0, 10 / 64)


def test_errors_are_python_exceptions_with_the_cli_message(tmp_path):
    with pytest.raises(ValueError, match="float32"):
        voxtau.Grid(np.zeros((2, 2), np.float32))
    with pytest.raises(ValueError, match="float32"):
        voxtau.Grid(np.zeros((2, 2, 2), np.int32))
    with pytest.raises(ValueError, match="sigma_t at voxel"):
        voxtau.Grid(np.full((2, 2, 2), -1.0, np.float32))
    g = voxtau.Grid(np.ones((2, 2, 2), np.float32))
    with pytest.raises(ValueError, match=r"shape \(n, 6\)"):
        g.trace(np.zeros((3, 5)))
    for width in (0.0, -1.0, np.nan, np.inf):
        with pytest.raises(ValueError, match="beam 0: beam width"):
            g.trace(np.array([[0, 0, 0, 1, 0, 0, width]], float))
    with pytest.raises(ValueError, match="rays per beam axis"):
        g.trace(np.array([[0, 0, 0, 1, 0, 0, 0.1]], float), samples=0)
    with pytest.raises(ValueError, match="none of"):
        voxtau.Lod(g, method="magic")
    with pytest.raises(ValueError, match="ray 1"):
        g.trace(np.array([[0, 0, 0, 1, 0, 0], [0, 0, 0, 0, 0, 0]], float))
    bad = tmp_path / "cut.vdb"
    fixture = ROOT / "voxel-grid" / "tests" / "data" / "vdb" / "block.vdb"
    bad.write_bytes(fixture.read_bytes()[:2000])
    with pytest.raises(ValueError) as python_error:
        voxtau.read_grid(bad)
    out = subprocess.run([cli(), "info", str(bad)], capture_output=True, text=True)
    assert out.returncode == 2
    assert out.stderr.strip() == f"voxtau: error: {python_error.value}"
    with pytest.raises(ValueError, match="no grid named 'fog'"):
        voxtau.read_grid(fixture, vdb_grid="fog")
    with pytest.raises(ValueError, match="neither"):
        voxtau.Compositor(g, method="magic")


def test_tracing_releases_the_gil():
    g = voxtau.Grid(varied_sigma((64, 64, 64), seed=3))
    rays = rays_through(g.lo, g.hi, n=400_000)
    ticks = 0
    worker = threading.Thread(target=g.trace, args=(rays,))
    worker.start()
    while worker.is_alive():
        ticks += 1
    worker.join()
    # With the GIL held for the whole call, this loop could not run while the rays are traced.
    assert ticks > 1000
