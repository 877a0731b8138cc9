//! The simulated TOTO robot cell (SPEC §3): a Panda-like arm under joint position control at
//! 30 Hz, granular material of rigid spheres (rapier3d), the scooping and pouring tasks with
//! their variation factors, an RGB-D camera rendered on the CPU, and scripted experts.

pub mod camera;
pub mod cell;
pub mod conditions;
pub mod expert;
pub mod kinematics;
pub mod split;

pub use cell::{Action, CONTROL_HZ, Sim};
pub use conditions::{Conditions, Lighting, Location, MATERIALS, TARGETS};

pub mod self_check {
    //! The cell's self-check between jobs (TriFinger): physics sane, camera frame not
    //! degenerate, arm reaches its home pose.

    use portal_protocol::Task;

    use crate::camera::{CameraConfig, render};
    use crate::kinematics::{self, HOME};
    use crate::{Action, Conditions, Location, Sim};

    #[derive(Debug, Clone, PartialEq)]
    pub struct Check {
        pub name: &'static str,
        pub passed: bool,
        pub detail: String,
    }

    /// Runs the checks on a fresh scene of `task`.
    pub fn run(task: Task, camera: &CameraConfig) -> Vec<Check> {
        let c = Conditions::new(task, "white-square-bowl", "beans", Location::FrontCentre, 0);
        let mut sim = match Sim::new(&c) {
            Ok(s) => s,
            Err(e) => return vec![Check { name: "scene", passed: false, detail: e }],
        };
        let home = Action { joints: HOME, gripper: 1.0 };
        for _ in 0..60 {
            sim.step(&home);
        }
        let err = sim.joints().iter().zip(HOME).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        let flange = kinematics::flange(&sim.joints()).w_axis.truncate();
        let frame = render(&sim, camera);
        vec![
            Check {
                name: "physics",
                passed: sim.physics_sane(),
                detail: format!("{} particles, {} lost", sim.particle_count(), sim.lost_particles()),
            },
            Check {
                name: "camera",
                passed: frame.coverage() > 0.3 && frame.contrast() > 5.0,
                detail: format!("coverage {:.2}, contrast {:.1}", frame.coverage(), frame.contrast()),
            },
            Check {
                name: "home",
                passed: err < 1e-3,
                detail: format!("max joint error {err:.4} rad, flange at ({:.3}, {:.3}, {:.3}) m", flange.x, flange.y, flange.z),
            },
        ]
    }

    #[cfg(test)]
    mod tests {
        #[test]
        fn a_healthy_cell_passes_and_a_blind_camera_fails() {
            let cam = super::CameraConfig::default();
            for task in portal_protocol::Task::ALL {
                let checks = super::run(task, &cam);
                assert!(checks.iter().all(|c| c.passed), "{checks:?}");
            }
            // Pointing the camera at the sky gives a degenerate frame.
            let blind = super::CameraConfig { eye: [0.0, 0.0, 3.0], look_at: [0.0, 0.0, 10.0], ..cam };
            let checks = super::run(portal_protocol::Task::Pouring, &blind);
            assert!(!checks.iter().find(|c| c.name == "camera").unwrap().passed);
        }
    }
}
