//! Leg inverse kinematics by damped least squares on the MJCF kinematics.
//!
//! Task (5 equations for the 5 leg joints): the foot site's position and the direction of the foot's
//! x axis (its pitch and yaw; a line foot has no roll to control). Each iteration solves
//! Δq = (JᵀJ + μ² 1)⁻¹ Jᵀ e with e = [p* − p; a × a*] and J the site Jacobian's leg columns.

use brace_core::{Kinematics, RobotModel};
use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

/// Joint indices (into `model.joints`) of one leg, hip yaw first, and its foot site.
#[derive(Debug, Clone)]
pub struct Leg {
    pub joints: Vec<usize>,
    pub site: usize,
}

/// The joints (indices into `model.joints`, root first) that move `site`; there must be `expected`.
fn chain_joints(model: &RobotModel, site: usize, expected: usize, what: &str) -> anyhow::Result<Vec<usize>> {
    let body = model.sites[site].body;
    let joints: Vec<usize> =
        (0..model.joints.len()).filter(|&j| model.is_ancestor_or_self(model.joints[j].body, body)).collect();
    if joints.len() != expected {
        anyhow::bail!("{what} has {} joints, the IK expects {expected}", joints.len());
    }
    Ok(joints)
}

impl Leg {
    pub fn new(model: &RobotModel, site_name: &str) -> anyhow::Result<Self> {
        let site = model.site_index(site_name)?;
        Ok(Leg { joints: chain_joints(model, site, 5, &format!("leg of {site_name}"))?, site })
    }
}

/// The foot task's Jacobian over the leg's joints: the site's velocity (rows 0-2) and the angular
/// velocity that turns the foot's x axis `a` (rows 3-5). Roll about a is free (a line foot): only
/// the angular velocity perpendicular to a turns it, so the rotational rows are projected onto
/// that plane (`perpendicular`, 1 − a aᵀ).
fn foot_task_jacobian(
    model: &RobotModel,
    kin: &Kinematics,
    leg: &Leg,
    perpendicular: &Matrix3<f64>,
) -> SMatrix<f64, 6, 5> {
    let jac = kin.site_jacobian(model, leg.site);
    let mut j = SMatrix::<f64, 6, 5>::zeros();
    for (c, &ji) in leg.joints.iter().enumerate() {
        let dof = model.joints[ji].dof_index;
        let w = perpendicular * Vector3::new(jac.jacr[(0, dof)], jac.jacr[(1, dof)], jac.jacr[(2, dof)]);
        for r in 0..3 {
            j[(r, c)] = jac.jacp[(r, dof)];
            j[(3 + r, c)] = w[r];
        }
    }
    j
}

/// Solves the leg's joints in `qpos` (whose base pose is the one the target refers to) so that the
/// foot site reaches `target_world_m` with its x axis along `x_axis_world`. Returns the remaining
/// position error, m.
pub fn solve_leg(
    model: &RobotModel,
    qpos: &mut [f64],
    leg: &Leg,
    target_world_m: &Vector3<f64>,
    x_axis_world: &Vector3<f64>,
    iterations: usize,
) -> f64 {
    const DAMPING: f64 = 1e-3;
    let mut error = f64::INFINITY;
    let axis_des = x_axis_world.normalize();
    for _ in 0..iterations {
        let kin = Kinematics::new(model, qpos);
        let site = &model.sites[leg.site];
        let p = kin.site_pos_world_m(model, leg.site);
        let a = kin.body_rot_world[site.body].column(0).into_owned();
        let e_p = target_world_m - p;
        error = e_p.norm();
        let e_r = a.cross(&axis_des);
        let j = foot_task_jacobian(model, &kin, leg, &(Matrix3::identity() - a * a.transpose()));
        let e = SVector::<f64, 6>::new(e_p.x, e_p.y, e_p.z, e_r.x, e_r.y, e_r.z);
        if !damped_step(model, qpos, &leg.joints, &j, &e, DAMPING) {
            break;
        }
        if error < 1e-6 && e_r.norm() < 1e-6 {
            return error;
        }
    }
    let kin = Kinematics::new(model, qpos);
    (target_world_m - kin.site_pos_world_m(model, leg.site)).norm().min(error)
}

/// The leg's joint velocities, rad/s, that keep its foot site still on the ground (and its x axis
/// fixed; roll about it is free) while the base, at the configuration `qpos`, moves at
/// `base_velocity_world_m_s` and turns at `base_angular_velocity_world_rad_s`: the stance leg's
/// velocity targets, so that its joint damping does not resist the body riding over the foot.
pub fn stance_joint_velocities(
    model: &RobotModel,
    qpos: &[f64],
    leg: &Leg,
    base_velocity_world_m_s: &Vector3<f64>,
    base_angular_velocity_world_rad_s: &Vector3<f64>,
) -> SVector<f64, 5> {
    leg_joint_velocities(
        model,
        qpos,
        leg,
        base_velocity_world_m_s,
        base_angular_velocity_world_rad_s,
        &Vector3::zeros(),
        0.0,
    )
}

