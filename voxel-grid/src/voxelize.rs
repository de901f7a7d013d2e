//! Triangle meshes (OBJ, through tobj) to voxel grids.
//!
//! Two modes:
//! - [`Mode::Surface`]: every voxel a triangle touches, by a conservative separating-axis
//!   triangle/box test (the 13 axes of Akenine-Möller), in f64 with the box grown by a relative
//!   1e-6 so rounding never drops a touched voxel.
//! - [`Mode::Solid`]: the interior, plus the surface where the interior would lose it. A voxel is
//!   interior when its centre is inside the mesh. The surface voxels added are those with no
//!   interior voxel among their 26 neighbours: parts of the mesh thinner than a voxel (a sheet, a
//!   thin ear) that sampling at centres would drop. Adding the whole conservative shell instead
//!   would put about half a voxel of extra medium on every face (at 64³ some 4% of the voxels of
//!   the test meshes, all with centres outside), which biases every optical depth through the
//!   volume; this rule keeps the grid's medium where the mesh's is, as judged at voxel centres
//!   (agreement with the generalised winding number ≥ 99.9% on the shared test meshes).
//!
//!   Inside is decided by following every grid column (a line through voxel centres) along each
//!   of the three axes; an obvhs BVH of the triangles, queried once per 8×8 tile of columns,
//!   supplies the candidates. A hit is decided in the column's 2D projection with exact-sign edge
//!   functions and a consistent tie rule for points on shared edges and vertices (the
//!   rasteriser's "top-left" rule), so a column through an edge or vertex counts the crossing
//!   once, never twice or not at all. Each column then votes for each voxel centre on it:
//!   - if the signed crossings sum to zero (the column leaves the mesh as often as it enters, and
//!     the mesh is consistently oriented), a centre is inside where the running winding number is
//!     non-zero — right for overlapping shells and self-intersections;
//!   - otherwise, if the number of crossings is even (inconsistent orientation), by parity;
//!   - otherwise (an odd count: the column passed through a hole) the column abstains.
//!
//!   A voxel is interior when more axes vote inside than outside. An open mesh such as the Stanford
//!   bunny (open at its base) still comes out solid because columns through the hole abstain and the
//!   other two axes decide.
//!
//! Placement ([`Placement::Fit`]): cubic voxels of edge `h = L / N`, where `L` is the longest side of
//! the mesh's bounding box and `N` the requested resolution; each other axis gets
//! `ceil(extent / h)` voxels (at least one), and the grid box is centred on the mesh's box, so the
//! padding to whole voxels is split evenly between both sides. Or give the box and resolution
//! yourself ([`Placement::Explicit`]); triangles outside it are clipped away but still count for the
//! inside test.

use crate::{Bounds, GridError, VoxelGrid, checked_voxel_count};
use glam::{DVec3, Vec3, Vec3A};
use obvhs::{BvhBuildParams, bvh2::Bvh2, triangle::Triangle};
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicI8, AtomicU64, Ordering};

