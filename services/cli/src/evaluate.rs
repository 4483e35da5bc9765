//! Run evaluation from the simulator's ground truth (never seen by a controller): the paper's failure
//! criteria, tilt and roll-rate extremes, velocity tracking, hand contact time and the trajectory hash.
//! A pure core: feed it `GroundTruth` samples in tick order.

use brace_core::config::{InstantFailure, RunConfig};
use brace_core::msg::{GroundTruth, Scenario};
use nalgebra::{UnitQuaternion, Vector3};
use serde::Serialize;
use sha2::{Digest, Sha256};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Failure {
    TorsoContact,
    Roll,
    Pitch,
    ComDrop,
    ShoulderContact,
}

pub struct Evaluator {
    cfg: RunConfig,
    scenario: Scenario,
    nominal_com_height_m: f64,
    control_dt_s: f64,
    hasher: Sha256,
    pub ticks: u64,
    pub last_tick: Option<u64>,
    pub failure: Option<(Failure, f64)>,
    pub max_abs_roll_rad: f64,
    pub max_abs_pitch_rad: f64,
    pub max_com_drop_m: f64,
    pub roll_rate_min_rad_s: f64,
    pub roll_rate_max_rad_s: f64,
    /// The same band after `tracking_settle_s` (the paper's figure is the band while tracking a
    /// command, not the start's transient): (min, max), rad/s.
    pub roll_rate_settled_rad_s: Option<(f64, f64)>,
    tracking: [f64; 3],
    tracking_samples: u64,
    pub hand_contact_s: f64,
    shoulder_contact_s: [f64; 2],
    pub max_push_force_n: f64,
}

/// `roll`, `pitch`, `yaw` (ZYX) of a (w, x, y, z) quaternion.
pub fn euler_zyx(q: [f64; 4]) -> (f64, f64, f64) {
    let uq = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]));
    uq.euler_angles()
}

/// The rotation from the world frame to the heading frame of a body at `yaw_rad` (about z by −yaw).
pub fn world_to_heading(yaw_rad: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -yaw_rad)
}

impl Evaluator {
    pub fn new(cfg: RunConfig, scenario: Scenario, nominal_com_height_m: f64, control_dt_s: f64) -> Self {
        Evaluator {
            cfg,
            scenario,
            nominal_com_height_m,
            control_dt_s,
            hasher: Sha256::new(),
            ticks: 0,
            last_tick: None,
            failure: None,
            max_abs_roll_rad: 0.0,
            max_abs_pitch_rad: 0.0,
            max_com_drop_m: f64::NEG_INFINITY,
            roll_rate_min_rad_s: f64::INFINITY,
            roll_rate_max_rad_s: f64::NEG_INFINITY,
            roll_rate_settled_rad_s: None,
            tracking: [0.0; 3],
            tracking_samples: 0,
            hand_contact_s: 0.0,
            shoulder_contact_s: [0.0; 2],
            max_push_force_n: 0.0,
        }
    }

    /// The scheduled velocity command at time t (the last entry with t_s <= t; zero before any).
    pub fn command_at(&self, t: f64) -> [f64; 3] {
        brace_core::scenario::command_at(&self.scenario.commands, t)
    }

