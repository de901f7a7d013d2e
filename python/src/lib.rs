//! `import voxtau`: the libraries on NumPy arrays.
//!
//! A thin layer, like the CLI: every answer comes from the same library call the CLI makes
//! (`voxel_grid` for files and voxelisation, `ground_truth` for exact tracing and rendering,
//! `compositor::representation` for the neural compositor at the CLI's defaults), so the module
//! and `voxtau` agree bit for bit. The GIL is released while the libraries work. Errors become
//! `ValueError` when the input is at fault and `RuntimeError` otherwise, with the CLI's one-line
//! message.

use compositor::representation::{self, Composited, Representation};
use compositor::volume::Volume;
use compositor::{Options, OutOfDomain};
use ground_truth::beam::{Beam, BeamEstimator, BeamThroughput, SubBeams, Supersampled};
use ground_truth::rays_io::RaysOrBeams;
use ground_truth::render::{OrthoView, ThroughputImage};
use ground_truth::{DVec3, Ray, Skipping, Throughput, ThroughputEstimator};
use numpy::ndarray::{Array2, Array3};
use numpy::{IntoPyArray, PyArray2, PyArray3, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use std::path::PathBuf;
use voxel_grid::io::{self, GridFormat};
use voxel_grid::{Bounds, VoxelGrid};

/// The largest image edge, pixels (as the CLI's `--size`).
const MAX_IMAGE_EDGE: usize = 16384;

/// An error's message on one line, its causes joined by `: ` (as the CLI prints it).
fn one_line(e: &(dyn std::error::Error + 'static)) -> String {
    let mut line = String::new();
    let mut cause = Some(e);
    while let Some(c) = cause {
        let text = c.to_string();
        if !line.ends_with(&text) {
            if !line.is_empty() {
                line.push_str(": ");
            }
            line.push_str(&text);
        }
        cause = c.source();
    }
    line.replace(['\n', '\r'], " ")
}

/// Library errors, which say themselves whether the input is at fault.
trait Classified: std::error::Error + 'static {
    fn input_at_fault(&self) -> bool;
}

macro_rules! classified {
    ($($t:ty),* $(,)?) => {
        $(impl Classified for $t {
            fn input_at_fault(&self) -> bool {
                self.is_bad_input()
            }
        })*
    };
}

classified!(
    voxel_grid::GridError,
    voxel_grid::io::IoError,
    voxel_grid::voxelize::MeshError,
    ground_truth::TraceError,
    compositor::CompositorError,
    compositor::volume::VolumeError,
    compositor::vtx::VtxError,
    compositor::lod::LodError,
);

/// A library error as a Python exception.
fn py_err(e: impl Classified) -> PyErr {
    let message = one_line(&e);
    if e.input_at_fault() {
        PyValueError::new_err(message)
    } else {
        PyRuntimeError::new_err(message)
    }
}

fn bad(message: impl Into<String>) -> PyErr {
    PyValueError::new_err(message.into())
}

/// Rays from an `(n, 6)` array of origins and directions, or beams from an `(n, 7)` one with
/// the width last (float64 or float32), as the CLI reads a rays file.
fn rays_from(rays: &Bound<'_, PyAny>) -> PyResult<RaysOrBeams> {
    let (columns, values): (usize, Vec<f64>) = if let Ok(a) =
        rays.extract::<PyReadonlyArray2<'_, f64>>()
    {
        (
            check_rays_shape(a.shape())?,
            a.as_array().iter().copied().collect(),
        )
    } else if let Ok(a) = rays.extract::<PyReadonlyArray2<'_, f32>>() {
        (
            check_rays_shape(a.shape())?,
            a.as_array().iter().map(|&v| v as f64).collect(),
        )
    } else {
        return Err(bad(
            "rays must be an (n, 6) float64 or float32 array of ox, oy, oz, dx, dy, dz (or (n, 7) beams, the width last)",
        ));
    };
    let ray = |i: usize, v: &[f64]| {
        Ray::new(DVec3::new(v[0], v[1], v[2]), DVec3::new(v[3], v[4], v[5]))
            .map_err(|e| bad(format!("ray {i}: {}", one_line(&e))))
    };
    if columns == 6 {
        return Ok(RaysOrBeams::Rays(
            values
                .chunks_exact(6)
                .enumerate()
                .map(|(i, v)| ray(i, v))
                .collect::<PyResult<_>>()?,
        ));
    }
    Ok(RaysOrBeams::Beams(
        values
            .chunks_exact(7)
            .enumerate()
            .map(|(i, v)| {
                Beam::new(ray(i, v)?, v[6]).map_err(|e| bad(format!("beam {i}: {}", one_line(&e))))
            })
            .collect::<PyResult<_>>()?,
    ))
}

