//! Shadow maps: a cell's transmittance across its shadow for one direction, the ground truth of
//! the level-of-detail walk.
//!
//! For a direction `d`, take its dominant axis `a` (the largest `|d_a|`, the lowest index on a
//! tie) and the two others `b < e`. A line of direction `d` is named by where it crosses the
//! plane `x_a = i_a` of a cell `(i_a, i_b, i_e)` (cell units): `(u, v) = (x_b − i_b, x_e − i_e)`
//! there. It meets the cell iff `u ∈ [min(0, −s_b), 1 + max(0, −s_b))`, `s_b = d_b / d_a` (and
//! likewise `v` with `s_e`): the cell's shadow is that rectangle, `1 + |s|` cells wide. Lines
//! along `d` and `−d` are the same lines, so a map depends on the shears alone, continuously
//! within each dominant axis.
//!
//! A cell's map is [`MAP`] × [`MAP`] texels over its shadow; each texel holds the mean, over the
//! lines through it, of the cell's transmittance `exp(−∫σ_t)` and of "crosses no medium of the
//! cell" (1 where no line of the texel meets the cell). A line's transmittance through a volume is
//! exactly the product of its cells', so maps multiplied along a line answer it but for the
//! variation within a texel (the maps are box-filtered) and the correlation between the cells a
//! texel's lines cross.

use crate::{DVec3, DdaTracer, Ray, Skipping};
use voxel_grid::{Bounds, VoxelGrid};

/// Texels per shadow-map edge.
pub const MAP: usize = 8;
/// Numbers per cell's maps: the transmittance texels, then the clear ones.
pub const MAP_VALUES: usize = 2 * MAP * MAP;

/// How a direction's lines are named in the cells' shadows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frame {
    /// The dominant axis.
    pub axis: usize,
    /// The other two axes, in increasing order.
    pub across: [usize; 2],
    /// `d_b / d_a` and `d_e / d_a`, each in [−1, 1].
    pub shear: [f64; 2],
}

impl Frame {
    /// The frame of direction `d` (non-zero).
    pub fn of(d: DVec3) -> Self {
        let m = [d.x.abs(), d.y.abs(), d.z.abs()];
        let axis = if m[0] >= m[1] && m[0] >= m[2] {
            0
        } else if m[1] >= m[2] {
            1
        } else {
            2
        };
        let across = match axis {
            0 => [1, 2],
            1 => [0, 2],
            _ => [0, 1],
        };
        let shear = across.map(|o| (d[o] / d[axis]).clamp(-1.0, 1.0) + 0.0);
        Self {
            axis,
            across,
            shear,
        }
    }

    /// Where the shadow starts along each across axis (`min(0, −s)`), cell units.
    pub fn shadow_start(&self) -> [f64; 2] {
        self.shear.map(|s| (-s).min(0.0))
    }

    /// The shadow's width along each across axis (`1 + |s|`), cell units.
    pub fn shadow_width(&self) -> [f64; 2] {
        self.shear.map(|s| 1.0 + s.abs())
    }

    /// The texel of local coordinates `(u, v)`, or `None` outside the shadow.
    #[inline(always)]
    pub fn texel(&self, u: f64, v: f64) -> Option<usize> {
        let start = self.shadow_start();
        let width = self.shadow_width();
        let tu = (u - start[0]) / width[0] * MAP as f64;
        let tv = (v - start[1]) / width[1] * MAP as f64;
        if !(tu >= 0.0 && tu < MAP as f64 && tv >= 0.0 && tv < MAP as f64) {
            return None;
        }
        Some(tu as usize + MAP * tv as usize)
    }
}

/// The exact maps of a cell of `edge³` voxels (`sigma`, x fastest, σ_t in 1/voxel edge) for
/// `frame`, each texel the mean over `lines × lines` lines through it: [`MAP_VALUES`] numbers.
pub fn exact_maps(sigma: &[f32], edge: usize, frame: &Frame, lines: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; MAP_VALUES];
    let n = edge as f64;
    let grid = VoxelGrid::new(
        [edge; 3],
        Bounds::new([0.0; 3], [n; 3]).expect("a positive box"),
        sigma.to_vec(),
    )
    .expect("σ of a valid grid");
    let tracer =
        DdaTracer::with_options(&grid, Skipping::None, None).expect("no skipping structure");
    let mut dir = [0.0f64; 3];
    dir[frame.axis] = 1.0;
    dir[frame.across[0]] = frame.shear[0];
    dir[frame.across[1]] = frame.shear[1];
    let dir = DVec3::from_array(dir);
    let mut rays = Vec::with_capacity(MAP * MAP * lines * lines);
    for [u, v] in texel_lines(frame, lines) {
        // The line through (u, v) on the plane x_a = 0 (voxel units), from one voxel before it.
        let mut o = [0.0f64; 3];
        o[frame.axis] = -1.0;
        o[frame.across[0]] = u * n - frame.shear[0];
        o[frame.across[1]] = v * n - frame.shear[1];
        rays.push(Ray::new(DVec3::from_array(o), dir).expect("a valid line"));
    }
    let answers = tracer.trace_rays(&rays);
    let per = (lines * lines) as f32;
    for (t, chunk) in answers.chunks(lines * lines).enumerate() {
        out[t] = chunk.iter().map(|a| a.tau as f32).sum::<f32>() / per;
        out[MAP * MAP + t] = chunk.iter().filter(|a| !a.occluded).count() as f32 / per;
    }
    out
}

