//! HLIP step-to-step (S2S) dynamics on pre-impact states.
//!
//! State x = [p, v]: CoM position relative to the stance foot and CoM velocity, in one plane
//! (sagittal or lateral), taken just before impact. Continuous model: SSP p̈ = λ² p, DSP p̈ = 0,
//! λ = sqrt(g / z0). Over one step (DSP of T_DSP, then SSP of T_SSP):
//!
//!   x_{k+1} = A x_k + B u_k,  A = e^{A_SSP T_SSP} [[1, T_DSP], [0, 1]],  B = e^{A_SSP T_SSP} [−1, 0]ᵀ,
//!
//! with e^{A_SSP t} = [[cosh λt, sinh λt / λ], [λ sinh λt, cosh λt]] and u the step length (new stance
//! foot minus old stance foot). The pre-impact state must be *predicted* from the current one with the
//! SSP flow over the remaining step time ([`Hlip::predict_pre_impact`]); mixing pre- and post-impact
//! states is the most reported HLIP bug.

use nalgebra::{Matrix2, RowVector2, Vector2};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum HlipError {
    #[error("{field} = {value} must be finite and {rule}")]
    Invalid { field: &'static str, value: f64, rule: &'static str },
}

/// The linear S2S model for one plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hlip {
    /// sqrt(g / z0), 1/s.
    pub lambda: f64,
    pub t_ssp_s: f64,
    pub t_dsp_s: f64,
    pub a: Matrix2<f64>,
    pub b: Vector2<f64>,
}

/// A periodic orbit: the pre-impact state(s) and the step(s) that keep it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Orbit {
    /// Pre-impact state [p, v] before a step of `step_m`.
    pub state: Vector2<f64>,
    pub step_m: f64,
}

impl Hlip {
    /// `z0_m`: nominal CoM height; `gravity_m_s2` > 0; step times in seconds.
    pub fn new(z0_m: f64, gravity_m_s2: f64, t_ssp_s: f64, t_dsp_s: f64) -> Result<Self, HlipError> {
        let positive = |field, value: f64| {
            if value.is_finite() && value > 0.0 {
                Ok(())
            } else {
                Err(HlipError::Invalid { field, value, rule: "> 0" })
            }
        };
        positive("z0_m", z0_m)?;
        positive("gravity_m_s2", gravity_m_s2)?;
        positive("t_ssp_s", t_ssp_s)?;
        if !(t_dsp_s.is_finite() && t_dsp_s >= 0.0) {
            return Err(HlipError::Invalid { field: "t_dsp_s", value: t_dsp_s, rule: ">= 0" });
        }
        let lambda = (gravity_m_s2 / z0_m).sqrt();
        let flow = ssp_flow(lambda, t_ssp_s);
        let a = flow * Matrix2::new(1.0, t_dsp_s, 0.0, 1.0);
        let b = flow * Vector2::new(-1.0, 0.0);
        Ok(Hlip { lambda, t_ssp_s, t_dsp_s, a, b })
    }

    /// Step period T = T_SSP + T_DSP, s.
    pub fn period_s(&self) -> f64 {
        self.t_ssp_s + self.t_dsp_s
    }

    /// x_{k+1} = A x_k + B u_k.
    pub fn step(&self, x: Vector2<f64>, u: f64) -> Vector2<f64> {
        self.a * x + self.b * u
    }

    /// State after `t_s` of single support from `x` (the SSP flow e^{A_SSP t} x).
    pub fn ssp_flow(&self, x: Vector2<f64>, t_s: f64) -> Vector2<f64> {
        ssp_flow(self.lambda, t_s) * x
    }

    /// Predicted pre-impact state from the current SSP state with `remaining_s` left in the step.
    pub fn predict_pre_impact(&self, current: Vector2<f64>, remaining_s: f64) -> Vector2<f64> {
        self.ssp_flow(current, remaining_s.max(0.0))
    }

    /// The same under a constant external acceleration `accel_m_s2` along the axis (a bracing hand's
    /// wall force over the mass): x'' = λ² x + a is the LIP about the point shifted by −a / λ².
    pub fn predict_pre_impact_with_accel(
        &self,
        current: Vector2<f64>,
        remaining_s: f64,
        accel_m_s2: f64,
    ) -> Vector2<f64> {
        let shift = Vector2::new(accel_m_s2 / (self.lambda * self.lambda), 0.0);
        self.predict_pre_impact(current + shift, remaining_s) - shift
    }