/// The columns of a rays array: 6 (rays) or 7 (beams).
fn check_rays_shape(shape: &[usize]) -> PyResult<usize> {
    if shape.len() != 2 || !(shape[1] == 6 || shape[1] == 7) {
        return Err(bad(format!(
            "rays must have shape (n, 6) (ox, oy, oz, dx, dy, dz) or (n, 7) (beams: the width last); got {shape:?}"
        )));
    }
    Ok(shape[1])
}

/// Beams' results as an `(n, 3)` float64 array: mean τ, `−ln τ`, occluded fraction.
fn beam_results_array<'py>(
    py: Python<'py>,
    results: &[BeamThroughput],
) -> Bound<'py, PyArray2<f64>> {
    let flat: Vec<f64> = results
        .iter()
        .flat_map(|r| [r.tau, r.optical_depth(), r.occluded])
        .collect();
    Array2::from_shape_vec((results.len(), 3), flat)
        .expect("3 values per result")
        .into_pyarray(py)
}

/// Results as an `(n, 3)` float64 array: τ, optical depth, occluded (0 or 1).
fn results_array<'py>(py: Python<'py>, results: &[Throughput]) -> Bound<'py, PyArray2<f64>> {
    let flat: Vec<f64> = results
        .iter()
        .flat_map(|r| [r.tau, r.optical_depth, r.occluded as u8 as f64])
        .collect();
    Array2::from_shape_vec((results.len(), 3), flat)
        .expect("3 values per result")
        .into_pyarray(py)
}

/// Traces `rays` (a Python array of rays, or of beams answered by `samples × samples` rays
/// each) with `estimator`, without the GIL.
fn trace_with<'py>(
    py: Python<'py>,
    estimator: &(dyn ThroughputEstimator + Sync),
    rays: &Bound<'py, PyAny>,
    samples: usize,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    match rays_from(rays)? {
        RaysOrBeams::Rays(rays) => {
            if samples != 1 {
                return Err(bad(format!(
                    "samples {samples} needs beams: an (n, 7) array with the width last"
                )));
            }
            let results = py
                .allow_threads(|| estimator.trace(&rays))
                .map_err(py_err)?;
            Ok(results_array(py, &results))
        }
        RaysOrBeams::Beams(beams) => {
            let sampled = Supersampled::new(estimator, samples).map_err(py_err)?;
            let results = py
                .allow_threads(|| sampled.trace_beams(&beams))
                .map_err(py_err)?;
            Ok(beam_results_array(py, &results))
        }
    }
}

/// Checks an image size (as the CLI's `--size`) and angles.
fn check_view(phi: f64, theta: f64, width: usize, height: usize) -> PyResult<()> {
    if !(phi.is_finite() && theta.is_finite()) {
        return Err(bad(format!(
            "angles phi {phi} and theta {theta} must be finite"
        )));
    }
    if !(1..=MAX_IMAGE_EDGE).contains(&width) || !(1..=MAX_IMAGE_EDGE).contains(&height) {
        return Err(bad(format!(
            "image size {width}x{height}: both must be in 1..={MAX_IMAGE_EDGE}"
        )));
    }
    Ok(())
}

