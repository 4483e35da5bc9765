//! What push detection reads from a solve: how far the predicted CoM velocity and angular velocity
//! deviate from what the gait expects over the horizon.
//!
//! The expected CoM velocity is either the constant command (the QP's own reference) or the gait's
//! HLIP orbit: while walking, the CoM swings between the feet, so its lateral velocity reverses every
//! step (about ±0.25 m/s here) and a constant reference reads that sway as a push. The orbit is the
//! one the stepping service steps for (services/stepping/src/hlip.rs): per single-support window of
//! the plan's schedule, the period-1 sagittal orbit at the command's vx and the period-2 lateral one
//! at its vy and the plan's nominal step width, flowed back from the window's pre-impact state.

use brace_core::msg::StepPlan;
use brace_hlip::Hlip;
use nalgebra::{Rotation3, Vector3};

use crate::srb::StateVec;

/// The largest deviations over the horizon, each counting only where it lasts `min_steps`
/// consecutive horizon steps (its smallest over those steps).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Deviations {
    /// Predicted ṗ against the reference, 3-D norm, m/s.
    pub velocity_m_s: f64,
    /// Predicted ω against the reference, 3-D norm, rad/s.
    pub angular_velocity_rad_s: f64,
    /// Predicted horizontal ṗ (x, y) against the reference, m/s: what push detection compares.
    pub horizontal_velocity_m_s: f64,
    /// Predicted roll and pitch rates (ω's x and y) against the reference, rad/s: what push
    /// detection compares (the yaw rate wobbles with every swing and tips nothing).
    pub tilt_rate_rad_s: f64,
}

/// The deviations of `predicted` (x₁..x_N) from `reference` (the QP's x_ref[1..=N]), with the CoM
/// velocity compared against `velocity_reference_world_m_s` where given (one per horizon step).
pub fn deviations(
    predicted: &[StateVec],
    reference: &[StateVec],
    velocity_reference_world_m_s: Option<&[Vector3<f64>]>,
    min_steps: usize,
) -> Deviations {
    let n = predicted.len().min(reference.len());
    let mut per_step = Vec::with_capacity(n);
    for k in 0..n {
        let (x, r) = (&predicted[k], &reference[k]);
        let v_ref = velocity_reference_world_m_s
            .and_then(|v| v.get(k).copied())
            .unwrap_or_else(|| Vector3::new(r[9], r[10], r[11]));
        let ev = Vector3::new(x[9], x[10], x[11]) - v_ref;
        let ew = Vector3::new(x[6], x[7], x[8]) - Vector3::new(r[6], r[7], r[8]);
        per_step.push([ev.norm(), ew.norm(), ev.xy().norm(), ew.xy().norm()]);
    }
    let lasting = |i: usize| -> f64 {
        let run = min_steps.max(1);
        if n < run {
            return 0.0;
        }
        (0..=n - run)
            .map(|k| per_step[k..k + run].iter().map(|d| d[i]).fold(f64::INFINITY, f64::min))
            .fold(0.0, f64::max)
    };
    Deviations {
        velocity_m_s: lasting(0),
        angular_velocity_rad_s: lasting(1),
        horizontal_velocity_m_s: lasting(2),
        tilt_rate_rad_s: lasting(3),
    }
}

