"""`voxtau export mitsuba` against Mitsuba 3 itself (scalar_rgb, from pip): the exported sensor's
pixel rays are `voxtau render`'s, and Mitsuba's transmittance estimate along them agrees with
`voxtau trace` within its own standard error."""

import numpy as np
import pytest

import voxtau
from test_voxtau import ROOT, run, varied_sigma

import mitsuba as mi  # installed by .ci/run beside the module: a missing Mitsuba fails, never skips

mi.set_variant("scalar_rgb")

CASES = [
    # (grid source, phi, theta, width, height)
    ("fixture", 30.0, 60.0, 48, 36),
    ("random", 200.0, 35.0, 32, 40),
]


def grid_file(tmp_path, source):
    if source == "fixture":
        return ROOT / "voxel-grid" / "tests" / "data" / "vdb" / "translated.vdb"
    g = voxtau.Grid(varied_sigma((10, 12, 14), seed=4) * 0.4, lo=(-0.7, 0.0, 1.0),
                    hi=(0.7, 1.2, 2.0))
    path = tmp_path / "random.vol"
    g.write(path)
    return path


def pixel_rays(sensor, width, height):
    """The sensor's ray through each pixel centre, row-major from the top-left, as (n, 6)."""
    rows = []
    for y in range(height):
        for x in range(width):
            ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f((x + 0.5) / width, (y + 0.5) / height),
                                       mi.Point2f(0.5, 0.5))
            rows.append([*ray.o, *ray.d])
    return np.array(rows, float)


@pytest.mark.parametrize("source,phi,theta,width,height", CASES)
def test_the_exported_scene_is_voxtaus_view_and_its_transmittance(tmp_path, source, phi, theta,
                                                                    width, height):
    grid = grid_file(tmp_path, source)
    scene_file = tmp_path / "scene.xml"
    run("export", "mitsuba", "--grid", grid, "--out", scene_file, "--phi", phi, "--theta", theta,
        "--size", f"{width}x{height}", "--spp", 4)
    assert (tmp_path / "scene.vol").exists()
    # With albedo 0 and a unit environment, a camera ray's radiance is its transmittance.
    scene = mi.load_file(str(scene_file), albedo=0.0, ambient=1.0)
    sensor = scene.sensors()[0]
    rays = pixel_rays(sensor, width, height)
    np.save(tmp_path / "rays.npy", rays)
    run("trace", "--grid", grid, "--rays", tmp_path / "rays.npy", "--out", tmp_path / "tau.npy")
    exact = np.load(tmp_path / "tau.npy")[:, 0]
    # The sensor is the render's camera: the same lines through the grid, pixel for pixel.
    run("render", "--grid", grid, "--phi", phi, "--theta", theta, "--size", f"{width}x{height}",
        "--out", tmp_path / "view.exr")
    rendered = np.array(mi.Bitmap(str(tmp_path / "view.exr")), dtype=np.float32)
    rendered = rendered.reshape(height, width, -1)[:, :, 0].ravel()
    assert np.abs(rendered - exact).max() < 1e-4
    assert (exact < 0.95).sum() > 20, "the view should cross the grid"
    # Mitsuba's estimate along translucent pixels' rays: Bernoulli samples of escape.
    integrator, sampler = scene.integrator(), mi.load_dict({"type": "independent"})
    translucent = [i for i in range(len(rays)) if 0.1 < exact[i] < 0.9]
    picked = translucent[:: max(1, len(translucent) // 8)][:8]
    n = 3000
    z_scores = []
    for k, i in enumerate(picked):
        ray = mi.Ray3f(mi.Point3f(*rays[i, :3]), mi.Vector3f(*rays[i, 3:]))
        total = 0.0
        for s in range(n):
            sampler.seed(1_000_003 * k + s)
            radiance, _, _ = integrator.sample(scene, sampler, ray)
            total += radiance[0]
        mean = total / n
        standard_error = np.sqrt(exact[i] * (1.0 - exact[i]) / n)
        z_scores.append((mean - exact[i]) / standard_error)
    assert len(z_scores) >= 4
    assert np.all(np.abs(z_scores) < 4.0), z_scores
    # Together: the squared z-scores sum like a chi-square with len(z) degrees of freedom.
    assert np.sum(np.square(z_scores)) < 3.0 * len(z_scores) + 10.0, z_scores



def test_the_default_scene_renders(tmp_path):
    grid = grid_file(tmp_path, "random")
    run("export", "mitsuba", "--grid", grid, "--out", tmp_path / "s.xml", "--size", "16x12",
        "--spp", 8)
    image = np.array(mi.render(mi.load_file(str(tmp_path / "s.xml"))))
    assert image.shape[:2] == (12, 16)
    assert np.isfinite(image).all() and image.max() > 0.0