/// A rendered image's τ as a `(height, width)` float32 array.
fn image_array(py: Python<'_>, image: ThroughputImage) -> Bound<'_, PyArray2<f32>> {
    Array2::from_shape_vec((image.height, image.width), image.tau)
        .expect("one value per pixel")
        .into_pyarray(py)
}

/// `trace` and `render` on a class that answers rays, one Python API wherever it appears:
/// `$this` is `self` in `$estimator` (how the class reaches its estimator) and `$bounds` (the
/// box a view frames); `$what` says, in the docs, what answers.
macro_rules! ray_methods {
    ($class:ty, $what:literal, |$this:ident| $estimator:expr, $bounds:expr) => {
        #[pymethods]
        impl $class {
            #[doc = concat!("Throughput of `rays` (`(n, 6)`: origin, direction) ", $what, ":")]
            #[doc = "an `(n, 3)` float64 array of τ, optical depth and occluded (0/1), the"]
            #[doc = "answers of `voxtau trace`. Beams (`(n, 7)`, the width last) get the mean"]
            #[doc = "τ of `samples × samples` stratified rays, `−ln` of it and the occluded"]
            #[doc = "fraction, as `voxtau trace --samples`."]
            #[pyo3(signature = (rays, samples = 1))]
            fn trace<'py>(
                &self,
                py: Python<'py>,
                rays: &Bound<'py, PyAny>,
                samples: usize,
            ) -> PyResult<Bound<'py, PyArray2<f64>>> {
                let $this = self;
                trace_with(py, &*$estimator, rays, samples)
            }

            #[doc = "τ of an orthographic view under a directional light from (φ, θ) degrees,"]
            #[doc = concat!($what, ", as `voxtau render` computes it: a `(height, width)`")]
            #[doc = "float32 array."]
            #[pyo3(signature = (phi, theta, width, height, samples = 1))]
            fn render<'py>(
                &self,
                py: Python<'py>,
                phi: f64,
                theta: f64,
                width: usize,
                height: usize,
                samples: usize,
            ) -> PyResult<Bound<'py, PyArray2<f32>>> {
                check_view(phi, theta, width, height)?;
                ground_truth::beam::check_samples(samples).map_err(py_err)?;
                let $this = self;
                let estimator = &*$estimator;
                let view =
                    OrthoView::new($bounds, phi.to_radians(), theta.to_radians(), width, height);
                let image = py
                    .allow_threads(|| ground_truth::render::render(estimator, &view, samples))
                    .map_err(py_err)?;
                Ok(image_array(py, image))
            }
        }
    };
}

/// A σ_t grid: `(nz, ny, nx)` voxels of extinction (1/world units) over an axis-aligned box,
/// held as `voxtau` holds it: dense, sparse (its occupied 8³ bricks, when the dense array would
/// be large) or a compact file read through a cache.
#[pyclass(frozen, module = "voxtau")]
struct Grid {
    inner: Volume,
}