    /// Period-1 orbit for walking at `v_des_m_s` (sagittal): u* = v T,
    /// σ1 = λ coth(λ T_SSP / 2), p* = u* / (2 + T_DSP σ1), v* = σ1 p*.
    pub fn period1_orbit(&self, v_des_m_s: f64) -> Orbit {
        let u = v_des_m_s * self.period_s();
        let sigma1 = self.lambda / (self.lambda * self.t_ssp_s / 2.0).tanh();
        let p = u / (2.0 + self.t_dsp_s * sigma1);
        Orbit { state: Vector2::new(p, sigma1 * p), step_m: u }
    }

    /// Period-2 orbit (lateral) with average velocity `v_des_m_s` and the step `step_left_m` taken when
    /// the left foot lands (u_L); u_R = 2 v T − u_L. Returns (orbit before the u_L step, orbit before
    /// the u_R step). σ2 = λ tanh(λ T_SSP / 2), d2 = λ² sech²(λ T_SSP / 2) v T / (λ² T_DSP + 2 σ2),
    /// p⁻ = (u_L − T_DSP d2) / (2 + T_DSP σ2), v⁻ = σ2 p⁻ + d2.
    pub fn period2_orbit(&self, v_des_m_s: f64, step_left_m: f64) -> (Orbit, Orbit) {
        let t = self.period_s();
        let l = self.lambda;
        let half = l * self.t_ssp_s / 2.0;
        let sigma2 = l * half.tanh();
        let sech2 = 1.0 / half.cosh().powi(2);
        let d2 = l * l * sech2 * v_des_m_s * t / (l * l * self.t_dsp_s + 2.0 * sigma2);
        let orbit_for = |u: f64| {
            let p = (u - self.t_dsp_s * d2) / (2.0 + self.t_dsp_s * sigma2);
            Vector2::new(p, sigma2 * p + d2)
        };
        let step_right_m = 2.0 * v_des_m_s * t - step_left_m;
        // The state before the u_L step is the one whose flow under u_L lands on the u_R orbit state.
        (
            Orbit { state: orbit_for(step_left_m), step_m: step_left_m },
            Orbit { state: orbit_for(step_right_m), step_m: step_right_m },
        )
    }

    /// The lateral orbit state before the step the gait takes next: walking at `v_des_m_s` sideways
    /// with feet `step_width_m` apart, a left swing steps u_L = w + v T to the left and a right swing
    /// u_R = 2 v T − u_L (the left foot's orbit state when `left_swing`, else the right one's).
    pub fn lateral_orbit(&self, v_des_m_s: f64, step_width_m: f64, left_swing: bool) -> Orbit {
        let (before_left, before_right) = self.period2_orbit(v_des_m_s, step_width_m + v_des_m_s * self.period_s());
        if left_swing { before_left } else { before_right }
    }

    /// Deadbeat gain K = [1, T_DSP + coth(λ T_SSP) / λ]: with u = u* + K (x − x*) the error evolves
    /// by A + B K (the paper's A − BK with its sign of B), which is nilpotent, so the linear S2S model
    /// reaches the orbit in two steps.
    pub fn deadbeat_gain(&self) -> RowVector2<f64> {
        RowVector2::new(1.0, self.t_dsp_s + 1.0 / ((self.lambda * self.t_ssp_s).tanh() * self.lambda))
    }

    /// The stepping law u = u* + K (x − x*), on the pre-impact state x.
    pub fn step_length(&self, pre_impact: Vector2<f64>, orbit: &Orbit, gain: &RowVector2<f64>) -> f64 {
        orbit.step_m + (gain * (pre_impact - orbit.state))[0]
    }
}