    /// Feeds one truth sample. Returns the failure if this sample is the first failing one.
    pub fn push(&mut self, truth: &GroundTruth) -> Option<Failure> {
        let header = truth.header.unwrap_or_default();
        let t = header.sim_time_s;
        self.ticks += 1;
        self.last_tick = Some(header.tick);
        self.hasher.update(header.tick.to_le_bytes());
        for v in truth.qpos.iter().chain(truth.qvel.iter()) {
            self.hasher.update(v.to_le_bytes());
        }
        let q = truth.base_orientation_world_wxyz.unwrap_or_default();
        let (roll, pitch, yaw) = euler_zyx([q.w, q.x, q.y, q.z]);
        self.max_abs_roll_rad = self.max_abs_roll_rad.max(roll.abs());
        self.max_abs_pitch_rad = self.max_abs_pitch_rad.max(pitch.abs());
        let com = truth.com_position_world_m.unwrap_or_default();
        let drop = self.nominal_com_height_m - com.z;
        self.max_com_drop_m = self.max_com_drop_m.max(drop);
        // Roll rate in the heading frame: world angular velocity rotated by -yaw.
        let w = truth.base_angular_velocity_world_rad_s.unwrap_or_default().to_vector();
        let heading = world_to_heading(yaw);
        let w_heading = heading * w;
        self.roll_rate_min_rad_s = self.roll_rate_min_rad_s.min(w_heading.x);
        self.roll_rate_max_rad_s = self.roll_rate_max_rad_s.max(w_heading.x);
        if t >= self.cfg.tracking_settle_s {
            let (lo, hi) = self.roll_rate_settled_rad_s.unwrap_or((f64::INFINITY, f64::NEG_INFINITY));
            self.roll_rate_settled_rad_s = Some((lo.min(w_heading.x), hi.max(w_heading.x)));
            let v = truth.com_velocity_world_m_s.unwrap_or_default().to_vector();
            let v_heading = heading * v;
            let c = self.command_at(t);
            let e = [v_heading.x - c[0], v_heading.y - c[1], w.z - c[2]];
            for (acc, err) in self.tracking.iter_mut().zip(e) {
                *acc += err * err;
            }
            self.tracking_samples += 1;
        }
        let contacts = truth.contacts.unwrap_or_default();
        if contacts.left_hand_wall || contacts.right_hand_wall {
            self.hand_contact_s += self.control_dt_s;
        }
        for (i, c) in [contacts.left_shoulder_wall, contacts.right_shoulder_wall].into_iter().enumerate() {
            self.shoulder_contact_s[i] = if c { self.shoulder_contact_s[i] + self.control_dt_s } else { 0.0 };
        }
        let f = truth.push_force_world_n.unwrap_or_default().to_vector().norm();
        self.max_push_force_n = self.max_push_force_n.max(f);
        if self.failure.is_some() {
            return None;
        }
        let instant = self.cfg.instant_failure(contacts.torso_ground || contacts.torso_wall, roll, pitch, drop);
        let failure = if let Some(f) = instant {
            Some(match f {
                InstantFailure::TorsoContact => Failure::TorsoContact,
                InstantFailure::Roll => Failure::Roll,
                InstantFailure::Pitch => Failure::Pitch,
                InstantFailure::ComDrop => Failure::ComDrop,
            })
        } else if self.shoulder_contact_s.iter().any(|&s| s > self.cfg.shoulder_contact_limit_s) {
            Some(Failure::ShoulderContact)
        } else {
            None
        };
        if let Some(f) = failure {
            self.failure = Some((f, t));
        }
        failure
    }

    /// Root-mean-square tracking errors (vx, vy, wz) after the settling time; None before any sample.
    pub fn tracking_rmse(&self) -> Option<[f64; 3]> {
        (self.tracking_samples > 0).then(|| self.tracking.map(|s| (s / self.tracking_samples as f64).sqrt()))
    }