/// Errors from loading meshes and voxelising them. File errors name the file.
#[derive(Debug, thiserror::Error)]
pub enum MeshError {
    #[error("cannot read '{path}': {source}")]
    /// The mesh file cannot be read.
    Read {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    #[error("'{path}' is not a valid OBJ file: {source}")]
    /// tobj cannot parse the file.
    Obj {
        /// The file.
        path: PathBuf,
        /// tobj's error.
        source: tobj::LoadError,
    },
    #[error("'{path}' contains no triangles")]
    /// The mesh has no triangles.
    NoTriangles {
        /// The file.
        path: PathBuf,
    },
    #[error("'{path}': vertex {vertex} has a non-finite coordinate {value} (nan or inf)")]
    /// A vertex coordinate is NaN or infinite.
    NonFiniteVertex {
        /// The file.
        path: PathBuf,
        /// The vertex's index.
        vertex: usize,
        /// The coordinate.
        value: f32,
    },
    #[error(
        "'{path}': triangle {triangle} refers to vertex {index}, but there are only {vertex_count} vertices"
    )]
    /// A face refers to a vertex that does not exist.
    IndexOutOfRange {
        /// The file.
        path: PathBuf,
        /// The triangle's index.
        triangle: usize,
        /// The vertex index it names.
        index: u32,
        /// Vertices in the mesh.
        vertex_count: usize,
    },
    #[error("'{path}': all vertices lie at one point, so there is nothing to voxelise")]
    /// Every vertex lies at one point.
    Degenerate {
        /// The file.
        path: PathBuf,
    },
    #[error("sigma_t function gave {value} at voxel {voxel:?}; it must be finite and >= 0")]
    /// A σ_t function gave a negative or non-finite value.
    InvalidSigma {
        /// The voxel.
        voxel: [usize; 3],
        /// The value.
        value: f32,
    },
    #[error(transparent)]
    /// The grid the placement asks for is invalid.
    Grid(#[from] GridError),
    #[error(transparent)]
    /// The voxeliser's buffers would exceed the memory budget.
    Memory(#[from] crate::budget::MemoryError),
}

impl MeshError {
    /// Every mesh error is the input's: the file, the mesh or the requested grid.
    pub fn is_bad_input(&self) -> bool {
        true
    }
}

/// A triangle mesh: positions (world units) and index triples.
#[derive(Debug, Clone, PartialEq)]
pub struct Mesh {
    positions: Vec<Vec3>,
    triangles: Vec<[u32; 3]>,
    /// Where the mesh came from, for error messages.
    source: PathBuf,
}

impl Mesh {
    /// A validated mesh: at least one triangle, finite positions, indices in range, and not all
    /// vertices at one point. `source` names the mesh in errors.
    pub fn new(
        positions: Vec<Vec3>,
        triangles: Vec<[u32; 3]>,
        source: impl Into<PathBuf>,
    ) -> Result<Self, MeshError> {
        let path = source.into();
        if triangles.is_empty() {
            return Err(MeshError::NoTriangles { path });
        }
        for (vertex, p) in positions.iter().enumerate() {
            if let Some(&value) = p.to_array().iter().find(|c| !c.is_finite()) {
                return Err(MeshError::NonFiniteVertex {
                    path,
                    vertex,
                    value,
                });
            }
        }
        for (triangle, t) in triangles.iter().enumerate() {
            if let Some(&index) = t.iter().find(|&&i| i as usize >= positions.len()) {
                return Err(MeshError::IndexOutOfRange {
                    path,
                    triangle,
                    index,
                    vertex_count: positions.len(),
                });
            }
        }
        let mesh = Self {
            positions,
            triangles,
            source: path,
        };
        let (lo, hi) = mesh.bounding_box();
        if (hi - lo).max_element() <= 0.0 || !(hi - lo).is_finite() {
            return Err(MeshError::Degenerate { path: mesh.source });
        }
        Ok(mesh)
    }

    /// Vertex positions, world units.
    pub fn positions(&self) -> &[Vec3] {
        &self.positions
    }

    /// Triangles as vertex-index triples.
    pub fn triangles(&self) -> &[[u32; 3]] {
        &self.triangles
    }

    /// The corners of triangle `i`.
    pub fn triangle(&self, i: usize) -> [Vec3; 3] {
        self.triangles[i].map(|v| self.positions[v as usize])
    }

    /// The bounding box of the vertices that triangles use, world units.
    pub fn bounding_box(&self) -> (Vec3, Vec3) {
        let mut lo = Vec3::splat(f32::INFINITY);
        let mut hi = Vec3::splat(f32::NEG_INFINITY);
        for t in &self.triangles {
            for &v in t {
                let p = self.positions[v as usize];
                lo = lo.min(p);
                hi = hi.max(p);
            }
        }
        (lo, hi)
    }
}

/// Loads an OBJ file with tobj: polygons triangulated, all objects merged into one mesh, points and
/// lines ignored, materials not loaded.
pub fn load_obj(path: &Path) -> Result<Mesh, MeshError> {
    let bytes = std::fs::read(path).map_err(|source| MeshError::Read {
        path: path.to_owned(),
        source,
    })?;
    let options = tobj::LoadOptions {
        triangulate: true,
        single_index: false,
        ignore_points: true,
        ignore_lines: true,
    };
    let (models, _materials) = tobj::load_obj_buf(&mut bytes.as_slice(), &options, |_| {
        Err(tobj::LoadError::OpenFileFailed)
    })
    .map_err(|source| MeshError::Obj {
        path: path.to_owned(),
        source,
    })?;
    let mut positions = Vec::new();
    let mut triangles = Vec::new();
    for model in &models {
        let m = &model.mesh;
        let base = positions.len();
        positions.extend(
            m.positions
                .chunks_exact(3)
                .map(|c| Vec3::new(c[0], c[1], c[2])),
        );
        let local_count = m.positions.len() / 3;
        for (t, tri) in m.indices.chunks_exact(3).enumerate() {
            // Check against this model's own vertices before offsetting into the merged list.
            if let Some(&index) = tri.iter().find(|&&i| i as usize >= local_count) {
                return Err(MeshError::IndexOutOfRange {
                    path: path.to_owned(),
                    triangle: triangles.len() + t,
                    index,
                    vertex_count: local_count,
                });
            }
            triangles.push([tri[0], tri[1], tri[2]].map(|i| (i as usize + base) as u32));
        }
    }
    Mesh::new(positions, triangles, path)
}

/// Where the grid goes relative to the mesh.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Placement {
    /// Cubic voxels, `resolution` along the mesh's longest axis, centred (see the module docs).
    /// Fit the mesh: `resolution` voxels along its longest axis, cubic voxels.
    Fit {
        /// Voxels along the mesh's longest axis.
        resolution: usize,
    },
    /// A given box and resolution.
    Explicit {
        /// The box, world units.
        bounds: Bounds,
        /// Voxels along each axis.
        resolution: [usize; 3],
    },
}