/// Where each texel's `lines × lines` lines cross the plane `x_a = 0` (cell units), texel by
/// texel (rows of texels, then rows of lines within each): the one order [`exact_maps`] and
/// [`texel_chords`] share.
fn texel_lines(frame: &Frame, lines: usize) -> impl Iterator<Item = [f64; 2]> {
    let (start, width) = (frame.shadow_start(), frame.shadow_width());
    let at = move |a: usize, texel: usize, line: usize| {
        start[a] + width[a] * (texel as f64 + (line as f64 + 0.5) / lines as f64) / MAP as f64
    };
    (0..MAP).flat_map(move |tv| {
        (0..MAP).flat_map(move |tu| {
            (0..lines).flat_map(move |j| (0..lines).map(move |i| [at(0, tu, i), at(1, tv, j)]))
        })
    })
}

/// The chords (cell edges) through the unit cell of each texel's `lines × lines` lines (the
/// lines [`exact_maps`] averages), texel by texel: `MAP² · lines²` numbers, 0 for a line that
/// misses the cell.
pub fn texel_chords(frame: &Frame, lines: usize) -> Vec<f32> {
    texel_lines(frame, lines)
        .map(|[u, v]| unit_chord(u, v, frame.shear) as f32)
        .collect()
}

/// The length (cell edges) inside the unit cell of the line through `(u, v)` at `x_a = 0` with
/// shears `s`.
#[inline]
pub fn unit_chord(u: f64, v: f64, s: [f64; 2]) -> f64 {
    // x_a runs over [0, 1]; the across coordinates u + s_b·x_a and v + s_e·x_a must lie in [0, 1].
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, sh) in [(u, s[0]), (v, s[1])] {
        if sh == 0.0 {
            if !(0.0..1.0).contains(&p) {
                return 0.0;
            }
            continue;
        }
        let (a, b) = ((0.0 - p) / sh, (1.0 - p) / sh);
        t0 = t0.max(a.min(b));
        t1 = t1.min(a.max(b));
    }
    if t1 <= t0 {
        return 0.0;
    }
    (t1 - t0) * (1.0 + s[0] * s[0] + s[1] * s[1]).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_pick_the_dominant_axis_and_its_shears() {
        let f = Frame::of(DVec3::new(0.2, -0.9, 0.3));
        assert_eq!((f.axis, f.across), (1, [0, 2]));
        assert!((f.shear[0] + 0.2 / 0.9).abs() < 1e-15 && (f.shear[1] + 0.3 / 0.9).abs() < 1e-15);
        // d and −d name the same lines.
        assert_eq!(Frame::of(DVec3::new(-0.2, 0.9, -0.3)), f);
        let f = Frame::of(DVec3::new(0.0, 0.0, -1.0));
        assert_eq!((f.axis, f.shear), (2, [0.0, 0.0]));
        assert_eq!(f.texel(0.0, 0.0), Some(0));
        assert_eq!(f.texel(0.999, 0.999), Some(MAP * MAP - 1));
        assert_eq!(f.texel(1.0, 0.5), None);
    }

    #[test]
    fn exact_maps_of_a_constant_cell_along_an_axis() {
        // σ 0.25 per voxel edge over 4 voxels along z: every texel transmits e^−1 and is hit.
        let maps = exact_maps(&vec![0.25; 64], 4, &Frame::of(DVec3::Z), 2);
        for t in 0..MAP * MAP {
            assert!((maps[t] - (-1.0f32).exp()).abs() < 1e-6);
            assert_eq!(maps[MAP * MAP + t], 0.0);
        }
    }

    #[test]
    fn texel_chords_give_the_exact_maps_of_a_constant_cell() {
        // A constant cell's texel: the mean over its lines of e^(−σ·chord), and the fraction of
        // them that miss it.
        let frame = Frame::of(DVec3::new(0.35, -0.5, 0.79).normalize());
        let lines = 3;
        let chords = texel_chords(&frame, lines);
        let maps = exact_maps(&vec![0.05; 512], 8, &frame, lines);
        let per = lines * lines;
        for t in 0..MAP * MAP {
            let c = &chords[t * per..][..per];
            let tau = c.iter().map(|&l| (-0.05 * 8.0 * l).exp()).sum::<f32>() / per as f32;
            let clear = c.iter().filter(|&&l| l == 0.0).count() as f32 / per as f32;
            assert!((maps[t] - tau).abs() < 1e-5, "{t}: {} {tau}", maps[t]);
            assert!((maps[MAP * MAP + t] - clear).abs() < 1e-6, "{t}");
        }
    }
}