/// The gait's HLIP orbit velocity (world frame, m/s) at the end of each of `n` horizon steps of
/// `dt_s` from `t_now_s`, for a CoM `z0_m` above the soles under `gravity_m_s2` (> 0). Where no
/// single-support window of the plan holds the time (standing, double support, or past the
/// schedule's end) the command itself.
pub fn orbit_velocity_reference(
    plan: &StepPlan,
    t_now_s: f64,
    dt_s: f64,
    n: usize,
    z0_m: f64,
    gravity_m_s2: f64,
) -> Vec<Vector3<f64>> {
    let command = plan.command.unwrap_or_default();
    let (vx, vy, wz) = (command.vx_m_s, command.vy_m_s, command.wz_rad_s);
    // Each single-support window's model and pre-impact orbit states [sagittal, lateral], once.
    let orbits: Vec<_> = plan
        .schedule
        .iter()
        .enumerate()
        .map(|(i, w)| {
            if w.left_foot == w.right_foot {
                return None;
            }
            // Window 0 starts now; its step started earlier and lasts the plan's step period.
            let period = if i == 0 { plan.step_period_s } else { w.t_end_s - w.t_start_s };
            let hlip = Hlip::new(z0_m, gravity_m_s2, period, 0.0).ok()?;
            // A right stance foot swings the left one.
            let lateral = hlip.lateral_orbit(vy, plan.nominal_step_width_m, w.right_foot);
            Some((hlip, [hlip.period1_orbit(vx).state, lateral.state]))
        })
        .collect();
    (1..=n)
        .map(|k| {
            let t = t_now_s + k as f64 * dt_s;
            let heading = Rotation3::from_axis_angle(&Vector3::z_axis(), plan.heading_rad + wz * k as f64 * dt_s);
            let orbit = plan.schedule.iter().zip(&orbits).find_map(|(w, orbit)| {
                let (hlip, states) = orbit.as_ref().filter(|_| w.t_start_s <= t && t < w.t_end_s)?;
                let remaining = (w.t_end_s - t).max(0.0);
                let v = |state| hlip.ssp_flow(state, -remaining)[1];
                Some(Vector3::new(v(states[0]), v(states[1]), 0.0))
            });
            heading * orbit.unwrap_or(Vector3::new(vx, vy, 0.0))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use brace_core::msg::{ContactWindow, Foot, VelocityCommand};

    const Z0: f64 = 0.667;
    const G: f64 = 9.81;

    /// Walking in place: right stance until 0.2 s, then steps of 1/3 s.
    fn plan(vx: f64, vy: f64, heading_rad: f64) -> StepPlan {
        let period = 1.0 / 3.0;
        let schedule = (0..4)
            .map(|k| {
                let start = if k == 0 { 0.0 } else { 0.2 + (k - 1) as f64 * period };
                let right = k % 2 == 0;
                ContactWindow {
                    t_start_s: start,
                    t_end_s: 0.2 + k as f64 * period,
                    left_foot: !right,
                    right_foot: right,
                }
            })
            .collect();
        StepPlan {
            stance_foot: Foot::Right as i32,
            step_period_s: period,
            command: Some(VelocityCommand { vx_m_s: vx, vy_m_s: vy, wz_rad_s: 0.0 }),
            heading_rad,
            schedule,
            nominal_step_width_m: 0.2,
            ..Default::default()
        }
    }

    #[test]
    fn the_orbit_sways_between_the_feet_and_keeps_the_command_on_average() {
        let dt = 0.001;
        let p = plan(0.3, 0.0, 0.0);
        let v = orbit_velocity_reference(&p, 0.0, dt, 1200, Z0, G);
        // At the left foot's touchdown (right stance ends at 0.2 s) the CoM moves left, toward the
        // new stance foot it will swing over; at the next touchdown right, the mirror image.
        let at = |t: f64| v[(t / dt).round() as usize - 1];
        assert!(at(0.199).y > 0.1, "{:?}", at(0.199));
        assert!(at(0.2 + 1.0 / 3.0 - 0.001).y < -0.1, "{:?}", at(0.532));
        // Over two whole steps the lateral velocity averages to zero and the sagittal to vx.
        let (start, end) = ((0.2 / dt) as usize, ((0.2 + 2.0 / 3.0) / dt) as usize);
        let mean = v[start..end].iter().sum::<Vector3<f64>>() / (end - start) as f64;
        assert!(mean.y.abs() < 0.01 && (mean.x - 0.3).abs() < 0.01, "{mean:?}");
        // Continuous within a window, and the same pre-impact state at every left touchdown.
        assert!((at(0.199) - at(0.2 + 2.0 / 3.0 - 0.001)).norm() < 0.02);
    }

    #[test]
    fn the_orbit_turns_with_the_heading_and_falls_back_to_the_command() {
        let dt = 0.04;
        let straight = orbit_velocity_reference(&plan(0.3, 0.1, 0.0), 0.0, dt, 10, Z0, G);
        let turned = orbit_velocity_reference(&plan(0.3, 0.1, 0.5), 0.0, dt, 10, Z0, G);
        let rot = Rotation3::from_axis_angle(&Vector3::z_axis(), 0.5);
        for (s, t) in straight.iter().zip(&turned) {
            assert!((rot * s - t).norm() < 1e-12);
        }
        let standing = StepPlan {
            command: Some(VelocityCommand { vx_m_s: 0.2, vy_m_s: 0.0, wz_rad_s: 0.0 }),
            ..Default::default()
        };
        for v in orbit_velocity_reference(&standing, 0.0, dt, 10, Z0, G) {
            assert_eq!(v, Vector3::new(0.2, 0.0, 0.0));
        }
        // In double support (a window with both feet) and past the schedule's end (1.2 s) too.
        let mut both = plan(0.3, 0.0, 0.0);
        both.schedule[0].left_foot = true;
        assert_eq!(orbit_velocity_reference(&both, 0.0, dt, 1, Z0, G)[0], Vector3::new(0.3, 0.0, 0.0));
        let long = orbit_velocity_reference(&plan(0.3, 0.0, 0.0), 0.0, dt, 40, Z0, G);
        assert_eq!(long[39], Vector3::new(0.3, 0.0, 0.0));
    }

    #[test]
    fn deviations_take_the_reference_given_and_count_only_lasting_ones() {
        let mut predicted = vec![StateVec::zeros(); 5];
        let reference = vec![StateVec::zeros(); 5];
        for x in &mut predicted {
            x[10] = 0.3; // vy
        }
        predicted[2][6] = 0.5; // one step's roll-rate spike
        predicted[3][6] = 0.1;
        let d = deviations(&predicted, &reference, None, 1);
        assert!((d.horizontal_velocity_m_s - 0.3).abs() < 1e-12);
        assert!((d.tilt_rate_rad_s - 0.5).abs() < 1e-12);
        let d = deviations(&predicted, &reference, None, 2);
        assert!((d.tilt_rate_rad_s - 0.1).abs() < 1e-12, "{d:?}");
        assert!((d.horizontal_velocity_m_s - 0.3).abs() < 1e-12);
        // Against a reference that expects the sway, none.
        let sway = vec![Vector3::new(0.0, 0.3, 0.0); 5];
        let d = deviations(&predicted, &reference, Some(&sway), 2);
        assert!(d.horizontal_velocity_m_s < 1e-12 && d.velocity_m_s < 1e-12);
        // Longer than the horizon: nothing lasts.
        assert_eq!(deviations(&predicted, &reference, None, 6), Deviations::default());
    }
}