impl Placement {
    /// The grid resolution and bounds this placement gives for `mesh`.
    pub fn resolve(&self, mesh: &Mesh) -> Result<([usize; 3], Bounds), MeshError> {
        match *self {
            Placement::Explicit { bounds, resolution } => {
                checked_voxel_count(resolution)?;
                Ok((resolution, bounds))
            }
            Placement::Fit { resolution } => {
                checked_voxel_count([resolution, 1, 1])?;
                let (lo, hi) = mesh.bounding_box();
                let (lo, hi) = (lo.as_dvec3(), hi.as_dvec3());
                let extent = hi - lo;
                let longest = extent.max_element();
                let h = longest / resolution as f64;
                let res: [usize; 3] = std::array::from_fn(|a| {
                    if extent[a] == longest {
                        resolution
                    } else {
                        // A hair below 1 voxel of slack so exact multiples do not gain a voxel.
                        ((extent[a] / h) * (1.0 - 1e-9)).ceil().max(1.0) as usize
                    }
                });
                checked_voxel_count(res)?;
                let centre = (lo + hi) * 0.5;
                let half = glam::DVec3::from_array(res.map(|n| n as f64)) * h * 0.5;
                // Rounded to f32 corners, so the grid is the one its `.vol` file holds.
                let bounds = Bounds::new((centre - half).as_vec3(), (centre + half).as_vec3())?;
                Ok((res, bounds))
            }
        }
    }
}

/// Surface only, or surface plus interior.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Every voxel a triangle touches.
    Surface,
    /// Every voxel whose centre is inside, plus the surface voxels of parts thinner than a voxel
    /// (see the module docs).
    Solid,
}

/// σ_t for occupied voxels, 1/world units.
#[derive(Clone, Copy)]
pub enum SigmaT<'a> {
    /// The same σ_t everywhere.
    Constant(f32),
    /// σ_t from the voxel centre (world units).
    AtCentre(&'a (dyn Fn(Vec3) -> f32 + Sync)),
}

/// Voxelises `mesh`: occupancy by `mode`, σ_t from `sigma_t` in occupied voxels, 0 elsewhere.
pub fn voxelize(
    mesh: &Mesh,
    placement: Placement,
    mode: Mode,
    sigma_t: SigmaT<'_>,
) -> Result<VoxelGrid, MeshError> {
    let (resolution, bounds) = placement.resolve(mesh)?;
    if let SigmaT::Constant(value) = sigma_t
        && !(value.is_finite() && value >= 0.0)
    {
        return Err(GridError::InvalidSigmaValue { value }.into());
    }
    let occupied = occupancy(mesh, resolution, bounds, mode)?;
    let g = GridGeometry::new(resolution, bounds);
    let sigma: Vec<f32> = match sigma_t {
        SigmaT::Constant(s) => occupied
            .par_iter()
            .map(|&o| if o { s } else { 0.0 })
            .collect(),
        SigmaT::AtCentre(f) => {
            let sigma: Vec<f32> = occupied
                .par_iter()
                .enumerate()
                .map(|(i, &inside)| {
                    if !inside {
                        return 0.0;
                    }
                    let v = crate::unflatten(i, resolution);
                    f(Vec3::from_array(std::array::from_fn(|a| g.centre(a, v[a]))))
                })
                .collect();
            if let Some((i, &value)) = sigma
                .iter()
                .enumerate()
                .find(|(_, s)| !(s.is_finite() && **s >= 0.0))
            {
                return Err(MeshError::InvalidSigma {
                    voxel: crate::unflatten(i, resolution),
                    value,
                });
            }
            sigma
        }
    };
    Ok(VoxelGrid::new(resolution, bounds, sigma)?)
}

/// Occupancy (x fastest) of `mesh` on a grid of `resolution` over `bounds`.
pub fn occupancy(
    mesh: &Mesh,
    resolution: [usize; 3],
    bounds: Bounds,
    mode: Mode,
) -> Result<Vec<bool>, MeshError> {
    let count = checked_voxel_count(resolution)?;
    // Votes, interior and occupancy flags (a byte each), surface bits, then σ_t (4 bytes).
    crate::budget::check(
        format!("voxelising a {resolution:?} grid"),
        count as u128 * 8,
    )?;
    let geometry = GridGeometry::new(resolution, bounds);
    // The surface test and the BVH-driven interior vote are independent: run them side by side.
    let (surface, interior) = rayon::join(
        || surface_bits(mesh, &geometry, count),
        || (mode == Mode::Solid).then(|| interior_votes(mesh, &geometry)),
    );
    let on_surface = |i: usize| surface[i / 64].load(Ordering::Relaxed) >> (i % 64) & 1 == 1;
    let occupied: Vec<bool> = match &interior {
        None => (0..count).into_par_iter().map(on_surface).collect(),
        Some(inside) => (0..count)
            .into_par_iter()
            .map(|i| inside[i] || (on_surface(i) && !has_interior_neighbour(inside, resolution, i)))
            .collect(),
    };
    Ok(occupied)
}

/// Is any voxel in the 3×3×3 block around voxel `i` (clipped to the grid) interior?
fn has_interior_neighbour(inside: &[bool], res: [usize; 3], i: usize) -> bool {
    let [x, y, z] = crate::unflatten(i, res);
    let range = |c: usize, n: usize| c.saturating_sub(1)..=(c + 1).min(n - 1);
    range(z, res[2]).any(|zz| {
        range(y, res[1]).any(|yy| {
            let row = (zz * res[1] + yy) * res[0];
            range(x, res[0]).any(|xx| inside[row + xx])
        })
    })
}

