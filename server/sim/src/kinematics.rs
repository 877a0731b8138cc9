//! Franka Panda kinematics: modified Denavit–Hartenberg parameters and joint limits from
//! Franka's published robot description, forward kinematics, and a damped-least-squares
//! inverse kinematics used by the scripted experts and for end-effector teleoperation.

use rapier3d::glamx::glam::{Mat4, Quat, Vec3};

pub const DOF: usize = 7;

/// (a, d, alpha) per joint, Craig's convention: T_i = RotX(alpha) · TransX(a) · RotZ(q_i) · TransZ(d).
pub(crate) const DH: [(f32, f32, f32); DOF] = [
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -std::f32::consts::FRAC_PI_2),
    (0.0, 0.316, std::f32::consts::FRAC_PI_2),
    (0.0825, 0.0, std::f32::consts::FRAC_PI_2),
    (-0.0825, 0.384, -std::f32::consts::FRAC_PI_2),
    (0.0, 0.0, std::f32::consts::FRAC_PI_2),
    (0.088, 0.0, std::f32::consts::FRAC_PI_2),
];
/// Flange offset along the last joint's z axis.
const FLANGE_D: f32 = 0.107;

/// Joint position limits (rad).
pub const LOWER: [f32; DOF] = [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973];
pub const UPPER: [f32; DOF] = [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973];
/// Joint velocity limits (rad/s).
pub const MAX_VELOCITY: [f32; DOF] = [2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61];
/// The "ready" pose: tool pointing down in front of the robot.
pub const HOME: [f32; DOF] = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785];

pub type Joints = [f32; DOF];

fn dh(a: f32, d: f32, alpha: f32, q: f32) -> Mat4 {
    Mat4::from_rotation_x(alpha)
        * Mat4::from_translation(Vec3::new(a, 0.0, 0.0))
        * Mat4::from_rotation_z(q)
        * Mat4::from_translation(Vec3::new(0.0, 0.0, d))
}

/// Frames of joints 1..7 and the flange, in the robot base frame.
pub fn frames(q: &Joints) -> [Mat4; DOF + 1] {
    let mut out = [Mat4::IDENTITY; DOF + 1];
    let mut t = Mat4::IDENTITY;
    for i in 0..DOF {
        let (a, d, alpha) = DH[i];
        t *= dh(a, d, alpha, q[i]);
        out[i] = t;
    }
    out[DOF] = t * Mat4::from_translation(Vec3::new(0.0, 0.0, FLANGE_D));
    out
}

pub fn flange(q: &Joints) -> Mat4 {
    frames(q)[DOF]
}

pub fn clamp_to_limits(q: &mut Joints) {
    for i in 0..DOF {
        q[i] = q[i].clamp(LOWER[i], UPPER[i]);
    }
}

/// Orientation error as a rotation vector taking `from` to `to`.
fn rotation_error(from: Quat, to: Quat) -> Vec3 {
    let mut d = to * from.inverse();
    if d.w < 0.0 {
        d = -d;
    }
    let (axis, angle) = d.to_axis_angle();
    axis * angle
}

/// Damped-least-squares IK from `start` towards the pose `target` of the frame
/// `flange · tool`. Returns the joints reached and the remaining position error (m).
pub fn solve_ik(start: &Joints, target: Mat4, tool: Mat4, iterations: usize) -> (Joints, f32) {
    let (_, target_rot, target_pos) = target.to_scale_rotation_translation();
    let mut q = *start;
    let pose = |q: &Joints| {
        let (_, r, p) = (flange(q) * tool).to_scale_rotation_translation();
        (p, r)
    };
    let damping = 0.05f32;
    let mut err_pos = f32::MAX;
    for _ in 0..iterations {
        let (p, r) = pose(&q);
        let e_p = target_pos - p;
        let e_r = rotation_error(r, target_rot);
        err_pos = e_p.length();
        if err_pos < 1e-4 && e_r.length() < 1e-3 {
            break;
        }
        let e = [e_p.x, e_p.y, e_p.z, e_r.x * 0.5, e_r.y * 0.5, e_r.z * 0.5];
        // Numerical Jacobian (6 × 7).
        let mut jac = [[0.0f32; DOF]; 6];
        let h = 1e-4f32;
        for j in 0..DOF {
            let mut qh = q;
            qh[j] += h;
            let (ph, rh) = pose(&qh);
            let dp = (ph - p) / h;
            let dr = rotation_error(r, rh) / h;
            let col = [dp.x, dp.y, dp.z, dr.x * 0.5, dr.y * 0.5, dr.z * 0.5];
            for (row, v) in col.iter().enumerate() {
                jac[row][j] = *v;
            }
        }
        // dq = Jᵀ (J Jᵀ + λ² I)⁻¹ e
        let mut jjt = [[0.0f32; 6]; 6];
        for a in 0..6 {
            for b in 0..6 {
                jjt[a][b] = (0..DOF).map(|k| jac[a][k] * jac[b][k]).sum::<f32>() + if a == b { damping * damping } else { 0.0 };
            }
        }
        let Some(y) = solve6(jjt, e) else { break };
        for j in 0..DOF {
            let dq: f32 = (0..6).map(|a| jac[a][j] * y[a]).sum();
            q[j] += dq.clamp(-0.2, 0.2);
        }
        clamp_to_limits(&mut q);
    }
    (q, err_pos)
}

/// Gaussian elimination with partial pivoting for a 6 × 6 system.
fn solve6(mut m: [[f32; 6]; 6], mut b: [f32; 6]) -> Option<[f32; 6]> {
    for col in 0..6 {
        let pivot = (col..6).max_by(|&i, &j| m[i][col].abs().total_cmp(&m[j][col].abs()))?;
        if m[pivot][col].abs() < 1e-9 {
            return None;
        }
        m.swap(col, pivot);
        b.swap(col, pivot);
        for row in col + 1..6 {
            let f = m[row][col] / m[col][col];
            let pivot_row = m[col];
            for (x, p) in m[row][col..].iter_mut().zip(&pivot_row[col..]) {
                *x -= f * p;
            }
            b[row] -= f * b[col];
        }
    }
    let mut x = [0.0f32; 6];
    for row in (0..6).rev() {
        let s: f32 = (row + 1..6).map(|k| m[row][k] * x[k]).sum();
        x[row] = (b[row] - s) / m[row][row];
    }
    Some(x)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn home_pose_points_the_flange_down_in_front() {
        let f = flange(&HOME);
        let (_, rot, pos) = f.to_scale_rotation_translation();
        // Franka's ready pose: flange about 0.3 m in front at about 0.59 m height.
        assert!((pos.x - 0.307).abs() < 0.01 && pos.y.abs() < 0.01 && (pos.z - 0.59).abs() < 0.01, "{pos}");
        let z = rot * Vec3::Z;
        assert!(z.z < -0.99, "tool axis points down: {z}");
    }

    #[test]
    fn ik_reaches_poses_in_the_workspace() {
        let tool = Mat4::from_translation(Vec3::new(0.0, 0.0, 0.1));
        let down = Quat::from_rotation_x(std::f32::consts::PI);
        for target in [Vec3::new(0.5, 0.0, 0.2), Vec3::new(0.45, -0.25, 0.15), Vec3::new(0.62, 0.3, 0.25)] {
            let (q, err) = solve_ik(&HOME, Mat4::from_rotation_translation(down, target), tool, 200);
            assert!(err < 2e-3, "{target}: error {err}");
            for i in 0..DOF {
                assert!(q[i] >= LOWER[i] && q[i] <= UPPER[i]);
            }
        }
    }
}