/// The leg's joint velocities, rad/s, that move its foot site at `foot_velocity_world_m_s` and turn
/// its x axis about the world's vertical at `foot_yaw_rate_rad_s` while the base, at `qpos`, moves at
/// `base_velocity_world_m_s` and turns at `base_angular_velocity_world_rad_s` (damped least squares:
/// a stretched leg gets what it can).
pub fn leg_joint_velocities(
    model: &RobotModel,
    qpos: &[f64],
    leg: &Leg,
    base_velocity_world_m_s: &Vector3<f64>,
    base_angular_velocity_world_rad_s: &Vector3<f64>,
    foot_velocity_world_m_s: &Vector3<f64>,
    foot_yaw_rate_rad_s: f64,
) -> SVector<f64, 5> {
    const DAMPING: f64 = 1e-3;
    let kin = Kinematics::new(model, qpos);
    let site = &model.sites[leg.site];
    let p = kin.site_pos_world_m(model, leg.site);
    let a = kin.body_rot_world[site.body].column(0).into_owned();
    let base = Vector3::new(qpos[0], qpos[1], qpos[2]);
    let perpendicular = Matrix3::identity() - a * a.transpose();
    let j = foot_task_jacobian(model, &kin, leg, &perpendicular);
    // The base's motion carries the foot at v + ω × (p − base) and turns its axis at ω; the leg's
    // joints make up the difference to the foot's own velocity and turn (about its axis the foot is
    // free: only the turn across it counts).
    let carried = base_velocity_world_m_s + base_angular_velocity_world_rad_s.cross(&(p - base));
    let relative = foot_velocity_world_m_s - carried;
    let turn = perpendicular * (Vector3::z() * foot_yaw_rate_rad_s - base_angular_velocity_world_rad_s);
    let e = SVector::<f64, 6>::new(relative.x, relative.y, relative.z, turn.x, turn.y, turn.z);
    let jtj = j.transpose() * j + SMatrix::<f64, 5, 5>::identity() * (DAMPING * DAMPING);
    jtj.cholesky().map(|c| c.solve(&(j.transpose() * e))).unwrap_or_else(SVector::zeros)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shipped_model() -> RobotModel {
        RobotModel::from_file(brace_core::repo_root().join(brace_core::model::DEFAULT_MODEL_PATH)).unwrap()
    }

    #[test]
    fn reaches_a_reachable_target_from_the_nominal_pose() {
        let model = shipped_model();
        let leg = Leg::new(&model, "left_foot").unwrap();
        let mut q = model.keyframe("nominal").unwrap().qpos.clone();
        let kin = Kinematics::new(&model, &q);
        let start = kin.site_pos_world_m(&model, leg.site);
        let target = start + Vector3::new(0.12, 0.04, 0.06);
        let err = solve_leg(&model, &mut q, &leg, &target, &Vector3::x(), 20);
        assert!(err < 1e-5, "residual {err}");
        let kin = Kinematics::new(&model, &q);
        let a = kin.body_rot_world[model.sites[leg.site].body].column(0).into_owned();
        assert!((a - Vector3::x()).norm() < 1e-4, "foot stays flat and straight: {a:?}");
    }

    /// The foot's velocity (world), its x axis' rate (world) and that axis, when the base at `q0`
    /// moves at `v` and turns at `w` about z while the leg's joints move at `qd`, by a small finite
    /// step.
    fn foot_motion(
        model: &RobotModel,
        leg: &Leg,
        q0: &[f64],
        v: &Vector3<f64>,
        w: &Vector3<f64>,
        qd: &SVector<f64, 5>,
    ) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
        let foot = |q: &[f64]| {
            let kin = Kinematics::new(model, q);
            let site = &model.sites[leg.site];
            (kin.site_pos_world_m(model, leg.site), kin.body_rot_world[site.body].column(0).into_owned())
        };
        // One small step of the base (translation, yaw) and of the joints at qd.
        let dt = 1e-5;
        let mut q1 = q0.to_vec();
        for i in 0..3 {
            q1[i] += v[i] * dt;
        }
        let turn = nalgebra::UnitQuaternion::from_axis_angle(&Vector3::z_axis(), w.z * dt);
        let base = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q0[3], q0[4], q0[5], q0[6]));
        let turned = turn * base;
        q1[3..7].copy_from_slice(&[turned.w, turned.i, turned.j, turned.k]);
        for (c, &ji) in leg.joints.iter().enumerate() {
            q1[model.joints[ji].qpos_index] += qd[c] * dt;
        }
        let ((p0, a0), (p1, a1)) = (foot(q0), foot(&q1));
        ((p1 - p0) / dt, (a1 - a0) / dt, a0)
    }

    #[test]
    fn stance_joint_velocities_keep_the_foot_still_under_a_moving_turning_base() {
        let model = shipped_model();
        let leg = Leg::new(&model, "right_foot").unwrap();
        let q0 = model.keyframe("nominal").unwrap().qpos.clone();
        let (v, w) = (Vector3::new(0.4, -0.15, 0.0), Vector3::new(0.0, 0.0, 0.3));
        let qd = stance_joint_velocities(&model, &q0, &leg, &v, &w);
        let (foot_v, axis_rate, _) = foot_motion(&model, &leg, &q0, &v, &w, &qd);
        assert!(foot_v.norm() < 1e-3, "the foot moves at {foot_v:?} m/s (the base at {})", v.norm());
        assert!(axis_rate.norm() < 1e-3, "the foot's axis turns at {axis_rate:?}");
        // Without the joints' motion the base would carry the foot along.
        assert!(qd.norm() > 0.3, "{qd:?}");
    }

    #[test]
    fn leg_joint_velocities_move_a_lifted_foot_at_its_velocity_under_a_moving_base() {
        let model = shipped_model();
        let leg = Leg::new(&model, "left_foot").unwrap();
        let mut q0 = model.keyframe("nominal").unwrap().qpos.clone();
        // A swing leg: foot lifted and ahead, so no joint is near its singular straight pose.
        let kin = Kinematics::new(&model, &q0);
        let target = kin.site_pos_world_m(&model, leg.site) + Vector3::new(0.08, 0.0, 0.05);
        solve_leg(&model, &mut q0, &leg, &target, &Vector3::x(), 20);
        let (v, w) = (Vector3::new(0.5, 0.1, 0.02), Vector3::new(0.0, 0.0, -0.2));
        let foot_v_wanted = Vector3::new(1.2, -0.1, -0.3);
        for yaw_rate in [0.0, 0.5] {
            let qd = leg_joint_velocities(&model, &q0, &leg, &v, &w, &foot_v_wanted, yaw_rate);
            let (foot_v, axis_rate, axis) = foot_motion(&model, &leg, &q0, &v, &w, &qd);
            assert!((foot_v - foot_v_wanted).norm() < 2e-3, "the foot moves at {foot_v:?}, not {foot_v_wanted:?}");
            // A foot turning about the vertical at r moves its axis a at r z × a.
            let wanted = Vector3::z().cross(&axis) * yaw_rate;
            assert!((axis_rate - wanted).norm() < 2e-3, "its axis turns at {axis_rate:?}, not {wanted:?}");
        }
    }
}