#[pymethods]
impl Grid {
    /// A grid from an `(nz, ny, nx)` float32 (or float64) array of σ_t (finite, ≥ 0) over the box `lo`..`hi`
    /// (world units; the unit cube by default).
    #[new]
    #[pyo3(signature = (sigma, lo = (0.0, 0.0, 0.0), hi = (1.0, 1.0, 1.0)))]
    fn new(sigma: &Bound<'_, PyAny>, lo: (f64, f64, f64), hi: (f64, f64, f64)) -> PyResult<Self> {
        // float32 as stored; float64 rounded to it (as writing a .vol would).
        let ([nz, ny, nx], values): ([usize; 3], Vec<f32>) =
            if let Ok(a) = sigma.extract::<numpy::PyReadonlyArray3<'_, f32>>() {
                let shape = a.shape().try_into().expect("three axes");
                (shape, a.as_array().iter().copied().collect())
            } else if let Ok(a) = sigma.extract::<numpy::PyReadonlyArray3<'_, f64>>() {
                let shape = a.shape().try_into().expect("three axes");
                (shape, a.as_array().iter().map(|&v| v as f32).collect())
            } else {
                return Err(bad(
                    "sigma must be an (nz, ny, nx) float32 or float64 array",
                ));
            };
        let bounds = Bounds::new(DVec3::from(lo), DVec3::from(hi)).map_err(py_err)?;
        let inner = VoxelGrid::new([nx, ny, nz], bounds, values).map_err(py_err)?;
        Ok(Grid {
            inner: Volume::Dense(inner),
        })
    }

    /// σ_t as a new `(nz, ny, nx)` float32 array; refused, with the bytes it would need, when
    /// the grid is held sparsely and its dense array is over the memory budget.
    #[getter]
    fn sigma<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray3<f32>>> {
        let dense = self.dense()?;
        let [nx, ny, nz] = dense.resolution();
        Ok(
            Array3::from_shape_vec((nz, ny, nx), dense.sigma_t().to_vec())
                .expect("one value per voxel")
                .into_pyarray(py),
        )
    }

    /// How the grid is held: `"dense"`, `"sparse"` or `"compact"`.
    #[getter]
    fn storage(&self) -> &'static str {
        match &self.inner {
            Volume::Dense(_) => "dense",
            Volume::Sparse(_) => "sparse",
            Volume::Compact(_) => "compact",
        }
    }

    /// Voxels along x, y, z.
    #[getter]
    fn resolution(&self) -> (usize, usize, usize) {
        let [nx, ny, nz] = self.inner.resolution();
        (nx, ny, nz)
    }

    /// The box's low corner, world units.
    #[getter]
    fn lo(&self) -> (f64, f64, f64) {
        self.inner.bounds().min().into()
    }

    /// The box's high corner, world units.
    #[getter]
    fn hi(&self) -> (f64, f64, f64) {
        self.inner.bounds().max().into()
    }

    /// Writes the grid (`.vol`, `.npy`, `.vdb` or a lossless `.vtx` by extension), atomically.
    fn write(&self, py: Python<'_>, path: PathBuf) -> PyResult<()> {
        if GridFormat::from_path(&path).map_err(py_err)? == GridFormat::Vtx {
            return self.encode(py, path, None, None, true).map(|_| ());
        }
        py.allow_threads(|| self.inner.write(&path).map_err(py_err))
    }

    /// Writes the grid as a compact `.vtx` file at exactly one rate control, as `voxtau encode`
    /// does: `max_bytes` (the file's size), `max_error` (wMAPE of τ over the encoder's probe
    /// lines) or `lossless`. Returns the encoder's report (`bytes`, `step`, `probe_wmape`, …).
    #[pyo3(signature = (path, *, max_bytes = None, max_error = None, lossless = false))]
    fn encode(
        &self,
        py: Python<'_>,
        path: PathBuf,
        max_bytes: Option<u64>,
        max_error: Option<f64>,
        lossless: bool,
    ) -> PyResult<std::collections::BTreeMap<&'static str, f64>> {
        use compositor::vtx::{self, Rate};
        let rate = match (max_bytes, max_error, lossless) {
            (Some(b), None, false) => Rate::MaxBytes(b),
            (None, Some(e), false) => Rate::MaxError(e),
            (None, None, true) => Rate::Lossless,
            _ => {
                return Err(bad(
                    "give exactly one of max_bytes, max_error and lossless=True",
                ));
            }
        };
        if GridFormat::from_path(&path).map_err(py_err)? != GridFormat::Vtx {
            return Err(bad(format!("'{}' must be a .vtx file", path.display())));
        }
        let report = py.allow_threads(|| -> PyResult<vtx::EncodeReport> {
            let sparse = self.inner.sparse().map_err(py_err)?;
            let (bytes, report) = vtx::encode(&sparse, rate).map_err(py_err)?;
            voxel_grid::files::write_atomically(&path, |w| std::io::Write::write_all(w, &bytes))
                .map_err(|e| py_err(io::IoError::from(e)))?;
            Ok(report)
        })?;
        Ok([
            ("bytes", report.bytes as f64),
            ("step", report.step),
            ("probe_wmape", report.probe_wmape),
            ("probe_lines", report.probe_lines as f64),
            ("occupied_bricks", report.occupied_bricks as f64),
            ("quantised_bricks", report.quantised_bricks as f64),
        ]
        .into_iter()
        .collect())
    }

    fn __repr__(&self) -> String {
        let b = self.inner.bounds();
        format!(
            "voxtau.Grid(resolution={:?}, lo={:?}, hi={:?}, storage={:?})",
            self.resolution(),
            b.min().to_array(),
            b.max().to_array(),
            self.storage()
        )
    }
}

ray_methods!(
    Grid,
    "traced exactly",
    |grid| grid.exact_tracer()?,
    grid.inner.bounds()
);

impl Grid {
    /// The CLI's default exact tracer of however the grid is held (empty-space skipping chosen
    /// by occupancy, no early exit).
    fn exact_tracer(&self) -> PyResult<Box<dyn ThroughputEstimator + '_>> {
        self.inner.exact(Skipping::Auto, None).map_err(py_err)
    }

    /// Every voxel, or the error naming the bytes the dense array would need.
    fn dense(&self) -> PyResult<std::borrow::Cow<'_, VoxelGrid>> {
        self.inner.dense().map_err(|e| {
            let [nx, ny, nz] = self.inner.resolution();
            let voxels = nx as u128 * ny as u128 * nz as u128;
            bad(format!(
                "this {nx}x{ny}x{nz} grid is held {} and its dense array would need {} bytes \
                 ({voxels} voxels of float32): {}; trace, render or write it instead",
                self.storage(),
                voxels * 4,
                one_line(&e)
            ))
        })
    }
}