    pub fn trajectory_sha256(&self) -> String {
        hex::encode(self.hasher.clone().finalize())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use brace_core::msg::{Header, Quat, TruthContacts, Vec3};

    fn sample(tick: u64, roll: f64, com_z: f64) -> GroundTruth {
        let q = UnitQuaternion::from_euler_angles(roll, 0.0, 0.0);
        GroundTruth {
            header: Some(Header { tick, sim_time_s: tick as f64 * 0.002 }),
            base_orientation_world_wxyz: Some(Quat { w: q.w, x: q.i, y: q.j, z: q.k }),
            com_position_world_m: Some(Vec3 { x: 0.0, y: 0.0, z: com_z }),
            contacts: Some(TruthContacts::default()),
            qpos: vec![tick as f64],
            ..Default::default()
        }
    }

    #[test]
    fn detects_the_papers_failures_in_order() {
        let mut e = Evaluator::new(RunConfig::default(), Scenario::default(), 0.7, 0.002);
        assert_eq!(e.push(&sample(0, 0.1, 0.7)), None);
        assert_eq!(e.push(&sample(1, 0.31, 0.7)), Some(Failure::Roll));
        assert_eq!(e.failure.unwrap().0, Failure::Roll);
        let mut e = Evaluator::new(RunConfig::default(), Scenario::default(), 0.7, 0.002);
        assert_eq!(e.push(&sample(0, 0.0, 0.59)), Some(Failure::ComDrop));
        let mut e = Evaluator::new(RunConfig::default(), Scenario::default(), 0.7, 0.002);
        let mut s = sample(0, 0.0, 0.7);
        s.contacts.as_mut().unwrap().torso_ground = true;
        assert_eq!(e.push(&s), Some(Failure::TorsoContact));
    }

    #[test]
    fn shoulder_contact_fails_only_when_prolonged() {
        let mut e = Evaluator::new(RunConfig::default(), Scenario::default(), 0.7, 0.1);
        let mut s = sample(0, 0.0, 0.7);
        s.contacts.as_mut().unwrap().left_shoulder_wall = true;
        for _ in 0..5 {
            assert_eq!(e.push(&s), None);
        }
        assert_eq!(e.push(&s), Some(Failure::ShoulderContact));
    }

    #[test]
    fn hash_depends_on_every_state_value() {
        let mut a = Evaluator::new(RunConfig::default(), Scenario::default(), 0.7, 0.002);
        let mut b = Evaluator::new(RunConfig::default(), Scenario::default(), 0.7, 0.002);
        a.push(&sample(0, 0.0, 0.7));
        let mut s = sample(0, 0.0, 0.7);
        s.qpos[0] = f64::from_bits(s.qpos[0].to_bits() + 1);
        b.push(&s);
        assert_ne!(a.trajectory_sha256(), b.trajectory_sha256());
    }
}

/// Estimator accuracy against truth, matched by tick (either may arrive first).
#[derive(Default)]
pub struct EstimateErrors {
    estimates: std::collections::HashMap<u64, [f64; 5]>,
    truths: std::collections::HashMap<u64, [f64; 5]>,
    sum_sq_velocity: f64,
    sum_sq_tilt: f64,
    pub samples: u64,
}

impl EstimateErrors {
    /// `[vx, vy, vz, roll, pitch]` of the CoM velocity (world) and torso tilt.
    pub fn estimate(&mut self, tick: u64, value: [f64; 5]) {
        match self.truths.remove(&tick) {
            Some(truth) => self.accumulate(&value, &truth),
            None => {
                self.estimates.insert(tick, value);
            }
        }
    }

    pub fn truth(&mut self, tick: u64, value: [f64; 5]) {
        match self.estimates.remove(&tick) {
            Some(est) => self.accumulate(&est, &value),
            None => {
                self.truths.insert(tick, value);
            }
        }
    }

    fn accumulate(&mut self, est: &[f64; 5], truth: &[f64; 5]) {
        self.sum_sq_velocity += (0..3).map(|i| (est[i] - truth[i]).powi(2)).sum::<f64>();
        // Per-axis RMS over roll and pitch.
        self.sum_sq_tilt += ((est[3] - truth[3]).powi(2) + (est[4] - truth[4]).powi(2)) / 2.0;
        self.samples += 1;
    }

    /// (CoM velocity RMSE as the norm of the error vector, m/s; roll/pitch RMS error, rad).
    pub fn rmse(&self) -> Option<(f64, f64)> {
        (self.samples > 0).then(|| {
            let n = self.samples as f64;
            ((self.sum_sq_velocity / n).sqrt(), (self.sum_sq_tilt / n).sqrt())
        })
    }
}

#[cfg(test)]
mod estimate_tests {
    use super::*;

    #[test]
    fn matches_by_tick_in_either_order() {
        let mut e = EstimateErrors::default();
        e.estimate(1, [0.1, 0.0, 0.0, 0.0, 0.0]);
        e.truth(2, [0.0; 5]);
        e.truth(1, [0.0; 5]);
        e.estimate(2, [0.0, 0.1, 0.0, 0.02, 0.0]);
        let (v, tilt) = e.rmse().unwrap();
        assert_eq!(e.samples, 2);
        assert!((v - 0.1).abs() < 1e-12);
        assert!((tilt - (0.02f64.powi(2) / 2.0 / 2.0).sqrt()).abs() < 1e-12);
    }
}