fn ssp_flow(lambda: f64, t: f64) -> Matrix2<f64> {
    let (c, s) = ((lambda * t).cosh(), (lambda * t).sinh());
    Matrix2::new(c, s / lambda, lambda * s, c)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model(t_dsp: f64) -> Hlip {
        Hlip::new(0.70, 9.81, 1.0 / 3.0, t_dsp).unwrap()
    }

    #[test]
    fn period1_orbit_is_a_fixed_point_for_every_speed_and_dsp() {
        for t_dsp in [0.0, 0.02, 0.05] {
            let h = model(t_dsp);
            for v in [-0.3, 0.0, 0.1, 0.25, 0.5] {
                let o = h.period1_orbit(v);
                let next = h.step(o.state, o.step_m);
                assert!((next - o.state).norm() < 1e-12, "v {v}, T_DSP {t_dsp}: {next:?} vs {:?}", o.state);
                // Average velocity over a step is the commanded one: the step length per period.
                assert!((o.step_m / h.period_s() - v).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn period2_orbit_alternates_between_its_two_states() {
        for t_dsp in [0.0, 0.03] {
            let h = model(t_dsp);
            for (v, u_left) in [(0.0, 0.28), (0.2, 0.35), (-0.1, 0.2)] {
                let (before_left, before_right) = h.period2_orbit(v, u_left);
                let after_left = h.step(before_left.state, before_left.step_m);
                assert!((after_left - before_right.state).norm() < 1e-12, "v {v}: {after_left:?}");
                let after_right = h.step(before_right.state, before_right.step_m);
                assert!((after_right - before_left.state).norm() < 1e-12);
                assert!(((before_left.step_m + before_right.step_m) - 2.0 * v * h.period_s()).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn deadbeat_gain_converges_in_two_steps_on_the_linear_model() {
        for t_dsp in [0.0, 0.04] {
            let h = model(t_dsp);
            let k = h.deadbeat_gain();
            // With u = u* + K (x − x*) the error evolves by A + B K (B carries the minus sign).
            let closed = h.a + h.b * k;
            assert!((closed * closed).norm() < 1e-9, "A + BK must be nilpotent, T_DSP {t_dsp}");
            let orbit = h.period1_orbit(0.3);
            let mut x = orbit.state + Vector2::new(0.05, -0.4);
            for _ in 0..2 {
                x = h.step(x, h.step_length(x, &orbit, &k));
            }
            assert!((x - orbit.state).norm() < 1e-9, "{x:?} vs {:?}", orbit.state);
        }
    }

    #[test]
    fn pre_impact_prediction_is_the_ssp_flow() {
        let h = model(0.0);
        let x = Vector2::new(-0.05, 0.3);
        let full = h.predict_pre_impact(x, h.t_ssp_s);
        let split = h.ssp_flow(h.ssp_flow(x, 0.1), h.t_ssp_s - 0.1);
        assert!((full - split).norm() < 1e-12);
        assert_eq!(h.predict_pre_impact(x, -1.0), x);
    }

    #[test]
    fn pre_impact_prediction_under_a_constant_force_matches_a_fine_integration() {
        let h = model(0.0);
        let lambda2 = 9.81 / 0.70;
        for (x0, accel) in
            [(Vector2::new(0.1, 0.5), -5.0), (Vector2::new(-0.05, -0.2), 2.0), (Vector2::new(0.0, 0.3), 0.0)]
        {
            // Semi-implicit Euler at 1 µs over 0.15 s of x'' = λ² x + a.
            let (mut x, mut v, dt) = (x0.x, x0.y, 1e-6);
            for _ in 0..150_000 {
                v += (lambda2 * x + accel) * dt;
                x += v * dt;
            }
            let predicted = h.predict_pre_impact_with_accel(x0, 0.15, accel);
            assert!((predicted - Vector2::new(x, v)).norm() < 1e-5, "{x0:?}, a {accel}: {predicted:?} vs ({x}, {v})");
        }
        // No force: the plain prediction.
        let x = Vector2::new(0.1, 0.5);
        assert_eq!(h.predict_pre_impact_with_accel(x, 0.1, 0.0), h.predict_pre_impact(x, 0.1));
    }

    #[test]
    fn invalid_parameters_are_named() {
        assert_eq!(Hlip::new(0.0, 9.81, 0.3, 0.0), Err(HlipError::Invalid { field: "z0_m", value: 0.0, rule: "> 0" }));
        assert!(matches!(Hlip::new(0.7, 9.81, 0.3, -0.1), Err(HlipError::Invalid { field: "t_dsp_s", .. })));
    }
}
