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

impl CameraConfig {
    /// The evaluation video's camera: the front camera's view at 320 × 240, for people to
    /// judge a trial by (policies keep observing the front camera at their own size).
    pub fn video() -> Self {
        CameraConfig::default().at_video_size()
    }

    /// This camera's view at the evaluation video's size.
    pub fn at_video_size(self) -> Self {
        CameraConfig { width: 320, height: 240, ..self }
    }

    /// The screen's right and "into the picture" on the table, for a console that drives the
    /// arm the way this camera shows it.
    pub fn screen_axes(&self) -> Option<portal_protocol::teleop::ScreenAxes> {
        portal_protocol::teleop::ScreenAxes::of_camera(self.eye, self.look_at)
    }
}

/// What a moving collider's box can cover on screen.
enum Footprint {
    /// Part of it is behind the camera: any pixel may see it.
    Everything,
    /// Off screen.
    Nothing,
    /// Pixels `(u0, v0)` to `(u1, v1)`, inclusive.
    Pixels(u32, u32, u32, u32),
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

/// The camera's rays and how the scene is lit: what every pixel of every frame shares.
struct View {
    w: u32,
    h: u32,
    eye: Vec3,
    forward: Vec3,
    right: Vec3,
    up: Vec3,
    tan: f32,
    aspect: f32,
    light: Vec3,
    intensity: f32,
}

impl View {
    fn new(sim: &Sim, cam: &CameraConfig) -> View {
        let (w, h) = (cam.width.max(1), cam.height.max(1));
        let eye = Vec3::from(cam.eye);
        let forward = (Vec3::from(cam.look_at) - eye).normalize();
        let right = forward.cross(Vec3::Z).normalize();
        let up = right.cross(forward);
        let lighting = sim.conditions.lighting;
        let az = lighting.azimuth_deg.to_radians();
        let light = Vec3::new(az.cos() * 0.6, az.sin() * 0.6, 0.8).normalize();
        View {
            w,
            h,
            eye,
            forward,
            right,
            up,
            tan: (cam.fov_deg.to_radians() / 2.0).tan(),
            aspect: w as f32 / h as f32,
            light,
            intensity: lighting.intensity,
        }
    }

    fn ray(&self, u: u32, v: u32) -> Ray {
        let x = (2.0 * (u as f32 + 0.5) / self.w as f32 - 1.0) * self.tan * self.aspect;
        let y = (1.0 - 2.0 * (v as f32 + 0.5) / self.h as f32) * self.tan;
        Ray::new(self.eye, (self.forward + self.right * x + self.up * y).normalize())
    }

    /// One pixel: (rgb, depth) of the nearest collider the filter admits along its ray.
    fn shade(&self, sim: &Sim, filter: QueryFilter<'_>, u: u32, v: u32) -> ([u8; 3], u16) {
        self.shade_within(sim, filter, u, v, MAX_RANGE_M).map_or_else(|| self.background(), |(c, d, _)| (c, d))
    }

    fn background(&self) -> ([u8; 3], u16) {
        (BACKGROUND.map(|c| (c as f32 * self.intensity).min(255.0) as u8), NO_DEPTH)
    }

    /// The nearest collider the filter admits closer than `max_toi` along the pixel's ray:
    /// (rgb, depth, distance).
    fn shade_within(&self, sim: &Sim, filter: QueryFilter<'_>, u: u32, v: u32, max_toi: f32) -> Option<([u8; 3], u16, f32)> {
        let world = sim.world();
        let ray = self.ray(u, v);
        let (handle, hit) = world.query_pipeline_with_filter(filter).cast_ray_and_get_normal(&ray, max_toi, true)?;
        Some(self.lit(&world.colliders[handle], &ray, &hit))
    }

    /// What a ray that hit `collider` shows: (rgb, depth, distance).
    fn lit(&self, collider: &Collider, ray: &Ray, hit: &RayIntersection) -> ([u8; 3], u16, f32) {
        let data = collider.user_data;
        let base = [(data >> 16) as u8, (data >> 8) as u8, data as u8];
        let diffuse = hit.normal.dot(self.light).max(0.0);
        let shade = (0.35 + 0.65 * diffuse) * self.intensity;
        let z = hit.time_of_impact * ray.dir.dot(self.forward) * 1000.0;
        let colour = base.map(|c| (c as f32 * shade).clamp(0.0, 255.0) as u8);
        (colour, z.round().clamp(1.0, u16::MAX as f32) as u16, hit.time_of_impact)
    }

