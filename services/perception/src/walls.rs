//! Walls from one LiDAR scan and the estimator's pose of the same tick: the scan's returns are placed
//! in the world (torso orientation and base position from the estimate, the sensor's offset from
//! the scan), projected on the horizontal plane, and the lines found there become walls in the world
//! and in the robot's heading frame. Pure.

use brace_core::msg::{self, BaseState, LidarScan, Vec3, WallEstimate, WallSide};
use nalgebra::{Quaternion, UnitQuaternion, Vector2, Vector3};

use crate::lines::{Line, LineParams, ScanPoint, extract_lines};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PerceptionError {
    #[error("estimate without an orientation or a base position")]
    NoPose,
    #[error("scan with a non-finite or non-positive angle increment")]
    BadScan,
}

fn v3(v: &Option<Vec3>) -> Option<Vector3<f64>> {
    v.map(|v| Vector3::new(v.x, v.y, v.z))
}

/// The scan's returns in the world, with each beam's direction projected on the horizontal plane.
pub fn world_points(scan: &LidarScan, pose: &BaseState) -> Result<(Vec<ScanPoint>, f64), PerceptionError> {
    let q = pose.orientation_world_wxyz.ok_or(PerceptionError::NoPose)?;
    let base = v3(&pose.base_position_world_m).ok_or(PerceptionError::NoPose)?;
    let n2 = q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z;
    if !(n2.is_finite() && n2 > 1e-12) {
        return Err(PerceptionError::NoPose);
    }
    if !(scan.angle_increment_rad.is_finite() && scan.angle_increment_rad > 0.0) {
        return Err(PerceptionError::BadScan);
    }
    let rot = UnitQuaternion::from_quaternion(Quaternion::new(q.w, q.x, q.y, q.z));
    let sensor = base + rot * v3(&scan.sensor_position_body_m).unwrap_or_default();
    let mut points = Vec::with_capacity(scan.ranges_m.len());
    for (i, &range) in scan.ranges_m.iter().enumerate() {
        if !(range.is_finite() && range >= scan.range_min_m && range <= scan.range_max_m) {
            continue;
        }
        let a = scan.angle_min_rad + i as f64 * scan.angle_increment_rad;
        let dir_world = rot * Vector3::new(a.cos(), a.sin(), 0.0);
        let p = sensor + dir_world * range;
        let beam = Vector2::new(dir_world.x, dir_world.y);
        let horizontal = beam.norm();
        if horizontal < 1e-6 {
            continue;
        }
        points.push(ScanPoint {
            xy: Vector2::new(p.x, p.y),
            beam: beam / horizontal,
            range_m: range * horizontal,
            index: i,
        });
    }
    Ok((points, sensor.z))
}

fn heading(pose: &BaseState) -> f64 {
    pose.rpy_rad.map(|r| r.z).unwrap_or(0.0)
}

/// A fitted world line as a wall seen from the estimated base.
pub fn wall_of(line: &Line, pose: &BaseState, height_m: f64) -> WallEstimate {
    let base = v3(&pose.base_position_world_m).unwrap_or_default();
    let base_xy = Vector2::new(base.x, base.y);
    let n = line.normal();
    let beyond = line.signed_distance(&base_xy);
    // The normal from the wall toward the robot, world frame.
    let toward = if beyond > 0.0 { n } else { -n };
    let (s, c) = heading(pose).sin_cos();
    let toward_heading = Vector2::new(c * toward.x + s * toward.y, -s * toward.x + c * toward.y);
    // A wall on the left has its normal toward the robot pointing to -y in the heading frame.
    let side = if toward_heading.y < 0.0 { WallSide::Left } else { WallSide::Right };
    let p = |v: &Vector2<f64>| Vec3 { x: v.x, y: v.y, z: height_m };
    WallEstimate {
        normal_angle_world_rad: line.alpha_rad,
        offset_world_m: line.r_m,
        var_offset_m2: line.covariance[(0, 0)],
        cov_offset_angle_m_rad: line.covariance[(0, 1)],
        var_angle_rad2: line.covariance[(1, 1)],
        start_world_m: Some(p(&line.start)),
        end_world_m: Some(p(&line.end)),
        length_m: line.length_m(),
        distance_m: beyond.abs(),
        normal_toward_robot_heading: Some(Vec3 { x: toward_heading.x, y: toward_heading.y, z: 0.0 }),
        normal_toward_robot_world: Some(Vec3 { x: toward.x, y: toward.y, z: 0.0 }),
        side: side as i32,
        points: line.points as u32,
        rms_residual_m: line.rms_residual_m,
    }
}

/// The perception core: one scan and its tick's pose in, the walls out.
pub struct WallFinder {
    pub params: LineParams,
}

impl WallFinder {
    pub fn new(params: LineParams) -> Self {
        WallFinder { params }
    }