/// Reads a grid file: `.vol`, `.vtx` (decoded), `.npy` (over `bounds`, `(xmin, ymin, zmin, xmax, ymax, zmax)`, the
/// unit cube by default) or `.vdb` (grid `vdb_grid`; by default `density`, or the only one).
#[pyfunction]
#[pyo3(signature = (path, bounds = None, vdb_grid = None))]
fn read_grid(
    py: Python<'_>,
    path: PathBuf,
    bounds: Option<(f64, f64, f64, f64, f64, f64)>,
    vdb_grid: Option<String>,
) -> PyResult<Grid> {
    let format = GridFormat::from_path(&path).map_err(py_err)?;
    if bounds.is_some() && format != GridFormat::Npy {
        return Err(bad(format!(
            "bounds apply to .npy grids; '{}' carries its own",
            path.display()
        )));
    }
    if vdb_grid.is_some() && format != GridFormat::Vdb {
        return Err(bad(format!(
            "vdb_grid applies to .vdb files; '{}' holds one grid",
            path.display()
        )));
    }
    let bounds = bounds
        .map(|(a, b, c, d, e, f)| Bounds::new([a, b, c], [d, e, f]))
        .transpose()
        .map_err(py_err)?;
    // Held as the CLI holds it: dense, sparse when the dense array would be large, a `.vtx`
    // traced from the file.
    let inner = py
        .allow_threads(|| Volume::open(&path, bounds, vdb_grid.as_deref(), None))
        .map_err(py_err)?;
    Ok(Grid { inner })
}

/// Voxelises an OBJ mesh as `voxtau voxelize` does: `res` voxels along its longest axis (or per
/// axis of `bounds`), `mode` `"solid"` or `"surface"`, σ_t `sigma` in occupied voxels.
#[pyfunction]
#[pyo3(signature = (mesh_path, res, mode = "solid", sigma = 1.0, bounds = None))]
fn voxelize(
    py: Python<'_>,
    mesh_path: PathBuf,
    res: usize,
    mode: &str,
    sigma: f32,
    bounds: Option<(f64, f64, f64, f64, f64, f64)>,
) -> PyResult<Grid> {
    use voxel_grid::voxelize::{Mode, Placement, SigmaT};
    let mode = match mode {
        "solid" => Mode::Solid,
        "surface" => Mode::Surface,
        other => {
            return Err(bad(format!(
                "mode {other:?} is neither \"solid\" nor \"surface\""
            )));
        }
    };
    let placement = match bounds {
        Some((a, b, c, d, e, f)) => Placement::Explicit {
            bounds: Bounds::new([a, b, c], [d, e, f]).map_err(py_err)?,
            resolution: [res; 3],
        },
        None => Placement::Fit { resolution: res },
    };
    let inner = py
        .allow_threads(|| {
            let mesh = voxel_grid::voxelize::load_obj(&mesh_path)?;
            voxel_grid::voxelize::voxelize(&mesh, placement, mode, SigmaT::Constant(sigma))
        })
        .map_err(py_err)?;
    Ok(Grid {
        inner: Volume::Dense(inner),
    })
}

/// What a compositor borrows: the grid and the representation.
struct Owner {
    grid: VoxelGrid,
    model: Representation,
}

self_cell::self_cell!(
    /// A built compositor beside the grid and model it reads.
    struct Built {
        owner: Owner,
        #[covariant]
        dependent: Composited,
    }
);

/// The neural compositor (or the linear code) over a grid, at the CLI's defaults.
#[pyclass(frozen, module = "voxtau")]
struct Compositor {
    built: Built,
}