    /// The pixels the box can cover.
    fn footprint(&self, mins: Vec3, maxs: Vec3) -> Footprint {
        let (mut u0, mut u1, mut v0, mut v1) = (f32::MAX, f32::MIN, f32::MAX, f32::MIN);
        for i in 0..8 {
            let p = Vec3::new(
                if i & 1 == 0 { mins.x } else { maxs.x },
                if i & 2 == 0 { mins.y } else { maxs.y },
                if i & 4 == 0 { mins.z } else { maxs.z },
            );
            let d = p - self.eye;
            let z = d.dot(self.forward);
            if z < 1e-3 {
                return Footprint::Everything;
            }
            let u = (d.dot(self.right) / (z * self.tan * self.aspect) + 1.0) * self.w as f32 / 2.0 - 0.5;
            let v = (1.0 - d.dot(self.up) / (z * self.tan)) * self.h as f32 / 2.0 - 0.5;
            (u0, u1, v0, v1) = (u0.min(u), u1.max(u), v0.min(v), v1.max(v));
        }
        // A pixel margin covers rounding; off-screen boxes cover nothing.
        let (u0, v0) = ((u0 - 1.0).floor().max(0.0), (v0 - 1.0).floor().max(0.0));
        let (u1, v1) = ((u1 + 1.0).ceil().min(self.w as f32 - 1.0), (v1 + 1.0).ceil().min(self.h as f32 - 1.0));
        if u0 <= u1 && v0 <= v1 { Footprint::Pixels(u0 as u32, v0 as u32, u1 as u32, v1 as u32) } else { Footprint::Nothing }
    }
}

/// Renders one frame from scratch, every ray cast against the whole scene.
pub fn render(sim: &Sim, cam: &CameraConfig) -> RgbdFrame {
    let view = View::new(sim, cam);
    let (w, h) = (view.w, view.h);
    let mut rgb = Vec::with_capacity((w * h * 3) as usize);
    let mut depth_mm = Vec::with_capacity((w * h) as usize);
    for v in 0..h {
        for u in 0..w {
            let (c, d) = view.shade(sim, QueryFilter::default(), u, v);
            rgb.extend(c);
            depth_mm.push(d);
        }
    }
    RgbdFrame { width: w, height: h, rgb, depth_mm }
}

/// A camera that renders an episode's frames. Fixed colliders (table, containers, walls) do
/// not move during an episode, so what a ray sees of them is cast once, on the first frame;
/// later frames cast again only the rays that can meet something moving (the pixels that the
/// projected bounding box of a moving collider covers), each against the moving colliders
/// whose box covers that pixel rather than the whole scene, and keep the rest. The frames are
/// the same as casting every ray every time (`tests::cached_frames_equal_full_renders`: the
/// same depth everywhere, the same colour but where two fixed surfaces touch), at a fraction
/// of the rays. One renderer serves one episode: [`Renderer::reset`] it for the
/// next scene.
pub struct Renderer {
    cam: CameraConfig,
    /// Per pixel, what the fixed scene alone shows, and how far along the ray.
    fixed: Option<Vec<([u8; 3], u16, f32)>>,
}

impl Renderer {
    pub fn new(cam: CameraConfig) -> Renderer {
        Renderer { cam, fixed: None }
    }

    /// Forgets the fixed scene (a new episode, or a scene that changed).
    pub fn reset(&mut self) {
        self.fixed = None;
    }

    pub fn render(&mut self, sim: &Sim) -> RgbdFrame {
        let view = View::new(sim, &self.cam);
        let (w, h) = (view.w, view.h);
        let fixed = self.fixed.get_or_insert_with(|| {
            let only_fixed = QueryFilter::only_fixed();
            let (bg, nothing) = view.background();
            (0..h)
                .flat_map(|v| (0..w).map(move |u| (u, v)))
                .map(|(u, v)| view.shade_within(sim, only_fixed, u, v, MAX_RANGE_M).unwrap_or((bg, nothing, MAX_RANGE_M)))
                .collect()
        });
        // Which moving colliders each pixel may see, one list per pixel (`first[i]..first[i + 1]`
        // of `seen_by`, indices into `boxes`): a re-cast ray is tested against those shapes
        // alone instead of walking the whole scene's tree.
        let world = sim.world();
        let mut everywhere: Vec<&Collider> = Vec::new();
        let mut boxes: Vec<(&Collider, [u32; 4])> = Vec::new();
        for (_, c) in world.colliders.iter() {
            let is_fixed = c.parent().and_then(|b| world.bodies.get(b)).is_none_or(|b| b.is_fixed());
            if is_fixed || !c.is_enabled() {
                continue;
            }
            let aabb = c.compute_aabb();
            match view.footprint(aabb.mins, aabb.maxs) {
                Footprint::Pixels(u0, v0, u1, v1) => boxes.push((c, [u0, v0, u1, v1])),
                Footprint::Everything => everywhere.push(c),
                Footprint::Nothing => {}
            }
        }
        let mut first = vec![0u32; (w * h + 1) as usize];
        for (_, [u0, v0, u1, v1]) in &boxes {
            for v in *v0..=*v1 {
                for n in &mut first[(v * w + u0 + 1) as usize..=(v * w + u1 + 1) as usize] {
                    *n += 1;
                }
            }
        }
        for i in 1..first.len() {
            first[i] += first[i - 1];
        }
        let mut filled = first.clone();
        let mut seen_by = vec![0u32; first[(w * h) as usize] as usize];
        for (k, (_, [u0, v0, u1, v1])) in boxes.iter().enumerate() {
            for v in *v0..=*v1 {
                for u in *u0..=*u1 {
                    let i = (v * w + u) as usize;
                    seen_by[filled[i] as usize] = k as u32;
                    filled[i] += 1;
                }
            }
        }
        let mut rgb = Vec::with_capacity((w * h * 3) as usize);
        let mut depth_mm = Vec::with_capacity((w * h) as usize);
        for v in 0..h {
            for u in 0..w {
                let i = (v * w + u) as usize;
                let (fc, fd, ftoi) = fixed[i];
                let candidates = &seen_by[first[i] as usize..first[i + 1] as usize];
                // Only what moves needs casting, and only nearer than the fixed scene's hit.
                let mut nearest: Option<([u8; 3], u16, f32)> = None;
                if !candidates.is_empty() || !everywhere.is_empty() {
                    let ray = view.ray(u, v);
                    for c in everywhere.iter().copied().chain(candidates.iter().map(|k| boxes[*k as usize].0)) {
                        let within = nearest.map_or(ftoi, |n| n.2);
                        if let Some(hit) = c.shape().cast_ray_and_get_normal(c.position(), &ray, within, true)
                            && (nearest.is_none() || hit.time_of_impact < within)
                        {
                            nearest = Some(view.lit(c, &ray, &hit));
                        }
                    }
                }
                let (c, d) = nearest.map_or((fc, fd), |(c, d, _)| (c, d));
                rgb.extend(c);
                depth_mm.push(d);
            }
        }
        RgbdFrame { width: w, height: h, rgb, depth_mm }
    }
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