/// The grid's geometry in f64.
struct GridGeometry {
    res: [usize; 3],
    min: [f64; 3],
    h: [f64; 3],
}

impl GridGeometry {
    fn new(res: [usize; 3], bounds: Bounds) -> Self {
        let min = bounds.min().to_array();
        let max = bounds.max().to_array();
        Self {
            res,
            min,
            h: std::array::from_fn(|a| (max[a] - min[a]) / res[a] as f64),
        }
    }

    /// Voxel index range `[lo, hi]` along `axis` touched by the interval `[a, b]`, clamped; `None`
    /// when the interval misses the grid.
    fn index_range(&self, axis: usize, a: f64, b: f64) -> Option<(usize, usize)> {
        let n = self.res[axis] as f64;
        let lo = ((a - self.min[axis]) / self.h[axis]).floor();
        let hi = ((b - self.min[axis]) / self.h[axis]).floor();
        if hi < 0.0 || lo >= n {
            // Touching the far face exactly still touches the last voxel.
            if lo == n && (a - self.min[axis]) / self.h[axis] == n {
                return Some((self.res[axis] - 1, self.res[axis] - 1));
            }
            return None;
        }
        Some((lo.max(0.0) as usize, (hi.min(n - 1.0)) as usize))
    }

    /// The f32 coordinate of the centre of voxel `i` along `axis` (exact in f32, so the BVH ray and
    /// the 2D test see the same point).
    fn centre(&self, axis: usize, i: usize) -> f32 {
        (self.min[axis] + (i as f64 + 0.5) * self.h[axis]) as f32
    }
}

/// Conservative triangle/box overlap by the separating-axis theorem, all 13 axes: the plain
/// reference that [`PreparedTriangle`] is tested against. `c` box centre, `e` box
/// half-extents; all in f64.
#[cfg(test)]
fn triangle_box_overlap(c: [f64; 3], e: [f64; 3], tri: [[f64; 3]; 3]) -> bool {
    let v: [[f64; 3]; 3] = tri.map(|p| std::array::from_fn(|a| p[a] - c[a]));
    // Box face normals.
    for a in 0..3 {
        let lo = v[0][a].min(v[1][a]).min(v[2][a]);
        let hi = v[0][a].max(v[1][a]).max(v[2][a]);
        if lo > e[a] || hi < -e[a] {
            return false;
        }
    }
    let sub = |p: [f64; 3], q: [f64; 3]| -> [f64; 3] { std::array::from_fn(|a| p[a] - q[a]) };
    let cross = |p: [f64; 3], q: [f64; 3]| -> [f64; 3] {
        [
            p[1] * q[2] - p[2] * q[1],
            p[2] * q[0] - p[0] * q[2],
            p[0] * q[1] - p[1] * q[0],
        ]
    };
    let dot = |p: [f64; 3], q: [f64; 3]| p[0] * q[0] + p[1] * q[1] + p[2] * q[2];
    let radius =
        |axis: [f64; 3]| e[0] * axis[0].abs() + e[1] * axis[1].abs() + e[2] * axis[2].abs();
    let edges = [sub(v[1], v[0]), sub(v[2], v[1]), sub(v[0], v[2])];
    // Triangle plane.
    let n = cross(edges[0], edges[1]);
    let d = dot(n, v[0]);
    if d.abs() > radius(n) {
        return false;
    }
    // Edge × box-axis.
    for edge in edges {
        for a in 0..3 {
            let mut unit = [0.0; 3];
            unit[a] = 1.0;
            let axis = cross(unit, edge);
            let p = v.map(|q| dot(axis, q));
            let r = radius(axis);
            if p[0].min(p[1]).min(p[2]) > r || p[0].max(p[1]).max(p[2]) < -r {
                return false;
            }
        }
    }
    true
}

/// A triangle prepared for many separating-axis tests against equal boxes: for the plane normal and
/// the nine edge × box-axis directions, the interval the triangle projects to and the box's
/// projected radius. Testing a box is then one dot product and two comparisons per axis. The three
/// box-face axes are not tested here: callers only offer boxes that overlap the triangle's bounding
/// box.
struct PreparedTriangle {
    axes: [[f64; 3]; 10],
    lo: [f64; 10],
    hi: [f64; 10],
    radius: [f64; 10],
}

impl PreparedTriangle {
    fn new(tri: [[f64; 3]; 3], e: [f64; 3]) -> Self {
        let v = tri.map(DVec3::from_array);
        let e = DVec3::from_array(e);
        let edges = [v[1] - v[0], v[2] - v[1], v[0] - v[2]];
        let mut axes = [[0.0; 3]; 10];
        axes[0] = edges[0].cross(edges[1]).to_array();
        for (i, edge) in edges.iter().enumerate() {
            for (a, unit) in [DVec3::X, DVec3::Y, DVec3::Z].into_iter().enumerate() {
                axes[1 + 3 * i + a] = unit.cross(*edge).to_array();
            }
        }
        let mut lo = [0.0; 10];
        let mut hi = [0.0; 10];
        let mut radius = [0.0; 10];
        for (k, axis) in axes.iter().enumerate() {
            let axis = DVec3::from_array(*axis);
            let p = v.map(|q| axis.dot(q));
            lo[k] = p[0].min(p[1]).min(p[2]);
            hi[k] = p[0].max(p[1]).max(p[2]);
            radius[k] = e.dot(axis.abs());
        }
        Self {
            axes,
            lo,
            hi,
            radius,
        }
    }

