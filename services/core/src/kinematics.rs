//! Forward kinematics, point Jacobians, whole-body centre of mass and the composite (SRB) inertia,
//! computed from the [`RobotModel`] read from the MJCF. Conventions are MuJoCo's, so the results can
//! be compared with `mj_kinematics`, `mj_jacSite` / `mj_jacBody`, `subtree_com` and `mj_fullM`:
//!
//! - qpos = [p_base (3), q_base (w, x, y, z), joint angles]; qvel = [v_base world (3), ω_base in the
//!   base frame (3), joint rates].
//! - A Jacobian maps qvel to the world-frame linear (`jacp`) or angular (`jacr`) velocity of a point.

use nalgebra::{DMatrix, Matrix3, Rotation3, Unit, UnitQuaternion, Vector3};

use crate::model::RobotModel;

/// World poses of every body for one configuration.
#[derive(Debug, Clone)]
pub struct Kinematics {
    /// Body origin in the world frame, m (index = body index).
    pub body_pos_world_m: Vec<Vector3<f64>>,
    /// Body orientation (body -> world).
    pub body_rot_world: Vec<Matrix3<f64>>,
    /// Body centre of mass in the world frame, m.
    pub body_com_world_m: Vec<Vector3<f64>>,
}

/// A 3 x nv Jacobian pair.
#[derive(Debug, Clone)]
pub struct PointJacobian {
    /// d(point velocity, world) / d qvel.
    pub jacp: DMatrix<f64>,
    /// d(body angular velocity, world) / d qvel.
    pub jacr: DMatrix<f64>,
}