/// Joint indices of one arm (shoulder pitch first) and its hand and shoulder sites.
#[derive(Debug, Clone)]
pub struct Arm {
    pub joints: Vec<usize>,
    pub hand_site: usize,
    pub shoulder_site: usize,
}

impl Arm {
    pub fn new(model: &RobotModel, hand: &str, shoulder: &str) -> anyhow::Result<Self> {
        let hand_site = model.site_index(hand)?;
        let shoulder_site = model.site_index(shoulder)?;
        Ok(Arm { joints: chain_joints(model, hand_site, 4, &format!("arm of {hand}"))?, hand_site, shoulder_site })
    }
}

/// Moves the arm's joints in `qpos` so that the hand site approaches `target_world_m` (position only,
/// damped least squares on the 4 arm joints; the redundancy is damped away). Returns the error, m.
pub fn solve_arm(
    model: &RobotModel,
    qpos: &mut [f64],
    arm: &Arm,
    target_world_m: &Vector3<f64>,
    iterations: usize,
) -> f64 {
    const DAMPING: f64 = 1e-2;
    let mut error = f64::INFINITY;
    for _ in 0..iterations {
        let kin = Kinematics::new(model, qpos);
        let e = target_world_m - kin.site_pos_world_m(model, arm.hand_site);
        error = e.norm();
        let jac = kin.site_jacobian(model, arm.hand_site);
        let mut j = SMatrix::<f64, 3, 4>::zeros();
        for (c, &ji) in arm.joints.iter().enumerate() {
            let dof = model.joints[ji].dof_index;
            for r in 0..3 {
                j[(r, c)] = jac.jacp[(r, dof)];
            }
        }
        if !damped_step(model, qpos, &arm.joints, &j, &e, DAMPING) {
            break;
        }
    }
    error
}

/// One damped least-squares step dq = (Jᵀ J + λ² I)⁻¹ Jᵀ e on `joints` (J's columns), each joint
/// clamped to its range. False when the system cannot be solved.
fn damped_step<const R: usize, const C: usize>(
    model: &RobotModel,
    qpos: &mut [f64],
    joints: &[usize],
    j: &SMatrix<f64, R, C>,
    e: &SVector<f64, R>,
    damping: f64,
) -> bool {
    let jtj = j.transpose() * j + SMatrix::<f64, C, C>::identity() * (damping * damping);
    let Some(dq) = jtj.cholesky().map(|c| c.solve(&(j.transpose() * e))) else { return false };
    for (c, &ji) in joints.iter().enumerate() {
        let joint = &model.joints[ji];
        let q = &mut qpos[joint.qpos_index];
        *q = (*q + dq[c]).clamp(joint.range_rad[0], joint.range_rad[1]);
    }
    true
}