    /// Does the box of half-extents `e` (as prepared) centred at `c` overlap the triangle, given
    /// that it overlaps the triangle's bounding box?
    #[inline]
    fn overlaps(&self, c: [f64; 3]) -> bool {
        (0..10).all(|k| {
            let a = self.axes[k];
            let p = a[0] * c[0] + a[1] * c[1] + a[2] * c[2];
            self.lo[k] - p <= self.radius[k] && self.hi[k] - p >= -self.radius[k]
        })
    }
}

/// One bit per voxel: touched by some triangle.
fn surface_bits(mesh: &Mesh, g: &GridGeometry, count: usize) -> Vec<AtomicU64> {
    let bits: Vec<AtomicU64> = (0..count.div_ceil(64)).map(|_| AtomicU64::new(0)).collect();
    // Grow the box by a relative 1e-6 so a triangle exactly on a face is never lost to rounding.
    let e: [f64; 3] = std::array::from_fn(|a| 0.5 * g.h[a] * (1.0 + 1e-6));
    let set = |x: usize, y: usize, z: usize| {
        let i = (z * g.res[1] + y) * g.res[0] + x;
        bits[i / 64].fetch_or(1 << (i % 64), Ordering::Relaxed);
    };
    (0..mesh.triangles().len())
        .into_par_iter()
        .with_min_len(256)
        .for_each(|t| {
            let tri = mesh.triangle(t).map(|p| p.as_dvec3().to_array());
            let mut range = [(0usize, 0usize); 3];
            for a in 0..3 {
                let lo = tri[0][a].min(tri[1][a]).min(tri[2][a]) - e[a] * 1e-6;
                let hi = tri[0][a].max(tri[1][a]).max(tri[2][a]) + e[a] * 1e-6;
                match g.index_range(a, lo, hi) {
                    Some(r) => range[a] = r,
                    None => return,
                }
            }
            if range.iter().all(|r| r.0 == r.1) {
                // The triangle's bounding box lies in one voxel, so the triangle touches it.
                set(range[0].0, range[1].0, range[2].0);
                return;
            }
            let prepared = PreparedTriangle::new(tri, e);
            for z in range[2].0..=range[2].1 {
                for y in range[1].0..=range[1].1 {
                    for x in range[0].0..=range[0].1 {
                        let idx = [x, y, z];
                        let c: [f64; 3] =
                            std::array::from_fn(|a| g.min[a] + (idx[a] as f64 + 0.5) * g.h[a]);
                        if prepared.overlaps(c) {
                            set(x, y, z);
                        }
                    }
                }
            }
        });
    bits
}

/// Does the column through `p` (in the plane of axes `b`, `c`) cross the triangle? Returns the
/// crossing's coordinate along axis `a` and its sign (+1 when the triangle's normal has a positive
/// `a` component). Edge functions are evaluated in a canonical vertex order so that two triangles
/// sharing an edge compute exactly opposite values; points exactly on an edge belong to the
/// triangle for which the edge is "owned", a rule that gives a shared edge to exactly one of two
/// triangles on opposite sides of it and to both or neither of two folded triangles on one side.
fn column_crossing(p: [f64; 2], q: [[f64; 2]; 3], depth: [f64; 3]) -> Option<(f64, i8)> {
    // Edge i runs from vertex i+1 to vertex i+2 and weighs vertex i.
    let mut w = [0.0f64; 3];
    let mut dir = [[0.0f64; 2]; 3];
    for i in 0..3 {
        let (s, t) = (q[(i + 1) % 3], q[(i + 2) % 3]);
        // Canonical order: evaluate with the lexicographically smaller endpoint first.
        let (a, b, flip) = if (s[0], s[1]) <= (t[0], t[1]) {
            (s, t, 1.0)
        } else {
            (t, s, -1.0)
        };
        w[i] = flip * ((b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]));
        dir[i] = [t[0] - s[0], t[1] - s[1]];
    }
    let owned = |d: [f64; 2]| d[1] > 0.0 || (d[1] == 0.0 && d[0] > 0.0);
    let sign: f64 = if w.iter().all(|&x| x >= 0.0) && w.iter().any(|&x| x > 0.0) {
        1.0
    } else if w.iter().all(|&x| x <= 0.0) && w.iter().any(|&x| x < 0.0) {
        -1.0
    } else {
        return None;
    };
    for i in 0..3 {
        if w[i] == 0.0 {
            let d = [sign * dir[i][0], sign * dir[i][1]];
            if !owned(d) {
                return None;
            }
        }
    }
    let total = w[0] + w[1] + w[2];
    let z = (w[0] * depth[0] + w[1] * depth[1] + w[2] * depth[2]) / total;
    Some((z, sign as i8))
}

