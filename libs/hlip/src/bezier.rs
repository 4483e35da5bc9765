//! Bézier curves for the swing foot (the paper's eqs. 24-25).
//!
//! Horizontal: p(τ) = (1 − b(τ)) p0 + b(τ) u, with b a Bézier blend from 0 to 1 in the step phase
//! τ ∈ [0, 1]; p0 is replaced by the current swing-foot position every tick (after Ghansah et al.).
//! Vertical: a 7-point Bézier with control points [z0, z0, z0, (16/5) z_apex, z0, z0, z0] (for z0 = 0)
//! peaks exactly at z_apex at τ = 1/2.

/// Bézier curve value at τ ∈ [0, 1] (clamped) by de Casteljau's algorithm.
pub fn bezier(control: &[f64], tau: f64) -> f64 {
    let tau = tau.clamp(0.0, 1.0);
    let mut pts: Vec<f64> = control.to_vec();
    for level in 1..pts.len() {
        for i in 0..pts.len() - level {
            pts[i] = (1.0 - tau) * pts[i] + tau * pts[i + 1];
        }
    }
    pts.first().copied().unwrap_or(0.0)
}

/// Derivative of the Bézier curve with respect to τ.
pub fn bezier_derivative(control: &[f64], tau: f64) -> f64 {
    let n = control.len();
    if n < 2 {
        return 0.0;
    }
    let diff: Vec<f64> = control.windows(2).map(|w| (n - 1) as f64 * (w[1] - w[0])).collect();
    bezier(&diff, tau)
}

/// The horizontal blend b(τ): 0 → 1 with zero slope at both ends (control points [0, 0, 0, 1, 1, 1]).
pub const HORIZONTAL_BLEND: [f64; 6] = [0.0, 0.0, 0.0, 1.0, 1.0, 1.0];

/// The vertical profile's control points for apex `z_apex_m`.
fn swing_height_control(z_apex_m: f64) -> [f64; 7] {
    [0.0, 0.0, 0.0, 16.0 / 5.0 * z_apex_m, 0.0, 0.0, 0.0]
}

/// Swing height above the ground at phase τ for apex `z_apex_m`, starting and ending at 0.
pub fn swing_height_m(z_apex_m: f64, tau: f64) -> f64 {
    bezier(&swing_height_control(z_apex_m), tau)
}

/// d/dτ of `swing_height_m`.
pub fn swing_height_rate_m(z_apex_m: f64, tau: f64) -> f64 {
    bezier_derivative(&swing_height_control(z_apex_m), tau)
}

/// Horizontal swing position at phase τ, from `start` (current swing foot) to `target` (foothold).
pub fn swing_horizontal(start: f64, target: f64, tau: f64) -> f64 {
    let b = bezier(&HORIZONTAL_BLEND, tau);
    (1.0 - b) * start + b * target
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn end_points_and_apex() {
        assert_eq!(bezier(&HORIZONTAL_BLEND, 0.0), 0.0);
        assert_eq!(bezier(&HORIZONTAL_BLEND, 1.0), 1.0);
        assert!(bezier_derivative(&HORIZONTAL_BLEND, 0.0).abs() < 1e-12);
        assert!(bezier_derivative(&HORIZONTAL_BLEND, 1.0).abs() < 1e-12);
        assert_eq!(swing_height_m(0.07, 0.0), 0.0);
        assert_eq!(swing_height_m(0.07, 1.0), 0.0);
        assert!((swing_height_m(0.07, 0.5) - 0.07).abs() < 1e-12, "the 16/5 point peaks exactly at the apex");
        assert!((0..=100).all(|i| swing_height_m(0.07, i as f64 / 100.0) <= 0.07 + 1e-12));
        assert!((swing_horizontal(-0.1, 0.25, 1.0) - 0.25).abs() < 1e-12);
        assert!((swing_horizontal(-0.1, 0.25, 0.0) + 0.1).abs() < 1e-12);
    }

    #[test]
    fn derivative_matches_finite_differences() {
        let c = [0.0, 0.2, -0.1, 0.5, 1.0];
        for i in 1..10 {
            let t = i as f64 / 10.0;
            let fd = (bezier(&c, t + 1e-6) - bezier(&c, t - 1e-6)) / 2e-6;
            assert!((fd - bezier_derivative(&c, t)).abs() < 1e-6);
        }
    }
}
