//! Transports at the edge: adapters between the streaming core ([`crate::stream`]) and
//! the outside. iceoryx2 (live views from a trainer in, the partial mesh out), MCAP
//! (recordings replayed in, view recordings and mesh logs out), and the protobuf
//! messages both carry, built from the `.proto` files in `schemas/`.

pub mod ipc;
pub mod mcap_io;
pub mod mcap_read;
pub mod messages;
pub mod proto;

use crate::camera::Camera;
use crate::render::RenderOutput;

/// Priors from a view's own images (a replayed or published view): RGB (`H x W x 3` bytes;
/// mid-grey without) and depth (camera z; valid where finite and > 0, 0 elsewhere), alpha
/// and mask from the depth, normals derived from it (world frame,
/// [`crate::depth::normals`]) as the network expects; no second median depth.
pub(crate) fn priors_from_images(camera: &Camera, rgb: Option<&[u8]>, depth: Vec<f32>) -> RenderOutput {
    let (w, h) = (camera.width, camera.height);
    let n = (w * h) as usize;
    let mask: Vec<bool> = depth.iter().map(|&d| d > 0.0 && d.is_finite()).collect();
    let depth: Vec<f32> = depth.iter().zip(&mask).map(|(&d, &m)| if m { d } else { 0.0 }).collect();
    let rgb = match rgb {
        Some(b) => b.iter().map(|&v| v as f32 / 255.0).collect(),
        None => vec![0.5; n * 3],
    };
    let normal = crate::depth::normals::normals_from_depth(camera, &depth, crate::depth::normals::NormalFrame::World);
    RenderOutput {
        width: w,
        height: h,
        rgb,
        alpha: mask.iter().map(|&m| m as u8 as f32).collect(),
        depth_expected: depth.clone(),
        depth_median: depth,
        depth_median_alt: Vec::new(),
        normal,
        mask,
        visible: 0,
        intersections: 0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{Mat3, Vec3};

    #[test]
    fn a_published_views_one_depth_plane_leaves_the_expected_depth_unknown() {
        let cam = Camera::from_cam_to_world("c".into(), 4, 2, [4.0, 4.0, 2.0, 1.0], Mat3::IDENTITY, Vec3::ZERO);
        let depth = vec![1.0, 2.0, 0.0, f32::NAN, 1.5, 1.5, 3.0, -1.0];
        let p = priors_from_images(&cam, None, depth);
        assert_eq!(p.depth_median, vec![1.0, 2.0, 0.0, 0.0, 1.5, 1.5, 3.0, 0.0]);
        assert!(p.known_expected_depth().is_empty(), "a copy of the median is no expected depth");
        // A render's own expected depth is known.
        let mut r = p.clone();
        r.depth_expected[0] = 0.9;
        assert_eq!(r.known_expected_depth(), &r.depth_expected[..]);
    }
}
