//! The single-rigid-body model of the paper (eqs. 9-16) and its exact zero-order-hold discretisation.
//!
//! State x = [θ (3), p_c (3), ω (3), ṗ_c (3)], world frame (θ: roll, pitch, yaw; ω: world angular
//! velocity). The paper appends −g as a 13th, constant state (eq. 14); here gravity is the affine term
//! of the same exact discretisation, x⁺ = A_d x + B_d u + c_d with c_d = Γ g (the 13-state ZOH gives the
//! same matrices), which keeps the QP one state smaller. Linearised at the current yaw (θ̇ = R_z⁻¹ ω,
//! small roll and pitch) and with the lever arms taken from the contact positions and the reference CoM
//! path; the gyroscopic term is dropped (eq. 6, small ω).
//!
//! Inputs are contact wrenches on the robot in the world frame; [`Contact`] says how a contact's
//! inputs map to a force and a moment (the selection matrices of eq. 8, generalised to a turned foot
//! and a wall in any orientation).

use nalgebra::{DMatrix, Matrix3, SMatrix, Vector3};

pub const NX: usize = 12;
pub type StateVec = SMatrix<f64, NX, 1>;
pub type StateMat = SMatrix<f64, NX, NX>;

/// Where the inputs of one contact act and how they map to a world wrench (force f, moment m):
/// [f; m] = W u_contact, a 6 × n matrix.
#[derive(Debug, Clone, PartialEq)]
pub struct Contact {
    /// Contact point, world frame, m.
    pub point_world_m: Vector3<f64>,
    /// 6 × n map from the contact's inputs to the world wrench.
    pub wrench_map: DMatrix<f64>,
}

impl Contact {
    /// A line foot (eq. 8, T_f = I, L_f = diag(0, 1, 1) in the foot frame): inputs [F_x, F_y, F_z]
    /// (world) and [M_y', M_z'] about the foot's own y axis (toe/heel pitch) and the vertical. No moment
    /// about the foot's long axis: a line foot cannot push one.
    pub fn line_foot(point_world_m: Vector3<f64>, foot_yaw_rad: f64) -> Self {
        let mut w = DMatrix::zeros(6, FOOT_INPUTS);
        for i in 0..3 {
            w[(i, i)] = 1.0;
        }
        let (s, c) = foot_yaw_rad.sin_cos();
        // The foot's y axis in the world.
        w[(3, 3)] = -s;
        w[(4, 3)] = c;
        w[(5, 4)] = 1.0;
        Contact { point_world_m, wrench_map: w }
    }

    /// A hand on a wall (eq. 8 generalised): inputs [F_n, F_t, M_x]: force along the wall's normal
    /// `normal_world` (unit, pointing from the wall to the robot), along the wall's horizontal
    /// tangent, and a moment about the world x axis (the paper's L_h). For an upright wall along the
    /// walking direction this is the paper's (F_hy, F_hx, M_hx); a turned or leaned wall turns it.
    pub fn hand_on_wall(point_world_m: Vector3<f64>, normal_world: Vector3<f64>) -> Self {
        let n = normal_world.normalize();
        let t = wall_tangent(&n);
        let mut w = DMatrix::zeros(6, HAND_INPUTS);
        for i in 0..3 {
            w[(i, 0)] = n[i];
            w[(i, 1)] = t[i];
        }
        w[(3, 2)] = 1.0;
        Contact { point_world_m, wrench_map: w }
    }
}

/// Inputs of a foot: F_x, F_y, F_z, M_y' (foot pitch), M_z.
pub const FOOT_INPUTS: usize = 5;
/// Inputs of a hand: F_n, F_t, M_x.
pub const HAND_INPUTS: usize = 3;

/// The horizontal tangent of a wall with unit normal `n` (along the wall, in the ground plane).
pub fn wall_tangent(n: &Vector3<f64>) -> Vector3<f64> {
    let t = Vector3::z().cross(n);
    if t.norm() < 1e-9 { Vector3::x() } else { t.normalize() }
}

/// Mass and inertia of the single rigid body.
#[derive(Debug, Clone, Copy)]
pub struct Body {
    pub mass_kg: f64,
    /// Composite rotational inertia about the CoM, world frame, kg m².
    pub inertia_world_kg_m2: Matrix3<f64>,
}

/// The continuous state matrix A_c (eq. 12) at yaw ψ.
pub fn state_matrix(yaw_rad: f64) -> StateMat {
    let (s, c) = yaw_rad.sin_cos();
    let rz_inv = Matrix3::new(c, s, 0.0, -s, c, 0.0, 0.0, 0.0, 1.0);
    let mut a = StateMat::zeros();
    a.fixed_view_mut::<3, 3>(0, 6).copy_from(&rz_inv);
    a.fixed_view_mut::<3, 3>(3, 9).copy_from(&Matrix3::identity());
    a
}

/// The continuous input matrix B_c (eq. 13) for `contacts` about the CoM at `com_world_m`:
/// ω̇ = I⁻¹ Σ (r_i × f_i + m_i), p̈ = Σ f_i / m, r_i = p_i − p_c. Columns follow the contacts' inputs.
pub fn input_matrix(body: &Body, com_world_m: &Vector3<f64>, contacts: &[&Contact]) -> DMatrix<f64> {
    let nu: usize = contacts.iter().map(|c| c.wrench_map.ncols()).sum();
    let inv_i = body.inertia_world_kg_m2.try_inverse().expect("inertia is positive definite");
    let mut b = DMatrix::zeros(NX, nu);
    let mut col = 0;
    for c in contacts {
        let r = c.point_world_m - com_world_m;
        let w = &c.wrench_map;
        for j in 0..w.ncols() {
            let f = Vector3::new(w[(0, j)], w[(1, j)], w[(2, j)]);
            let m = Vector3::new(w[(3, j)], w[(4, j)], w[(5, j)]);
            let dw = inv_i * (r.cross(&f) + m);
            let dv = f / body.mass_kg;
            for i in 0..3 {
                b[(6 + i, col + j)] = dw[i];
                b[(9 + i, col + j)] = dv[i];
            }
        }
        col += w.ncols();
    }
    b
}

