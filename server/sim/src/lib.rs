//! The simulated TOTO robot cell (SPEC §3): a Panda-like arm under joint position control at
//! 30 Hz, granular material of rigid spheres (rapier3d), the scooping and pouring tasks with
//! their variation factors, an RGB-D camera rendered on the CPU, and scripted experts.

pub mod arm;
pub mod camera;
pub mod cell;
pub mod conditions;
pub mod expert;
pub mod fingerprint;
pub mod kinematics;
pub mod split;

pub use cell::{Action, CONTROL_HZ, Sim};
pub use conditions::{Conditions, Lighting, Location, MATERIALS, TARGETS};
/// The linear algebra types the kinematics use, for callers that compute poses.
pub use rapier3d::glamx::glam;

pub mod self_check {
    //! The cell's self-check between jobs (TriFinger): the cell as it is, not a fresh one, so
    //! a degraded cell is caught. Camera frames not degenerate, physics state finite and
    //! material conserved, the arm reaching home from where it stands, a control step within
    //! its real-time budget. A scene the last episode blew up is rebuilt and checked again: a
    //! blow-up the commands caused is the controller's, but a cell whose fresh scenes are
    //! broken too is faulty.

    use std::time::Instant;

    use portal_protocol::Task;

    use crate::camera::{CameraConfig, render};
    use crate::kinematics::{self, HOME};
    use crate::{Action, CONTROL_HZ, Conditions, Location, Sim};

    #[derive(Debug, Clone, PartialEq)]
    pub struct Check {
        pub name: &'static str,
        pub passed: bool,
        pub detail: String,
    }

    /// Homing gets this long from wherever the arm stands.
    const HOMING_STEPS: usize = 90;
    /// A control step may take at most this share of the control period (the cell must keep
    /// up with real time with room to spare).
    const STEP_BUDGET: f32 = 0.5;

    /// The scene a check builds when the cell has none (first start) or the last one broke.
    pub fn fresh_scene(task: Task) -> Result<Sim, String> {
        Sim::new(&Conditions::new(task, "white-square-bowl", "beans", Location::FrontCentre, 0))
    }

    /// Runs the checks on a fresh scene of `task`.
    pub fn run(task: Task, camera: &CameraConfig) -> Vec<Check> {
        match fresh_scene(task) {
            Ok(mut sim) => check(&mut sim, camera),
            Err(e) => vec![Check { name: "scene", passed: false, detail: e }],
        }
    }

    /// Checks the cell through `sim`, the scene as the last job left it (it is moved: the arm
    /// goes home).
    pub fn check(sim: &mut Sim, camera: &CameraConfig) -> Vec<Check> {
        let spawned = sim.particle_count();
        let physics = match sim.physics_problem() {
            None => Check { name: "physics", passed: true, detail: format!("{} particles, {} lost", spawned, sim.lost_particles()) },
            Some(why) => Check { name: "physics", passed: false, detail: why },
        };
        let sound = sim.sound_particles();
        let material = Check { name: "material", passed: sound == spawned, detail: format!("{sound} of {spawned} particles whole") };
        let frame = render(sim, camera);
        let camera_check = Check {
            name: "camera",
            passed: frame.coverage() > 0.3 && frame.contrast() > 5.0,
            detail: format!("coverage {:.2}, contrast {:.1}", frame.coverage(), frame.contrast()),
        };
        // An episode a collision stopped leaves the arm where it hit: homing is its recovery.
        let stop = sim.acknowledge_stop();
        let home = Action { joints: HOME, gripper: 1.0 };
        // The median step: a cell that keeps up is not failed for a stall the machine caused
        // (another process taking the core for a moment inflated the mean past the budget).
        let mut steps: Vec<f32> = (0..HOMING_STEPS)
            .map(|_| {
                let started = Instant::now();
                sim.step(&home);
                started.elapsed().as_secs_f32()
            })
            .collect();
        steps.sort_by(f32::total_cmp);
        let step_s = steps[steps.len() / 2];
        let err = sim.joints().iter().zip(HOME).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        let flange = kinematics::flange(&sim.joints()).w_axis.truncate();
        let budget = STEP_BUDGET / CONTROL_HZ;
        vec![
            physics,
            material,
            camera_check,
            Check {
                name: "home",
                passed: err < 1e-3,
                detail: format!(
                    "max joint error {err:.4} rad, flange at ({:.3}, {:.3}, {:.3}) m{}",
                    flange.x,
                    flange.y,
                    flange.z,
                    stop.map(|c| format!(", recovered from a collision stop ({c})")).unwrap_or_default()
                ),
            },
            Check {
                name: "step time",
                passed: step_s <= budget,
                detail: format!("{:.1} ms per control step, median of {HOMING_STEPS} (budget {:.1} ms)", step_s * 1e3, budget * 1e3),
            },
        ]
    }

