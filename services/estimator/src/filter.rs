//! The linear Kalman filter over the IMU's position and velocity and both foot positions (world frame),
//! with the IMU's orientation taken as known (the usual legged-robot filter, e.g. Bloesch et al.).
//! It tracks the accelerometer's own point so that the measured acceleration is that point's:
//!
//! - state x = [p_imu (3), v_imu (3), p_left (3), p_right (3)], m and m/s;
//! - predict with the accelerometer: a = R f_body + g, p += v dt + a dt²/2, v += a dt; a foot in
//!   contact stays put (small process noise), a foot in swing may move anywhere (large noise);
//! - update with leg kinematics: R · r_foot(q) = p_foot − p_imu for each foot, and, for a foot in
//!   contact, its height above the (flat, z = 0) ground given by how far the foot rolls on toe or heel.

use nalgebra::{SMatrix, SVector, Vector3};

pub type State = SVector<f64, 12>;
type Cov = SMatrix<f64, 12, 12>;

/// The filter's noise, standard deviations: `[estimator]` of the configuration.
pub type FilterNoise = brace_core::config::EstimatorConfig;

#[derive(Debug, Clone)]
pub struct BaseFilter {
    pub x: State,
    pub p: Cov,
    pub noise: FilterNoise,
}

impl BaseFilter {
    /// Starts at a known state with small uncertainty.
    pub fn new(initial: State, noise: FilterNoise) -> Self {
        let mut p = Cov::identity() * 1e-6;
        for i in 3..6 {
            p[(i, i)] = 1e-4;
        }
        BaseFilter { x: initial, p, noise }
    }

    pub fn imu_position(&self) -> Vector3<f64> {
        self.x.fixed_rows::<3>(0).into_owned()
    }
    pub fn imu_velocity(&self) -> Vector3<f64> {
        self.x.fixed_rows::<3>(3).into_owned()
    }
    pub fn foot(&self, side: usize) -> Vector3<f64> {
        self.x.fixed_rows::<3>(6 + 3 * side).into_owned()
    }

    /// Prediction over `dt_s` with the world-frame acceleration `accel_world_m_s2` (gravity removed).
    pub fn predict(&mut self, dt_s: f64, accel_world_m_s2: &Vector3<f64>, contact: [bool; 2]) {
        let mut f = Cov::identity();
        for i in 0..3 {
            f[(i, 3 + i)] = dt_s;
        }
        let p = self.imu_position() + self.imu_velocity() * dt_s + accel_world_m_s2 * (0.5 * dt_s * dt_s);
        let v = self.imu_velocity() + accel_world_m_s2 * dt_s;
        self.x.fixed_rows_mut::<3>(0).copy_from(&p);
        self.x.fixed_rows_mut::<3>(3).copy_from(&v);
        let mut q = Cov::zeros();
        let sa2 = self.noise.accel_noise_m_s2.powi(2);
        for i in 0..3 {
            // Discrete white-noise acceleration model.
            q[(i, i)] = sa2 * dt_s.powi(4) / 4.0;
            q[(i, 3 + i)] = sa2 * dt_s.powi(3) / 2.0;
            q[(3 + i, i)] = q[(i, 3 + i)];
            q[(3 + i, 3 + i)] = sa2 * dt_s * dt_s;
        }
        for (side, &in_contact) in contact.iter().enumerate() {
            let s =
                if in_contact { self.noise.foot_contact_drift_m_sqrt_s } else { self.noise.foot_swing_motion_m_sqrt_s };
            for i in 0..3 {
                q[(6 + 3 * side + i, 6 + 3 * side + i)] = s * s * dt_s;
            }
        }
        self.p = f * self.p * f.transpose() + q;
    }

    /// Update with the kinematic foot positions relative to the IMU (world-oriented), and, for feet in
    /// contact, the ground height: the foot point stands `sole_lift_m` above the ground (0 for a flat
    /// foot, more when the foot rolls on its toe or heel).
    pub fn update(&mut self, foot_rel_world_m: [Vector3<f64>; 2], sole_lift_m: [f64; 2], contact: [bool; 2]) {
        let rk = self.noise.kinematics_noise_m.powi(2);
        for side in 0..2 {
            for axis in 0..3 {
                // z = p_foot[axis] − p_imu[axis]
                let mut h = SMatrix::<f64, 1, 12>::zeros();
                h[(0, axis)] = -1.0;
                h[(0, 6 + 3 * side + axis)] = 1.0;
                self.scalar_update(&h, foot_rel_world_m[side][axis], rk);
            }
            if contact[side] {
                let mut h = SMatrix::<f64, 1, 12>::zeros();
                h[(0, 6 + 3 * side + 2)] = 1.0;
                self.scalar_update(&h, sole_lift_m[side], self.noise.ground_height_noise_m.powi(2));
            }
        }
    }

