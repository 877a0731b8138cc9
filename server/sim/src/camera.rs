//! A headless RGB-D camera: one ray per pixel cast against the physics scene, Lambert shading
//! under the trial's lighting, depth in millimetres.

use rapier3d::glamx::glam::Vec3;
use rapier3d::prelude::*;
use serde::{Deserialize, Serialize};

use crate::cell::Sim;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraConfig {
    pub width: u32,
    pub height: u32,
    /// Vertical field of view.
    pub fov_deg: f32,
    pub eye: [f32; 3],
    pub look_at: [f32; 3],
}

impl Default for CameraConfig {
    /// The cell's front camera: across the table, looking at the workspace.
    fn default() -> Self {
        CameraConfig { width: 128, height: 96, fov_deg: 55.0, eye: [1.15, 0.02, 0.72], look_at: [0.48, 0.03, 0.04] }
    }
}

/// Depth value for pixels that see nothing within range.
pub const NO_DEPTH: u16 = 0;
const MAX_RANGE_M: f32 = 4.0;
const BACKGROUND: [u8; 3] = [38, 42, 50];

#[derive(Debug, Clone, PartialEq)]
pub struct RgbdFrame {
    pub width: u32,
    pub height: u32,
    /// Row-major RGB, 3 bytes a pixel.
    pub rgb: Vec<u8>,
    /// Row-major depth along the optical axis, millimetres (0 = nothing in range).
    pub depth_mm: Vec<u16>,
}

impl RgbdFrame {
    /// Fraction of pixels that hit something: a blank or all-background frame is degenerate.
    pub fn coverage(&self) -> f32 {
        self.depth_mm.iter().filter(|d| **d != NO_DEPTH).count() as f32 / self.depth_mm.len().max(1) as f32
    }

    /// Standard deviation of the luminance: a frame of one flat colour is degenerate.
    pub fn contrast(&self) -> f32 {
        let lum: Vec<f32> = self.rgb.chunks(3).map(|p| 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32).collect();
        let n = lum.len().max(1) as f32;
        let mean = lum.iter().sum::<f32>() / n;
        (lum.iter().map(|l| (l - mean) * (l - mean)).sum::<f32>() / n).sqrt()
    }
}

pub fn render(sim: &Sim, cam: &CameraConfig) -> RgbdFrame {
    let (w, h) = (cam.width.max(1), cam.height.max(1));
    let eye = Vec3::from(cam.eye);
    let forward = (Vec3::from(cam.look_at) - eye).normalize();
    let right = forward.cross(Vec3::Z).normalize();
    let up = right.cross(forward);
    let tan = (cam.fov_deg.to_radians() / 2.0).tan();
    let aspect = w as f32 / h as f32;
    let lighting = sim.conditions.lighting;
    let az = lighting.azimuth_deg.to_radians();
    let light = Vec3::new(az.cos() * 0.6, az.sin() * 0.6, 0.8).normalize();

    let world = sim.world();
    let pipeline = world.query_pipeline();
    let mut rgb = Vec::with_capacity((w * h * 3) as usize);
    let mut depth_mm = Vec::with_capacity((w * h) as usize);
    for v in 0..h {
        for u in 0..w {
            let x = (2.0 * (u as f32 + 0.5) / w as f32 - 1.0) * tan * aspect;
            let y = (1.0 - 2.0 * (v as f32 + 0.5) / h as f32) * tan;
            let dir = (forward + right * x + up * y).normalize();
            let ray = Ray::new(eye, dir);
            match pipeline.cast_ray_and_get_normal(&ray, MAX_RANGE_M, true) {
                Some((handle, hit)) => {
                    let data = world.colliders[handle].user_data;
                    let base = [(data >> 16) as u8, (data >> 8) as u8, data as u8];
                    let n = hit.normal;
                    let diffuse = n.dot(light).max(0.0);
                    let shade = (0.35 + 0.65 * diffuse) * lighting.intensity;
                    rgb.extend(base.iter().map(|c| (*c as f32 * shade).clamp(0.0, 255.0) as u8));
                    let z = hit.time_of_impact * dir.dot(forward) * 1000.0;
                    depth_mm.push(z.round().clamp(1.0, u16::MAX as f32) as u16);
                }
                None => {
                    rgb.extend(BACKGROUND.iter().map(|c| (*c as f32 * lighting.intensity).min(255.0) as u8));
                    depth_mm.push(NO_DEPTH);
                }
            }
        }
    }
    RgbdFrame { width: w, height: h, rgb, depth_mm }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Conditions, Location};
    use portal_protocol::Task;

    #[test]
    fn renders_the_scene_with_depth_and_lighting() {
        let mut c = Conditions::new(Task::Scooping, "red-wide-bowl", "beans", Location::FrontCentre, 3);
        let sim = Sim::new(&c).unwrap();
        let cam = CameraConfig::default();
        let f = render(&sim, &cam);
        assert_eq!(f.rgb.len(), (cam.width * cam.height * 3) as usize);
        assert_eq!(f.depth_mm.len(), (cam.width * cam.height) as usize);
        assert!(f.coverage() > 0.5, "the table fills most of the view: {}", f.coverage());
        assert!(f.contrast() > 10.0, "not a flat image: {}", f.contrast());
        let centre = f.depth_mm[(cam.height / 2 * cam.width + cam.width / 2) as usize];
        assert!((600..1500).contains(&centre), "workspace about a metre away: {centre} mm");
        // The red bowl is visible.
        assert!(f.rgb.chunks(3).any(|p| p[0] > 120 && p[1] < 70 && p[2] < 70), "red target in view");
        // Dimmer light, darker image.
        c.lighting.intensity = 0.5;
        let dim = render(&Sim::new(&c).unwrap(), &cam);
        let sum = |f: &RgbdFrame| f.rgb.iter().map(|v| *v as u64).sum::<u64>();
        assert!(sum(&dim) < sum(&f) * 6 / 10);
    }
}