#[pymethods]
impl Compositor {
    /// Encodes `grid` as `voxtau trace --method METHOD` does: `method` `"neural"` (the built-in
    /// learned brick model, or `model`, a `.safetensors` file) or `"linear"` (the non-learned
    /// code), bricks of `brick` voxels, `latent_bits` 8 or 32, refined within `max_bytes` (by
    /// default a 25th of the dense grid), bricks outside the model's domain `"exact"`, `"split"`
    /// or `"extrapolate"`.
    #[new]
    #[pyo3(signature = (grid, method = "neural", model = None, brick = representation::DEFAULT_BRICK, latent_bits = 8, max_bytes = None, out_of_domain = "exact"))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        py: Python<'_>,
        grid: &Grid,
        method: &str,
        model: Option<PathBuf>,
        brick: usize,
        latent_bits: u8,
        max_bytes: Option<usize>,
        out_of_domain: &str,
    ) -> PyResult<Self> {
        let out_of_domain = match out_of_domain {
            "exact" => OutOfDomain::TraceExactly,
            "split" => OutOfDomain::Split,
            "extrapolate" => OutOfDomain::Extrapolate,
            other => {
                return Err(bad(format!(
                    "out_of_domain {other:?} is not \"exact\", \"split\" or \"extrapolate\""
                )));
            }
        };
        let dense = grid.dense()?.into_owned();
        let options = Options {
            brick_size: brick,
            latent_bits,
            max_bytes: Some(max_bytes.unwrap_or_else(|| representation::default_max_bytes(&dense))),
            out_of_domain,
        };
        let grid = dense;
        let built = py.allow_threads(|| {
            let model = match (method, model) {
                ("neural", path) => Representation::load_or_builtin(path.as_deref()),
                ("linear", None) => Representation::linear(),
                ("linear", Some(_)) => {
                    return Err(bad(
                        "method \"linear\" is derived from ray geometry and takes no model",
                    ));
                }
                (other, _) => {
                    return Err(bad(format!(
                        "method {other:?} is neither \"neural\" nor \"linear\""
                    )));
                }
            }
            .map_err(py_err)?;
            Built::try_new(Owner { grid, model }, |o| {
                o.model.compositor(&o.grid, options).map_err(py_err)
            })
        })?;
        Ok(Compositor { built })
    }

    /// What the representation holds: bricks, distinct latents, bytes (the representation's,
    /// the dense grid's, the decoder weights').
    #[getter]
    fn stats(&self) -> std::collections::BTreeMap<&'static str, usize> {
        let s = self.built.borrow_dependent().stats();
        std::collections::BTreeMap::from([
            ("bricks", s.bricks),
            ("occupied_bricks", s.occupied_bricks),
            ("unique_latents", s.unique_latents),
            ("exact_bricks", s.exact_bricks),
            ("representation_bytes", s.representation_bytes),
            ("dense_bytes", s.dense_bytes),
            (
                "weight_bytes",
                self.built.borrow_owner().model.weight_bytes(),
            ),
        ])
    }
}

ray_methods!(
    Compositor,
    "through the representation",
    |c| c.built.borrow_dependent(),
    c.built.borrow_owner().grid.bounds()
);

/// A level-of-detail method over a grid, as `voxtau trace --method METHOD` builds it.
#[pyclass(frozen, module = "voxtau")]
struct Lod {
    grid: Py<Grid>,
    lod: compositor::lod::Lod,
}

impl Lod {
    /// Runs `work` with the beam estimator of `samples × samples` sub-beams per beam.
    fn with_estimator<T>(
        &self,
        samples: usize,
        work: impl FnOnce(&dyn BeamEstimator) -> Result<T, ground_truth::TraceError>,
    ) -> PyResult<T> {
        let grid = self.grid.get();
        let exact = grid.exact_tracer()?;
        let sub = SubBeams::new(self.lod.estimator(&*exact), samples).map_err(py_err)?;
        work(&sub).map_err(py_err)
    }
}

