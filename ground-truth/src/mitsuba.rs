//! A Mitsuba 3 scene of `voxtau render`'s view of a grid, so the same volume can be rendered
//! with full light transport beside voxtau's throughput.
//!
//! The scene holds a `heterogeneous` medium whose `sigma_t` is a `gridvolume` of the grid's
//! `.vol` file (nearest-neighbour lookups: voxtau's voxels are constant), placed by `to_world` on
//! the grid's box; a `cube` with a `null` BSDF bounding it as the medium's interior; a
//! homogeneous albedo; a `directional` emitter along the light's travel direction; and an
//! `orthographic` sensor whose pixels are [`OrthoView`]'s rays (same origin plane, direction,
//! pixel size and orientation). Two defaults can be overridden when loading
//! (`mi.load_file(path, albedo=…, ambient=…)`): the albedo, and the radiance of a constant
//! environment (0 by default, so only the directional light illuminates); with `albedo=0,
//! ambient=1` a camera ray's radiance is its transmittance, which is how the scene is tested.

use crate::render::OrthoView;
use crate::{DVec3, light_travel_direction};
use voxel_grid::Bounds;

/// What the scene looks like besides the grid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneOptions {
    /// Light azimuth, degrees from +x towards +y.
    pub phi_degrees: f64,
    /// Light polar angle, degrees from +z.
    pub theta_degrees: f64,
    /// Image width, pixels.
    pub width: usize,
    /// Image height, pixels.
    pub height: usize,
    /// Single-scattering albedo of the medium, in [0, 1].
    pub albedo: f64,
    /// Samples per pixel of the film.
    pub samples_per_pixel: usize,
}

fn vector(v: DVec3) -> String {
    format!("{:?}, {:?}, {:?}", v.x, v.y, v.z)
}

/// The scene's XML for a grid over `bounds` stored in the `.vol` file `volume_file` (a path
/// Mitsuba resolves relative to the scene file).
pub fn scene_xml(bounds: Bounds, volume_file: &str, options: &SceneOptions) -> String {
    let (phi, theta) = (
        options.phi_degrees.to_radians(),
        options.theta_degrees.to_radians(),
    );
    let view = OrthoView::new(bounds, phi, theta, options.width, options.height);
    let lo = bounds.min();
    let extent = bounds.extent();
    let centre = lo + extent * 0.5;
    // The film spans x ∈ [−1, 1] (and y ∈ [−1/aspect, 1/aspect]) in camera space.
    let half_width = view.right.length() * options.width as f64 * 0.5;
    let up = -view.down.normalize();
    let d = light_travel_direction(phi, theta);
    let escaped: String = volume_file
        .replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('"', "&quot;");
    format!(
        r#"<?xml version="1.0" encoding="utf-8"?>
<!-- Written by voxtau: the view of `voxtau render --phi {phi_deg} --theta {theta_deg} --size {w}x{h}`. -->
<scene version="3.0.0">
    <default name="albedo" value="{albedo:?}"/>
    <default name="ambient" value="0"/>
    <default name="spp" value="{spp}"/>

    <integrator type="volpath">
        <integer name="max_depth" value="-1"/>
    </integrator>

    <sensor type="orthographic">
        <transform name="to_world">
            <scale x="{half_width:?}" y="{half_width:?}"/>
            <lookat origin="{origin}" target="{target}" up="{up}"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="{w}"/>
            <integer name="height" value="{h}"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <emitter type="directional">
        <vector name="direction" value="{direction}"/>
        <rgb name="irradiance" value="1"/>
    </emitter>

    <emitter type="constant">
        <rgb name="radiance" value="$ambient"/>
    </emitter>

    <medium type="heterogeneous" id="grid">
        <rgb name="albedo" value="$albedo"/>
        <float name="scale" value="1"/>
        <volume name="sigma_t" type="gridvolume">
            <string name="filename" value="{file}"/>
            <string name="filter_type" value="nearest"/>
            <transform name="to_world">
                <scale value="{scale}"/>
                <translate value="{lo}"/>
            </transform>
        </volume>
    </medium>

    <shape type="cube">
        <transform name="to_world">
            <scale value="{half}"/>
            <translate value="{centre}"/>
        </transform>
        <bsdf type="null"/>
        <ref name="interior" id="grid"/>
    </shape>
</scene>
"#,
        phi_deg = options.phi_degrees,
        theta_deg = options.theta_degrees,
        w = options.width,
        h = options.height,
        albedo = options.albedo,
        spp = options.samples_per_pixel,
        origin = vector(view.centre),
        target = vector(view.centre + view.direction),
        up = vector(up),
        direction = vector(d),
        file = escaped,
        scale = vector(extent),
        lo = vector(lo),
        half = vector(extent * 0.5),
        centre = vector(centre),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use voxel_grid::Vec3;

    #[test]
    fn the_scene_places_the_grid_and_the_camera_of_the_view() {
        let bounds = Bounds::new(Vec3::new(-1.0, 0.5, 2.0), Vec3::new(1.0, 1.5, 3.0)).unwrap();
        let options = SceneOptions {
            phi_degrees: 0.0,
            theta_degrees: 90.0,
            width: 40,
            height: 20,
            albedo: 0.5,
            samples_per_pixel: 16,
        };
        let xml = scene_xml(bounds, "g&1.vol", &options);
        // Light from +x travels along −x; the volume's unit cube is scaled to the box and moved
        // to its corner; the bounding cube ([−1, 1]³) is scaled by half the extent.
        assert!(
            xml.contains(
                r#"<vector name="direction" value="-1.0, -0.0, -6.123233995736766e-17"/>"#
            ),
            "{xml}"
        );
        assert!(xml.contains(r#"<scale value="2.0, 1.0, 1.0"/>"#));
        assert!(xml.contains(r#"<translate value="-1.0, 0.5, 2.0"/>"#));
        assert!(xml.contains(r#"<scale value="1.0, 0.5, 0.5"/>"#));
        assert!(xml.contains(r#"<translate value="0.0, 1.0, 2.5"/>"#));
        assert!(xml.contains(r#"value="g&amp;1.vol""#));
        // Seen along −x the box is 1 wide (y) and 1 high (z); at 40x20 pixels the height binds:
        // 1/20 per pixel, so the film is 2 wide and its half-width is 1.
        let at = xml.find(r#"<scale x=""#).unwrap() + 10;
        let half: f64 = xml[at..].split('"').next().unwrap().parse().unwrap();
        assert!((half - 1.0).abs() < 1e-12, "{half}");
    }
}