    /// One scalar measurement z = h x + noise(r): sequential updates keep every inverse a division.
    fn scalar_update(&mut self, h: &SMatrix<f64, 1, 12>, z: f64, r: f64) {
        let ph = self.p * h.transpose();
        let s = (h * ph)[(0, 0)] + r;
        let k = ph / s;
        let innovation = z - (h * self.x)[(0, 0)];
        self.x += k * innovation;
        let i_kh = Cov::identity() - k * h;
        // Joseph form: stays symmetric positive definite.
        self.p = i_kh * self.p * i_kh.transpose() + k * k.transpose() * r;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Synthetic truth: the base moves at 0.4 m/s forward with a sway, feet stand still; the filter
    /// sees noisy accelerations and noisy kinematics and must track the velocity.
    #[test]
    fn tracks_base_velocity_on_synthetic_data() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let dt = 0.002;
        let feet = [Vector3::new(0.0, 0.09, 0.0), Vector3::new(0.0, -0.09, 0.0)];
        let truth_p = |t: f64| Vector3::new(0.4 * t, 0.03 * (3.0 * t).sin(), 0.96);
        let truth_v = |t: f64| Vector3::new(0.4, 0.09 * (3.0 * t).cos(), 0.0);
        let truth_a = |t: f64| Vector3::new(0.0, -0.27 * (3.0 * t).sin(), 0.0);
        let mut x0 = State::zeros();
        x0.fixed_rows_mut::<3>(0).copy_from(&truth_p(0.0));
        x0.fixed_rows_mut::<3>(6).copy_from(&feet[0]);
        x0.fixed_rows_mut::<3>(9).copy_from(&feet[1]);
        let mut f = BaseFilter::new(x0, FilterNoise::default());
        let mut sq = 0.0;
        let mut n = 0;
        for k in 1..5000 {
            let t = k as f64 * dt;
            let noisy_a = truth_a(t) + Vector3::from_fn(|_, _| rng.random_range(-0.2..0.2));
            f.predict(dt, &noisy_a, [true, true]);
            let rel = feet.map(|p| p - truth_p(t) + Vector3::from_fn(|_, _| rng.random_range(-0.003..0.003)));
            f.update(rel, [0.0; 2], [true, true]);
            if t > 1.0 {
                sq += (f.imu_velocity() - truth_v(t)).norm_squared();
                n += 1;
            }
        }
        let rmse = (sq / n as f64).sqrt();
        assert!(rmse < 0.02, "velocity RMSE {rmse}");
        assert!((f.imu_position() - truth_p(5000.0 * dt)).norm() < 0.01);
    }

    #[test]
    fn a_swing_foot_follows_the_kinematics_and_a_stance_foot_stays() {
        let mut x0 = State::zeros();
        x0[2] = 0.96;
        x0.fixed_rows_mut::<3>(6).copy_from(&Vector3::new(0.0, 0.09, 0.0));
        x0.fixed_rows_mut::<3>(9).copy_from(&Vector3::new(0.0, -0.09, 0.0));
        let mut f = BaseFilter::new(x0, FilterNoise::default());
        for _ in 0..200 {
            f.predict(0.002, &Vector3::zeros(), [true, false]);
            // Right foot measured 10 cm forward and 5 cm up: it is swinging there.
            f.update([Vector3::new(0.0, 0.09, -0.96), Vector3::new(0.1, -0.09, -0.91)], [0.0; 2], [true, false]);
        }
        assert!((f.foot(1) - Vector3::new(0.1, -0.09, 0.05)).norm() < 0.005, "{:?}", f.foot(1));
        assert!((f.foot(0) - Vector3::new(0.0, 0.09, 0.0)).norm() < 0.002);
        assert!(f.imu_velocity().norm() < 0.01);
    }
}