    pub fn walls(&self, scan: &LidarScan, pose: &BaseState) -> Result<msg::WallList, PerceptionError> {
        let (points, height) = world_points(scan, pose)?;
        let lines = extract_lines(&points, &self.params);
        let mut walls: Vec<WallEstimate> = lines.iter().map(|l| wall_of(l, pose, height)).collect();
        walls.sort_by(|a, b| a.distance_m.total_cmp(&b.distance_m));
        Ok(msg::WallList {
            header: scan.header,
            walls,
            pose_tick: pose.header.map(|h| h.tick).unwrap_or(0),
            compute_us: 0.0,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use brace_core::msg::{Header, Quat};

    fn pose(x: f64, y: f64, yaw: f64) -> BaseState {
        let q = UnitQuaternion::from_euler_angles(0.0, 0.0, yaw);
        BaseState {
            header: Some(Header { tick: 5, sim_time_s: 0.01 }),
            orientation_world_wxyz: Some(Quat { w: q.w, x: q.i, y: q.j, z: q.k }),
            rpy_rad: Some(Vec3 { x: 0.0, y: 0.0, z: yaw }),
            base_position_world_m: Some(Vec3 { x, y, z: 0.96 }),
            ..Default::default()
        }
    }

    /// A scan of the corridor walls y = +-0.5 (endless along x) from a sensor at lateral position `y`
    /// with heading `yaw`.
    fn corridor_scan(y: f64, yaw: f64) -> LidarScan {
        let n = 360;
        let mut ranges = Vec::with_capacity(n);
        for i in 0..n {
            let a = -std::f64::consts::PI + i as f64 * 2.0 * std::f64::consts::PI / n as f64 + yaw;
            let dy = a.sin();
            let r = if dy > 1e-9 {
                (0.5 - y) / dy
            } else if dy < -1e-9 {
                (-0.5 - y) / dy
            } else {
                f64::INFINITY
            };
            ranges.push(if r > 8.0 { f64::INFINITY } else { r });
        }
        LidarScan {
            header: Some(Header { tick: 5, sim_time_s: 0.01 }),
            angle_min_rad: -std::f64::consts::PI,
            angle_increment_rad: 2.0 * std::f64::consts::PI / n as f64,
            range_min_m: 0.1,
            range_max_m: 8.0,
            ranges_m: ranges,
            sensor_position_body_m: Some(Vec3::default()),
        }
    }

    #[test]
    fn the_corridor_gives_a_left_and_a_right_wall_at_their_distances() {
        let finder = WallFinder::new(LineParams::default());
        let (x, y, yaw) = (1.0, 0.1, 0.2);
        let list = finder.walls(&corridor_scan(y, yaw), &pose(x, y, yaw)).unwrap();
        assert_eq!(list.walls.len(), 2, "{list:?}");
        let left = list.walls.iter().find(|w| w.side == WallSide::Left as i32).unwrap();
        let right = list.walls.iter().find(|w| w.side == WallSide::Right as i32).unwrap();
        assert!((left.distance_m - 0.4).abs() < 1e-6 && (right.distance_m - 0.6).abs() < 1e-6, "{list:?}");
        // Seen from a heading turned by 0.2 rad, the left wall's normal toward the robot is turned too.
        let n = left.normal_toward_robot_heading.unwrap();
        assert!((n.x - (-(0.2f64).sin())).abs() < 1e-6 && (n.y - (-(0.2f64).cos())).abs() < 1e-6, "{n:?}");
        // In the world frame the normals are the walls' own, whatever the heading.
        let (nl, nr) = (left.normal_toward_robot_world.unwrap(), right.normal_toward_robot_world.unwrap());
        assert!(nl.x.abs() < 1e-6 && (nl.y + 1.0).abs() < 1e-6 && nl.z == 0.0, "{nl:?}");
        assert!(nr.x.abs() < 1e-6 && (nr.y - 1.0).abs() < 1e-6 && nr.z == 0.0, "{nr:?}");
        assert_eq!(list.walls[0].side, WallSide::Left as i32, "nearest first");
        assert!((left.offset_world_m - 0.5).abs() < 1e-6);
        assert_eq!(list.pose_tick, 5);
    }

    #[test]
    fn no_pose_or_a_bad_scan_is_an_error_not_a_guess() {
        let finder = WallFinder::new(LineParams::default());
        assert_eq!(finder.walls(&corridor_scan(0.0, 0.0), &BaseState::default()), Err(PerceptionError::NoPose));
        let mut bad = corridor_scan(0.0, 0.0);
        bad.angle_increment_rad = f64::NAN;
        assert_eq!(finder.walls(&bad, &pose(0.0, 0.0, 0.0)), Err(PerceptionError::BadScan));
    }
}