impl Kinematics {
    /// Forward kinematics of `qpos` (length `model.nq()`; the base quaternion is normalised, as
    /// MuJoCo does).
    pub fn new(model: &RobotModel, qpos: &[f64]) -> Self {
        assert_eq!(qpos.len(), model.nq(), "qpos length");
        let n = model.bodies.len();
        let mut pos = Vec::with_capacity(n);
        let mut rot: Vec<Matrix3<f64>> = Vec::with_capacity(n);
        for (i, body) in model.bodies.iter().enumerate() {
            let (p, r) = match body.parent {
                None => {
                    let q =
                        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(qpos[3], qpos[4], qpos[5], qpos[6]));
                    (Vector3::new(qpos[0], qpos[1], qpos[2]), *q.to_rotation_matrix().matrix())
                }
                Some(parent) => {
                    debug_assert!(parent < i, "bodies are stored parent first");
                    let p = pos[parent] + rot[parent] * body.pos_in_parent_m;
                    let mut r = rot[parent];
                    if let Some(j) = body.joint {
                        let joint = &model.joints[j];
                        let axis = Unit::new_unchecked(joint.axis);
                        r *= Rotation3::from_axis_angle(&axis, qpos[joint.qpos_index]).matrix();
                    }
                    (p, r)
                }
            };
            pos.push(p);
            rot.push(r);
        }
        let com = model.bodies.iter().enumerate().map(|(i, b)| pos[i] + rot[i] * b.com_in_body_m).collect();
        Kinematics { body_pos_world_m: pos, body_rot_world: rot, body_com_world_m: com }
    }

    /// World position of a site, m.
    pub fn site_pos_world_m(&self, model: &RobotModel, site: usize) -> Vector3<f64> {
        let s = &model.sites[site];
        self.body_pos_world_m[s.body] + self.body_rot_world[s.body] * s.pos_in_body_m
    }

    /// The lowest point of a contact sphere in the world frame (where it touches flat ground), m.
    pub fn sphere_bottom_world_m(&self, model: &RobotModel, sphere: usize) -> Vector3<f64> {
        let s = &model.contact_spheres[sphere];
        self.body_pos_world_m[s.body] + self.body_rot_world[s.body] * s.center_in_body_m - Vector3::z() * s.radius_m
    }

    /// Whole-body centre of mass in the world frame, m (MuJoCo's `subtree_com` of the root).
    pub fn com_world_m(&self, model: &RobotModel) -> Vector3<f64> {
        let mut acc = Vector3::zeros();
        for (i, b) in model.bodies.iter().enumerate() {
            acc += b.mass_kg * self.body_com_world_m[i];
        }
        acc / model.total_mass_kg()
    }

    /// Composite rotational inertia of the whole robot about its centre of mass, world frame, kg m^2:
    /// I_G = Σ_i R_i I_i R_iᵀ + m_i (|r_i|² 1 − r_i r_iᵀ), r_i = c_i − p_G. This is the SRB model's I_G.
    pub fn composite_inertia_world_kg_m2(&self, model: &RobotModel) -> Matrix3<f64> {
        let com = self.com_world_m(model);
        let mut inertia = Matrix3::zeros();
        for (i, b) in model.bodies.iter().enumerate() {
            let r = self.body_com_world_m[i] - com;
            let rot = self.body_rot_world[i];
            inertia += rot * b.inertia_body_kg_m2 * rot.transpose()
                + b.mass_kg * (Matrix3::identity() * r.norm_squared() - r * r.transpose());
        }
        inertia
    }

    /// Jacobian of a point fixed to `body`, given in world coordinates, with respect to qvel.
    pub fn point_jacobian(&self, model: &RobotModel, body: usize, point_world_m: &Vector3<f64>) -> PointJacobian {
        let nv = model.nv();
        let mut jacp = DMatrix::zeros(3, nv);
        let mut jacr = DMatrix::zeros(3, nv);
        // Free joint: world-frame translation, body-frame rotation axes.
        for k in 0..3 {
            jacp[(k, k)] = 1.0;
            let axis = self.body_rot_world[0].column(k).into_owned();
            let lin = axis.cross(&(point_world_m - self.body_pos_world_m[0]));
            jacp.fixed_view_mut::<3, 1>(0, 3 + k).copy_from(&lin);
            jacr.fixed_view_mut::<3, 1>(0, 3 + k).copy_from(&axis);
        }
        let mut b = Some(body);
        while let Some(i) = b {
            if let Some(j) = model.bodies[i].joint {
                let joint = &model.joints[j];
                let axis = self.body_rot_world[i] * joint.axis;
                let lin = axis.cross(&(point_world_m - self.body_pos_world_m[i]));
                jacp.fixed_view_mut::<3, 1>(0, joint.dof_index).copy_from(&lin);
                jacr.fixed_view_mut::<3, 1>(0, joint.dof_index).copy_from(&axis);
            }
            b = model.bodies[i].parent;
        }
        PointJacobian { jacp, jacr }
    }

    /// Jacobian of a site (MuJoCo's `mj_jacSite`).
    pub fn site_jacobian(&self, model: &RobotModel, site: usize) -> PointJacobian {
        let p = self.site_pos_world_m(model, site);
        self.point_jacobian(model, model.sites[site].body, &p)
    }

    /// Jacobian of a body's origin (MuJoCo's `mj_jacBody`).
    pub fn body_jacobian(&self, model: &RobotModel, body: usize) -> PointJacobian {
        let p = self.body_pos_world_m[body];
        self.point_jacobian(model, body, &p)
    }

    /// Jacobian of the whole-body centre of mass, 3 x nv (MuJoCo's `mj_jacSubtreeCom` of the root).
    pub fn com_jacobian(&self, model: &RobotModel) -> DMatrix<f64> {
        let mut jac = DMatrix::zeros(3, model.nv());
        for (i, b) in model.bodies.iter().enumerate() {
            jac += self.point_jacobian(model, i, &self.body_com_world_m[i]).jacp * b.mass_kg;
        }
        jac / model.total_mass_kg()
    }
}