/// The exact zero-order hold of ẋ = A x + B u + e g over `dt_s`: A_d = e^{A dt} and
/// Γ = ∫₀^dt e^{A τ} dτ (so B_d = Γ B and c_d = Γ e g), from one matrix exponential of
/// [[A, I], [0, 0]] dt.
pub fn zero_order_hold(a: &StateMat, dt_s: f64) -> (StateMat, StateMat) {
    let mut m = DMatrix::<f64>::zeros(2 * NX, 2 * NX);
    m.view_mut((0, 0), (NX, NX)).copy_from(&(a * dt_s));
    m.view_mut((0, NX), (NX, NX)).copy_from(&(StateMat::identity() * dt_s));
    let e = m.exp();
    let ad = StateMat::from_fn(|i, j| e[(i, j)]);
    let gamma = StateMat::from_fn(|i, j| e[(i, NX + j)]);
    (ad, gamma)
}

/// The gravity term of the continuous dynamics: ṗ_c's derivative gets g.
pub fn gravity_vector(gravity_m_s2: &Vector3<f64>) -> StateVec {
    let mut g = StateVec::zeros();
    g.fixed_rows_mut::<3>(9).copy_from(gravity_m_s2);
    g
}

#[cfg(test)]
mod tests {
    use super::*;

    fn body() -> Body {
        Body { mass_kg: 20.0, inertia_world_kg_m2: Matrix3::new(1.2, 0.01, 0.02, 0.01, 1.0, 0.0, 0.02, 0.0, 0.3) }
    }

    /// The discretised model against a fine Runge-Kutta integration of the continuous one.
    #[test]
    fn zero_order_hold_matches_a_fine_integration() {
        let yaw = 0.7;
        let a = state_matrix(yaw);
        let feet = [
            Contact::line_foot(Vector3::new(0.05, 0.1, 0.0), 0.3),
            Contact::line_foot(Vector3::new(-0.1, -0.1, 0.0), -0.2),
        ];
        let hand = Contact::hand_on_wall(Vector3::new(0.0, 0.45, 0.9), Vector3::new(0.0, -1.0, 0.1));
        let com = Vector3::new(0.0, 0.02, 0.69);
        let b = input_matrix(&body(), &com, &[&feet[0], &feet[1], &hand]);
        let u =
            nalgebra::DVector::from_vec(vec![3.0, -2.0, 100.0, 1.0, 0.2, -4.0, 1.0, 95.0, -0.5, 0.1, 30.0, 2.0, 0.4]);
        let g = gravity_vector(&Vector3::new(0.0, 0.0, -9.81));
        let x0 = StateVec::from_fn(|i, _| 0.1 * (i as f64 + 1.0).sin());
        let dt = 0.04;
        let (ad, gamma) = zero_order_hold(&a, dt);
        let bu: StateVec = StateVec::from_iterator((&b * &u).iter().copied());
        let predicted = ad * x0 + gamma * (bu + g);
        let f = |x: &StateVec| a * x + bu + g;
        let mut x = x0;
        let steps = 4000;
        let h = dt / steps as f64;
        for _ in 0..steps {
            let k1 = f(&x);
            let k2 = f(&(x + k1 * (h / 2.0)));
            let k3 = f(&(x + k2 * (h / 2.0)));
            let k4 = f(&(x + k3 * h));
            x += (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (h / 6.0);
        }
        assert!((predicted - x).norm() < 1e-10, "ZOH {predicted} vs RK4 {x}");
        // And the model is not trivially right: the inputs moved the state.
        assert!((x - x0).norm() > 0.1);
    }

    #[test]
    fn a_line_foot_has_no_moment_about_its_long_axis() {
        let yaw: f64 = 0.4;
        let c = Contact::line_foot(Vector3::zeros(), yaw);
        let long_axis = Vector3::new(yaw.cos(), yaw.sin(), 0.0);
        for j in 0..FOOT_INPUTS {
            let m = Vector3::new(c.wrench_map[(3, j)], c.wrench_map[(4, j)], c.wrench_map[(5, j)]);
            assert!(m.dot(&long_axis).abs() < 1e-15);
        }
    }

    #[test]
    fn an_upright_wall_along_x_gives_the_papers_hand_inputs() {
        // Wall on the left (y = +0.5), normal pointing to the robot (−y): F_n pushes the robot to −y,
        // F_t runs along x, and the hand has no vertical force.
        let c = Contact::hand_on_wall(Vector3::new(0.0, 0.5, 0.9), Vector3::new(0.0, -1.0, 0.0));
        let w = &c.wrench_map;
        assert_eq!((w[(1, 0)], w[(2, 0)], w[(2, 1)]), (-1.0, 0.0, 0.0));
        assert!((w[(0, 1)].abs() - 1.0).abs() < 1e-15);
        assert_eq!(w[(3, 2)], 1.0);
    }
}