    /// What a worker runs between jobs: the checks on the cell's current scene; when its
    /// physics or material failed (the last episode blew it up), the scene is rebuilt and the
    /// checks run again on it, and only those count, with the broken scene noted.
    /// `fresh` builds a new scene the way the cell builds them.
    pub fn check_cell(current: Option<&mut Sim>, camera: &CameraConfig, fresh: impl Fn() -> Result<Sim, String>) -> Vec<Check> {
        let Some(sim) = current else {
            return match fresh() {
                Ok(mut sim) => check(&mut sim, camera),
                Err(e) => vec![Check { name: "scene", passed: false, detail: e }],
            };
        };
        let checks = check(sim, camera);
        let scene_broken = checks.iter().any(|c| (c.name == "physics" || c.name == "material") && !c.passed);
        if !scene_broken {
            return checks;
        }
        let why: Vec<String> = checks.iter().filter(|c| !c.passed).map(|c| format!("{}: {}", c.name, c.detail)).collect();
        match fresh() {
            Ok(mut rebuilt) => {
                let mut again = check(&mut rebuilt, camera);
                *sim = rebuilt;
                again.push(Check { name: "last scene", passed: true, detail: format!("rebuilt after {}", why.join("; ")) });
                again
            }
            Err(e) => vec![Check { name: "scene", passed: false, detail: e }],
        }
    }

    #[cfg(test)]
    mod tests {
        use super::*;

        #[test]
        fn a_healthy_cell_passes_and_a_blind_camera_fails() {
            let cam = CameraConfig::default();
            for task in Task::ALL {
                let checks = run(task, &cam);
                assert!(checks.iter().all(|c| c.passed), "{checks:?}");
            }
            // Pointing the camera at the sky gives a degenerate frame.
            let blind = CameraConfig { eye: [0.0, 0.0, 3.0], look_at: [0.0, 0.0, 10.0], ..cam };
            let checks = run(Task::Pouring, &blind);
            assert!(!checks.iter().find(|c| c.name == "camera").unwrap().passed);
        }

        #[test]
        fn the_cell_is_checked_as_it_stands() {
            let cam = CameraConfig::default();
            // The arm is homed from wherever the last episode left it.
            let mut sim = fresh_scene(Task::Scooping).unwrap();
            let away = Action { joints: [0.8, 0.2, -0.4, -1.6, 0.3, 2.0, 0.0], gripper: 0.0 };
            for _ in 0..60 {
                sim.step(&away);
            }
            let checks = check_cell(Some(&mut sim), &cam, || fresh_scene(Task::Scooping));
            assert!(checks.iter().all(|c| c.passed), "{checks:?}");
            // An arm a collision stopped is recovered and homed, and the cell passes.
            let mut sim = fresh_scene(Task::Scooping).unwrap();
            let dive = Action { joints: crate::cell::DIVE, gripper: 1.0 };
            for _ in 0..60 {
                sim.step(&dive);
            }
            assert!(sim.collision().is_some());
            let checks = check_cell(Some(&mut sim), &cam, || fresh_scene(Task::Scooping));
            assert!(checks.iter().all(|c| c.passed), "{checks:?}");
            assert!(checks.iter().any(|c| c.name == "home" && c.detail.contains("recovered from a collision stop")), "{checks:?}");
            // A corrupted state fails the check on the scene itself...
            let mut sim = fresh_scene(Task::Pouring).unwrap();
            sim.inject_nan();
            let checks = check(&mut sim, &cam);
            assert!(!checks.iter().find(|c| c.name == "physics").unwrap().passed, "{checks:?}");
            assert!(!checks.iter().find(|c| c.name == "material").unwrap().passed, "{checks:?}");
            // ...and a cell whose scene a policy blew up passes on a rebuilt scene, saying so.
            let checks = check_cell(Some(&mut sim), &cam, || fresh_scene(Task::Pouring));
            assert!(checks.iter().all(|c| c.passed), "{checks:?}");
            assert!(checks.iter().any(|c| c.name == "last scene" && c.detail.contains("not finite")), "{checks:?}");
            assert!(sim.physics_sane(), "the broken scene was replaced");
            // A cell whose every scene comes out corrupted fails.
            let corrupt = || {
                fresh_scene(Task::Pouring).map(|mut s| {
                    s.inject_nan();
                    s
                })
            };
            let mut sim = corrupt().unwrap();
            let checks = check_cell(Some(&mut sim), &cam, corrupt);
            assert!(!checks.iter().all(|c| c.passed), "{checks:?}");
        }
    }
}