    #[test]
    fn cached_frames_equal_full_renders() {
        for (task, target, material) in [(Task::Scooping, "red-wide-bowl", "beans"), (Task::Pouring, "white-square-bowl", "rice")] {
            let c = Conditions::new(task, target, material, Location::FrontCentre, 7);
            let mut sim = Sim::new(&c).unwrap();
            let expert = crate::expert::Expert::new(&sim);
            let mut cached = Renderer::new(CameraConfig::video());
            for step in 0..240 {
                if step % 40 == 0 {
                    let full = render(&sim, &CameraConfig::video());
                    let fast = cached.render(&sim);
                    // Depth is the same everywhere. Where two fixed surfaces touch (a bowl's
                    // base on the table) both are hit at the same distance and the BVH's order
                    // picks one; that order shifts as things move, so a full render flickers
                    // between the two there and the cached one does not.
                    assert_eq!(fast.depth_mm, full.depth_mm, "{task} step {step}: depth");
                    let recoloured = (0..full.depth_mm.len()).filter(|&i| fast.rgb[3 * i..3 * i + 3] != full.rgb[3 * i..3 * i + 3]).count();
                    assert!(recoloured * 100 < full.depth_mm.len(), "{task} step {step}: {recoloured} pixels change colour");
                }
                let a = expert.act(&sim);
                sim.step(&a);
            }
        }
    }

    /// A point moved along the camera's screen axes moves on screen the way they say, as the
    /// renderer projects it: right goes right, away goes up the picture.
    #[test]
    fn screen_axes_follow_the_picture() {
        let sim = Sim::new(&Conditions::new(Task::Scooping, "red-wide-bowl", "beans", Location::FrontCentre, 3)).unwrap();
        for cam in [CameraConfig::default(), CameraConfig { eye: [0.2, -1.0, 0.8], look_at: [0.5, 0.0, 0.0], ..CameraConfig::video() }] {
            let view = View::new(&sim, &cam);
            let axes = cam.screen_axes().unwrap();
            let at = |p: Vec3| match view.footprint(p, p) {
                Footprint::Pixels(u0, v0, u1, v1) => ((u0 + u1) as f32 / 2.0, (v0 + v1) as f32 / 2.0),
                _ => panic!("{p} is off screen"),
            };
            let p = Vec3::from(cam.look_at) + Vec3::new(0.0, 0.0, 0.1);
            let (u, v) = at(p);
            let (ur, vr) = at(p + Vec3::new(axes.right[0], axes.right[1], 0.0) * 0.1);
            let (ua, va) = at(p + Vec3::new(axes.away[0], axes.away[1], 0.0) * 0.1);
            assert!(ur > u + 5.0 && (vr - v).abs() < (ur - u) / 3.0, "right moved ({u}, {v}) to ({ur}, {vr})");
            assert!(va < v - 2.0 && (ua - u).abs() < (v - va) / 2.0, "away moved ({u}, {v}) to ({ua}, {va})");
        }
        let straight_down = CameraConfig { eye: [0.5, 0.0, 1.0], look_at: [0.5, 0.0, 0.0], ..CameraConfig::default() };
        assert_eq!(straight_down.screen_axes(), None);
    }
}