/// The nominal stance (MJCF keyframe `nominal`) with the base at the world origin: where the soles
/// are and how high the CoM stands above them, the heights every stepping and balance law starts
/// from.
#[derive(Debug, Clone, Copy)]
pub struct NominalStance {
    /// Height of the lower sole site (left_foot, right_foot) relative to the base, m (negative).
    pub sole_z_m: f64,
    /// Whole-body CoM above that sole, m (0.697 for the shipped model).
    pub com_above_soles_m: f64,
}

impl NominalStance {
    pub fn of(model: &RobotModel) -> Result<Self, crate::model::ModelError> {
        let mut q0 = model.keyframe("nominal")?.qpos.clone();
        q0[0..3].fill(0.0);
        let kin = Kinematics::new(model, &q0);
        let mut sole_z_m = f64::INFINITY;
        for site in ["left_foot", "right_foot"] {
            sole_z_m = sole_z_m.min(kin.site_pos_world_m(model, model.site_index(site)?).z);
        }
        Ok(NominalStance { sole_z_m, com_above_soles_m: kin.com_world_m(model).z - sole_z_m })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn shipped() -> RobotModel {
        RobotModel::from_file(concat!(env!("CARGO_MANIFEST_DIR"), "/../../sim/models/brace_humanoid.xml")).unwrap()
    }

    fn random_qpos(model: &RobotModel, rng: &mut impl Rng) -> Vec<f64> {
        let mut q = vec![0.0; model.nq()];
        for v in q.iter_mut().take(3) {
            *v = rng.random_range(-1.0..1.0);
        }
        let quat = UnitQuaternion::from_euler_angles(
            rng.random_range(-0.5..0.5),
            rng.random_range(-0.5..0.5),
            rng.random_range(-3.0..3.0),
        );
        q[3..7].copy_from_slice(&[quat.w, quat.i, quat.j, quat.k]);
        for j in &model.joints {
            q[j.qpos_index] = rng.random_range(j.range_rad[0]..j.range_rad[1]);
        }
        q
    }

    /// Jacobians must agree with finite differences of forward kinematics (independent of MuJoCo;
    /// the comparison with MuJoCo itself is sim/tests/test_kinematics_vs_mujoco.py).
    #[test]
    fn jacobians_match_finite_differences() {
        let model = shipped();
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        let site = model.site_index("left_hand").unwrap();
        for _ in 0..10 {
            let q = random_qpos(&model, &mut rng);
            let kin = Kinematics::new(&model, &q);
            let jac = kin.site_jacobian(&model, site);
            let jcom = kin.com_jacobian(&model);
            let h = 1e-6;
            for dof in 6..model.nv() {
                let mut qh = q.clone();
                qh[dof + 1] += h;
                let kh = Kinematics::new(&model, &qh);
                let fd = (kh.site_pos_world_m(&model, site) - kin.site_pos_world_m(&model, site)) / h;
                assert!((fd - jac.jacp.column(dof)).norm() < 1e-5, "dof {dof}");
                let fdc = (kh.com_world_m(&model) - kin.com_world_m(&model)) / h;
                assert!((fdc - jcom.column(dof)).norm() < 1e-5, "com dof {dof}");
            }
        }
    }

    #[test]
    fn nominal_stance_com_height_and_inertia_are_sane() {
        let model = shipped();
        let q = model.keyframe("nominal").unwrap().qpos.clone();
        let kin = Kinematics::new(&model, &q);
        let foot = kin.site_pos_world_m(&model, model.site_index("left_foot").unwrap());
        let com = kin.com_world_m(&model);
        assert!(((com.z - foot.z) - 0.70).abs() < 0.02, "CoM above sole {}", com.z - foot.z);
        let inertia = kin.composite_inertia_world_kg_m2(&model);
        assert!((inertia - inertia.transpose()).norm() < 1e-12);
        assert!(inertia.symmetric_eigenvalues().iter().all(|&e| e > 0.0));
    }
}