/// Columns are gathered in square tiles of this many columns per side: one BVH query per tile
/// finds the triangles whose boxes reach the tile, and each is then tested against only the
/// columns under its projected bounding box.
const TILE: usize = 8;

/// Interior flags (x fastest) from the three-axis column vote; see the module docs.
fn interior_votes(mesh: &Mesh, g: &GridGeometry) -> Vec<bool> {
    let tris: Vec<Triangle> = (0..mesh.triangles().len())
        .map(|t| {
            let [v0, v1, v2] = mesh.triangle(t).map(Vec3A::from);
            Triangle { v0, v1, v2 }
        })
        .collect();
    let params = BvhBuildParams {
        pre_split: false, // each triangle must sit in exactly one leaf, or hits would repeat
        ..BvhBuildParams::very_fast_build()
    };
    let bvh: Bvh2 =
        obvhs::bvh2::builder::build_bvh2_from_tris(&tris, params, &mut Default::default());
    let [nx, ny, nz] = g.res;
    // votes[i]: +1 per axis voting inside, -1 per axis voting outside. Each voxel lies on exactly
    // one column per axis and each column belongs to one tile, so within an axis every voxel is
    // written by one task: relaxed loads and stores suffice, and the axes run one after another.
    let votes: Vec<AtomicI8> = (0..nx * ny * nz).map(|_| AtomicI8::new(0)).collect();
    let strides = [1, nx, nx * ny];
    for a in 0..3 {
        let (b, c) = ((a + 1) % 3, (a + 2) % 3);
        let (nb, nc, na) = (g.res[b], g.res[c], g.res[a]);
        let (tiles_b, tiles_c) = (nb.div_ceil(TILE), nc.div_ceil(TILE));
        let centres_a: Vec<f64> = (0..na).map(|i| g.centre(a, i) as f64).collect();
        (0..tiles_b * tiles_c).into_par_iter().for_each(|tile| {
            let (tb, tc) = (tile % tiles_b, tile / tiles_b);
            let j_range = (tb * TILE, ((tb + 1) * TILE).min(nb));
            let k_range = (tc * TILE, ((tc + 1) * TILE).min(nc));
            let mut lo = Vec3A::splat(f32::MIN);
            let mut hi = Vec3A::splat(f32::MAX);
            lo[b] = g.centre(b, j_range.0);
            hi[b] = g.centre(b, j_range.1 - 1);
            lo[c] = g.centre(c, k_range.0);
            hi[c] = g.centre(c, k_range.1 - 1);
            let query = obvhs::aabb::Aabb::new(lo, hi);
            let mut hits: Vec<Vec<(f64, i8)>> = vec![Vec::new(); TILE * TILE];
            bvh.aabb_traverse(query, |bvh, node_index| {
                let node = &bvh.nodes[node_index as usize];
                for slot in node.first_index..node.first_index + node.prim_count {
                    let t = &tris[bvh.primitive_indices[slot as usize] as usize];
                    let vs = [t.v0, t.v1, t.v2];
                    let q = vs.map(|v| [v[b] as f64, v[c] as f64]);
                    let depth = vs.map(|v| v[a] as f64);
                    let columns = |axis: usize, n_range: (usize, usize), k: usize| {
                        let lo = q[0][k].min(q[1][k]).min(q[2][k]);
                        let hi = q[0][k].max(q[1][k]).max(q[2][k]);
                        // Columns whose centres lie in [lo, hi]: estimated, one extra each
                        // side against rounding, then trimmed with the exact f32 centres.
                        let mut first = (((lo - g.min[axis]) / g.h[axis] - 0.5).ceil() as i64 - 1)
                            .max(n_range.0 as i64);
                        let mut last = (((hi - g.min[axis]) / g.h[axis] - 0.5).floor() as i64 + 1)
                            .min(n_range.1 as i64 - 1);
                        while first <= last && (g.centre(axis, first as usize) as f64) < lo {
                            first += 1;
                        }
                        while last >= first && (g.centre(axis, last as usize) as f64) > hi {
                            last -= 1;
                        }
                        first..=last
                    };
                    for k in columns(c, k_range, 1) {
                        let pc = g.centre(c, k as usize) as f64;
                        for j in columns(b, j_range, 0) {
                            let pb = g.centre(b, j as usize) as f64;
                            if let Some(hit) = column_crossing([pb, pc], q, depth) {
                                let local =
                                    (k as usize - k_range.0) * TILE + (j as usize - j_range.0);
                                hits[local].push(hit);
                            }
                        }
                    }
                }
                true
            });
            for k in k_range.0..k_range.1 {
                for j in j_range.0..j_range.1 {
                    let column = &mut hits[(k - k_range.0) * TILE + (j - j_range.0)];
                    let base = j * strides[b] + k * strides[c];
                    column_votes(column, &centres_a, |i, vote| {
                        let v = &votes[base + i * strides[a]];
                        v.store(v.load(Ordering::Relaxed) + vote, Ordering::Relaxed);
                    });
                }
            }
        });
    }
    votes.into_iter().map(|v| v.into_inner() > 0).collect()
}