#[pymethods]
impl Lod {
    /// `method` over `grid`: `"lod"` (the default: the non-learned method that measured best,
    /// as `"lod-table"`), `"lod-learned"` (the built-in model, or `model`, a file of
    /// `voxtau train-lod`), `"lod-mip"`, `"lod-table"` or `"lod-gamma"`. A grid read from a
    /// `.vtx` with stored levels (`voxtau encode --lod`) gives `"lod-learned"` its codes.
    #[new]
    #[pyo3(signature = (grid, method = "lod", model = None))]
    fn new(py: Python<'_>, grid: Py<Grid>, method: &str, model: Option<PathBuf>) -> PyResult<Self> {
        use compositor::lod::classic::Classic;
        use compositor::lod::{Lod as Built, LodMethod};
        let method = match method {
            "lod" | "lod-table" => LodMethod::Classic(Classic::Table),
            "lod-learned" => LodMethod::Learned,
            "lod-mip" => LodMethod::Classic(Classic::Mip),
            "lod-gamma" => LodMethod::Classic(Classic::Gamma),
            other => {
                return Err(bad(format!(
                    "method {other:?} is none of \"lod\", \"lod-learned\", \"lod-mip\", \"lod-table\", \"lod-gamma\""
                )));
            }
        };
        if model.is_some() && method != LodMethod::Learned {
            return Err(bad("only method \"lod-learned\" takes a model"));
        }
        let g = grid.get();
        let lod = py.allow_threads(|| -> PyResult<Built> {
            if let (LodMethod::Learned, Volume::Compact(c)) = (method, &g.inner) {
                let stored = c.file().stored_levels().map_err(py_err)?;
                if let Some(stored) = stored {
                    return Built::from_stored(c.file(), stored, model.as_deref()).map_err(py_err);
                }
            }
            let sparse = g.inner.sparse().map_err(py_err)?;
            Built::build(&sparse, method, model.as_deref()).map_err(py_err)
        })?;
        Ok(Lod { grid, lod })
    }

    /// The mean τ, `−ln` of it and the occluded fraction of beams (`(n, 7)`: origin, direction,
    /// width), each split into `samples × samples` sub-beams, as `voxtau trace`: an `(n, 3)`
    /// float64 array. Rays (`(n, 6)`) are traced exactly.
    #[pyo3(signature = (rays, samples = 1))]
    fn trace<'py>(
        &self,
        py: Python<'py>,
        rays: &Bound<'py, PyAny>,
        samples: usize,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        match rays_from(rays)? {
            RaysOrBeams::Rays(_) => {
                let grid = self.grid.get();
                trace_with(py, &*grid.exact_tracer()?, rays, samples)
            }
            RaysOrBeams::Beams(beams) => {
                let results =
                    py.allow_threads(|| self.with_estimator(samples, |e| e.trace_beams(&beams)))?;
                Ok(beam_results_array(py, &results))
            }
        }
    }

    /// τ of an orthographic view under a light from (φ, θ) degrees, each pixel a beam of its
    /// footprint, as `voxtau render --method METHOD`: `width × height` pixels, or pixels
    /// `footprint` voxels wide covering the grid. A `(height, width)` float32 array.
    #[pyo3(signature = (phi, theta, width = None, height = None, *, footprint = None, samples = 1))]
    #[allow(clippy::too_many_arguments)]
    fn render<'py>(
        &self,
        py: Python<'py>,
        phi: f64,
        theta: f64,
        width: Option<usize>,
        height: Option<usize>,
        footprint: Option<f64>,
        samples: usize,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let bounds = self.grid.get().inner.bounds();
        let (p, t) = (phi.to_radians(), theta.to_radians());
        let view = match (width, height, footprint) {
            (Some(w), Some(h), None) => {
                check_view(phi, theta, w, h)?;
                OrthoView::new(bounds, p, t, w, h)
            }
            (None, None, Some(f)) => {
                check_view(phi, theta, 1, 1)?;
                if !(f.is_finite() && f > 0.0) {
                    return Err(bad(format!(
                        "footprint {f} must be a finite number of voxels > 0"
                    )));
                }
                let voxel = self.grid.get().inner.voxel_size();
                OrthoView::with_pixel(bounds, p, t, f * voxel, MAX_IMAGE_EDGE).ok_or_else(|| {
                    bad(format!(
                        "footprint {f}: pixels of {f} voxels need an image over {MAX_IMAGE_EDGE} pixels wide"
                    ))
                })?
            }
            _ => return Err(bad("give width and height, or footprint")),
        };
        let image = py.allow_threads(|| {
            self.with_estimator(samples, |e| {
                ground_truth::render::render_beams_with_progress(e, &view, 1, |_| {})
            })
        })?;
        Ok(image_array(py, image))
    }
}

/// The voxtau module.
#[pymodule]
fn voxtau(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Grid>()?;
    m.add_class::<Compositor>()?;
    m.add_class::<Lod>()?;
    m.add_function(wrap_pyfunction!(read_grid, m)?)?;
    m.add_function(wrap_pyfunction!(voxelize, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