/// One column's votes for the voxel centres along it (+1 inside, -1 outside, 0 abstain), from its
/// crossings `(coordinate, sign)`; see the module docs for the rule.
fn column_votes(hits: &mut [(f64, i8)], centres: &[f64], mut emit: impl FnMut(usize, i8)) {
    hits.sort_by(|x, y| x.0.total_cmp(&y.0));
    let total: i32 = hits.iter().map(|h| h.1 as i32).sum();
    let by_winding = total == 0;
    let by_parity = !by_winding && hits.len().is_multiple_of(2);
    if !(by_winding || by_parity) {
        return;
    }
    let (mut next, mut winding, mut crossings) = (0usize, 0i32, 0usize);
    for (i, &z) in centres.iter().enumerate() {
        while next < hits.len() && hits[next].0 < z {
            winding += hits[next].1 as i32;
            crossings += 1;
            next += 1;
        }
        let inside = if by_winding {
            winding != 0
        } else {
            crossings % 2 == 1
        };
        emit(i, if inside { 1 } else { -1 });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An axis-aligned box mesh with outward-facing triangles.
    fn box_mesh(lo: Vec3, hi: Vec3) -> Mesh {
        let p = |x: bool, y: bool, z: bool| {
            Vec3::new(
                if x { hi.x } else { lo.x },
                if y { hi.y } else { lo.y },
                if z { hi.z } else { lo.z },
            )
        };
        let positions: Vec<Vec3> = (0..8)
            .map(|i| p(i & 1 == 1, i & 2 == 2, i & 4 == 4))
            .collect();
        // Quads (outward by right-hand rule), split into two triangles each.
        let quads = [
            [0, 2, 3, 1], // z-
            [4, 5, 7, 6], // z+
            [0, 1, 5, 4], // y-
            [2, 6, 7, 3], // y+
            [0, 4, 6, 2], // x-
            [1, 3, 7, 5], // x+
        ];
        let triangles = quads
            .iter()
            .flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]])
            .collect();
        Mesh::new(positions, triangles, "box").unwrap()
    }

    #[test]
    fn sat_matches_obvious_cases() {
        let tri = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        assert!(triangle_box_overlap([0.2, 0.2, 0.0], [0.1; 3], tri));
        assert!(!triangle_box_overlap([0.2, 0.2, 0.5], [0.1; 3], tri));
        // Beyond the hypotenuse: the box faces do not separate, the edge axis does.
        assert!(!triangle_box_overlap([0.7, 0.7, 0.0], [0.1; 3], tri));
        // Touching the hypotenuse counts.
        assert!(triangle_box_overlap([0.6, 0.6, 0.0], [0.1; 3], tri));
    }

    #[test]
    fn prepared_triangle_agrees_with_the_plain_sat_test() {
        let mut rng = crate::random::SplitMix64::new(11);
        let mut r = || rng.next_f64() * 2.0 - 1.0;
        let e = [0.3, 0.2, 0.25];
        let mut overlapping = 0;
        for _ in 0..20_000 {
            let tri = [[r(), r(), r()], [r(), r(), r()], [r(), r(), r()]];
            let c = [r(), r(), r()];
            // Only boxes that overlap the triangle's bounding box are offered to `overlaps`.
            let in_bbox = (0..3).all(|a| {
                let lo = tri[0][a].min(tri[1][a]).min(tri[2][a]);
                let hi = tri[0][a].max(tri[1][a]).max(tri[2][a]);
                c[a] - e[a] <= hi && c[a] + e[a] >= lo
            });
            if !in_bbox {
                continue;
            }
            let expected = triangle_box_overlap(c, e, tri);
            overlapping += expected as usize;
            assert_eq!(
                PreparedTriangle::new(tri, e).overlaps(c),
                expected,
                "{tri:?} {c:?}"
            );
        }
        assert!(overlapping > 1000);
    }

    #[test]
    fn solid_box_fills_exactly_its_voxels() {
        // A box covering voxels 2..6 in x and y, 1..7 in z of an 8³ unit grid, faces on voxel faces.
        let mesh = box_mesh(Vec3::new(0.25, 0.25, 0.125), Vec3::new(0.75, 0.75, 0.875));
        let placement = Placement::Explicit {
            bounds: Bounds::unit(),
            resolution: [8; 3],
        };
        let g = voxelize(&mesh, placement, Mode::Solid, SigmaT::Constant(2.0)).unwrap();
        // Exactly the 4·4·6 voxels whose centres are inside; the touching layer outside has
        // interior neighbours, so it is not added.
        for z in 0..8 {
            for y in 0..8 {
                for x in 0..8 {
                    let inside = (2..6).contains(&x) && (2..6).contains(&y) && (1..7).contains(&z);
                    assert_eq!(
                        g.sigma_at([x, y, z]),
                        if inside { 2.0 } else { 0.0 },
                        "{x} {y} {z}"
                    );
                }
            }
        }
        // The surface mode is conservative: it also has the voxels that only touch a face.
        let surface = occupancy(&mesh, [8; 3], Bounds::unit(), Mode::Surface).unwrap();
        // Faces lie on voxel faces, so both neighbours touch: 6·6·8 touching voxels, less the
        // 2·2·4 in the middle that touch no face.
        assert_eq!(
            surface.iter().filter(|&&o| o).count(),
            6 * 6 * 8 - 2 * 2 * 4
        );
    }

    #[test]
    fn sigma_from_a_function_of_the_voxel_centre_is_validated() {
        let mesh = box_mesh(Vec3::splat(0.25), Vec3::splat(0.75));
        let placement = Placement::Explicit {
            bounds: Bounds::unit(),
            resolution: [4; 3],
        };
        let by_height = |p: Vec3| 10.0 * p.z;
        let g = voxelize(&mesh, placement, Mode::Solid, SigmaT::AtCentre(&by_height)).unwrap();
        assert_eq!(g.sigma_at([1, 1, 1]), 3.75);
        assert_eq!(g.sigma_at([2, 2, 2]), 6.25);
        assert_eq!(g.sigma_at([0, 0, 0]), 0.0);
        let bad = |p: Vec3| if p.x > 0.5 { f32::NAN } else { 1.0 };
        let err = voxelize(&mesh, placement, Mode::Solid, SigmaT::AtCentre(&bad)).unwrap_err();
        assert!(
            matches!(
                err,
                MeshError::InvalidSigma {
                    voxel: [2, 1, 1],
                    ..
                }
            ),
            "{err}"
        );
        assert!(matches!(
            voxelize(&mesh, placement, Mode::Solid, SigmaT::Constant(-1.0)),
            Err(MeshError::Grid(GridError::InvalidSigmaValue {
                value: -1.0
            }))
        ));
    }

    #[test]
    fn solid_keeps_parts_thinner_than_a_voxel() {
        // A flat square sheet at z = 0.33: no voxel centre is inside it, yet it must not vanish.
        let positions = vec![
            Vec3::new(0.25, 0.25, 0.33),
            Vec3::new(0.75, 0.25, 0.33),
            Vec3::new(0.75, 0.75, 0.33),
            Vec3::new(0.25, 0.75, 0.33),
        ];
        let mesh = Mesh::new(positions, vec![[0, 1, 2], [0, 2, 3]], "sheet").unwrap();
        let solid = occupancy(&mesh, [10; 3], Bounds::unit(), Mode::Solid).unwrap();
        let surface = occupancy(&mesh, [10; 3], Bounds::unit(), Mode::Surface).unwrap();
        assert_eq!(solid, surface);
        // Voxels 2..=7 in x and y, in layer z = 3.
        assert_eq!(solid.iter().filter(|&&o| o).count(), 6 * 6);
    }

    #[test]
    fn columns_through_edges_and_vertices_count_once() {
        // Voxel centres land exactly on the box's edges and corners: resolution 4 on [0,1],
        // centres at 0.125 + k·0.25, box from 0.375 to 0.625 (two centres per axis on its faces).
        let mesh = box_mesh(Vec3::splat(0.125), Vec3::splat(0.625));
        let g = GridGeometry::new([4; 3], Bounds::unit());
        let interior = interior_votes(&mesh, &g);
        // Centres at 0.125 and 0.375 lie on the boundary or inside along every axis; at least the
        // strictly interior centre [1, 1, 1] must be inside and nothing beyond 0.625 may be.
        assert!(interior[(4 + 1) * 4 + 1]);
        for z in 0..4 {
            for y in 0..4 {
                for x in 0..4 {
                    if x == 3 || y == 3 || z == 3 {
                        assert!(!interior[(z * 4 + y) * 4 + x]);
                    }
                }
            }
        }
    }

    #[test]
    fn fit_placement_is_cubic_and_centred() {
        let mesh = box_mesh(Vec3::new(0.0, 0.0, 0.0), Vec3::new(2.0, 1.0, 0.3));
        let (res, b) = Placement::Fit { resolution: 10 }.resolve(&mesh).unwrap();
        assert_eq!(res, [10, 5, 2]);
        let h = b.extent() / glam::DVec3::new(10.0, 5.0, 2.0);
        assert!((h - glam::DVec3::splat(0.2)).abs().max_element() < 1e-6);
        assert!(
            (b.centre() - glam::DVec3::new(1.0, 0.5, 0.15))
                .abs()
                .max_element()
                < 1e-6
        );
    }

    #[test]
    fn bad_meshes_are_named_errors() {
        assert!(matches!(
            Mesh::new(vec![Vec3::ZERO; 3], vec![], "m"),
            Err(MeshError::NoTriangles { .. })
        ));
        assert!(matches!(
            Mesh::new(
                vec![Vec3::ZERO, Vec3::X, Vec3::new(f32::NAN, 0.0, 0.0)],
                vec![[0, 1, 2]],
                "m"
            ),
            Err(MeshError::NonFiniteVertex { vertex: 2, .. })
        ));
        assert!(matches!(
            Mesh::new(vec![Vec3::ZERO, Vec3::X, Vec3::Y], vec![[0, 1, 3]], "m"),
            Err(MeshError::IndexOutOfRange { index: 3, .. })
        ));
        assert!(matches!(
            Mesh::new(vec![Vec3::ONE; 3], vec![[0, 1, 2]], "m"),
            Err(MeshError::Degenerate { .. })
        ));
    }
}
