//! `brace bench perception`: the walls perception finds against the scene's truth, in lockstep runs
//! of the standing robot: the default corridor, walls turned (yaw) and leaned (tilt) by up to 10°,
//! with the default range noise, and with 10 % of the beams dropped.
//!
//! Truth for a wall at the LiDAR's height h (scenarios/README.md geometry): the face line through
//! pivot (0, ±d) + Rz(∓yaw)·(0, ∓h·tan(tilt)), along Rz(∓yaw)·x. Errors: the horizontal distance from
//! the base to the wall (perception's, from the estimated base, against truth's, from the true base)
//! and the angle between the lines.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use brace_core::config::BraceConfig;
use brace_core::keys::Keys;
use brace_core::msg::{self, GroundTruth, WallList, WallSide};
use brace_core::node::{decode, wait_alive};
use brace_core::{Controller, RobotModel};
use nalgebra::{Quaternion, UnitQuaternion, Vector2, Vector3};
use serde_json::{Value, json};

use crate::launcher::{self, Services, SimProcess, StartFor};

pub struct Case {
    pub name: &'static str,
    pub walls: Vec<msg::Wall>,
    pub dropout: f64,
}

fn wall(side: WallSide, yaw_deg: f64, tilt_deg: f64) -> msg::Wall {
    msg::Wall { side: side as i32, distance_m: 0.5, yaw_deg, tilt_deg, length_m: 20.0, height_m: 1.2 }
}

pub fn cases() -> Vec<Case> {
    let both = |yaw: f64, tilt: f64| vec![wall(WallSide::Left, yaw, tilt), wall(WallSide::Right, yaw, tilt)];
    vec![
        Case { name: "corridor", walls: both(0.0, 0.0), dropout: 0.0 },
        Case { name: "yaw +10", walls: both(10.0, 0.0), dropout: 0.0 },
        Case { name: "yaw -10", walls: both(-10.0, 0.0), dropout: 0.0 },
        Case { name: "tilt +10", walls: both(0.0, 10.0), dropout: 0.0 },
        Case { name: "tilt -10", walls: both(0.0, -10.0), dropout: 0.0 },
        Case { name: "corridor, 10 % beams dropped", walls: both(0.0, 0.0), dropout: 0.1 },
    ]
}

/// The truth face line of `w` at height `h`: a point on it and its unit normal toward the robot's side.
pub fn truth_line(w: &msg::Wall, h: f64) -> (Vector2<f64>, Vector2<f64>) {
    let sign = if w.side == WallSide::Left as i32 { 1.0 } else { -1.0 };
    let yaw = -sign * w.yaw_deg.to_radians();
    let (s, c) = yaw.sin_cos();
    let rot = |v: Vector2<f64>| Vector2::new(c * v.x - s * v.y, s * v.x + c * v.y);
    let point =
        Vector2::new(0.0, sign * w.distance_m) + rot(Vector2::new(0.0, -sign * h * w.tilt_deg.to_radians().tan()));
    (point, rot(Vector2::new(0.0, -sign)))
}

fn fold_line_angle(a: f64) -> f64 {
    // Lines: angles equal modulo pi.
    let mut d = a.rem_euclid(std::f64::consts::PI);
    if d > std::f64::consts::FRAC_PI_2 {
        d -= std::f64::consts::PI;
    }
    d
}

/// A config file with the base config's text and `[sim] lidar_dropout_fraction` set.
fn config_with_dropout(base: Option<&std::path::Path>, dropout: f64, dir: &std::path::Path) -> Result<PathBuf> {
    let mut table: toml::Table = match base {
        Some(p) => toml::from_str(&std::fs::read_to_string(p)?)?,
        None => toml::Table::new(),
    };
    let sim = table.entry("sim").or_insert(toml::Value::Table(toml::Table::new()));
    if let toml::Value::Table(t) = sim {
        t.insert("lidar_dropout_fraction".into(), toml::Value::Float(dropout));
    }
    let path = dir.join(format!("brace-perception-{}.toml", std::process::id()));
    std::fs::write(&path, toml::to_string(&table)?)?;
    Ok(path)
}

pub async fn run(root: PathBuf, config: BraceConfig, config_path: Option<PathBuf>, duration_s: f64) -> Result<Value> {
    let model = Arc::new(RobotModel::from_file(root.join(brace_core::model::DEFAULT_MODEL_PATH))?);
    let lidar = model.sites[model.site_index("lidar")?].pos_in_body_m;
    let mut out = Vec::new();
    let (mut worst_d, mut worst_a) = (0.0f64, 0.0f64);
    for case in cases() {
        let cfg_file = config_with_dropout(config_path.as_deref(), case.dropout, &std::env::temp_dir())?;
        let r = run_case(&root, &config, &cfg_file, model.clone(), &case, duration_s, lidar).await;
        let _ = std::fs::remove_file(&cfg_file);
        let (report, d, a) = r.with_context(|| format!("case {}", case.name))?;
        worst_d = worst_d.max(d);
        worst_a = worst_a.max(a);
        out.push(report);
    }
    Ok(json!({
        "duration_s": duration_s,
        "cases": out,
        "worst_distance_error_m": worst_d,
        "worst_angle_error_deg": worst_a,
        "targets": {"distance_error_m": 0.01, "angle_error_deg": 1.0},
    }))
}

async fn run_case(
    root: &std::path::Path,
    config: &BraceConfig,
    cfg_file: &std::path::Path,
    model: Arc<RobotModel>,
    case: &Case,
    duration_s: f64,
    lidar: Vector3<f64>,
) -> Result<(Value, f64, f64)> {
    let mut config = config.clone();
    let (session, port) = launcher::open_private_hub(&mut config.zenoh).await?;
    let keys = Keys::new(&format!("{}-perc{}-{port}", config.robot_id, std::process::id()))?;
    let walls_sub = launcher::fifo_subscriber(&session, &keys.perception_walls, 4096).await?;
    let truth_sub = launcher::fifo_subscriber(&session, &keys.sim_truth, 1 << 16).await?;
    let scenario = msg::Scenario {
        name: format!("perception {}", case.name),
        duration_s,
        controller: Controller::Stand.name().into(),
        seed: 1,
        walls: case.walls.clone(),
        ..Default::default()
    };
    let services = Services::start(&session, &keys, model.clone(), &config, &scenario, false, &[])?;
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let perception = launcher::spawn_service(
        "perception",
        session.clone(),
        keys.clone(),
        model,
        config.clone(),
        StartFor { scenario: &scenario, controller: Controller::Stand, realtime: false },
        stop_rx,
    );
    let sim = SimProcess::spawn(root, Some(cfg_file), &keys.robot_id, &config.zenoh.endpoint, true, None)?;
    let result: Result<(Vec<WallList>, Vec<GroundTruth>)> = async {
        let mut members = launcher::stack_members(Controller::Stand, false);
        members.push("perception");
        wait_alive(&session, &keys, &members, Duration::from_secs(60)).await?;
        let req = msg::ResetRequest { scenario: Some(scenario.clone()), mode: msg::TimingMode::Lockstep as i32 };
        launcher::reset(&session, &keys, &req).await?;
        let status = launcher::fifo_subscriber(&session, &keys.sim_status, 1024).await?;
        let deadline = tokio::time::Instant::now() + Duration::from_secs(120);
        loop {
            let s = tokio::time::timeout_at(deadline, status.recv_async())
                .await
                .context("run did not finish")?
                .map_err(|e| anyhow::anyhow!("status: {e}"))?;
            let st: msg::SimStatus = decode(&s)?;
            if st.state != msg::SimState::Running as i32 {
                if st.state != msg::SimState::Finished as i32 {
                    anyhow::bail!("run ended: {}", st.error);
                }
                break;
            }
        }
        tokio::time::sleep(Duration::from_millis(300)).await;
        let mut lists = Vec::new();
        while let Ok(Some(s)) = walls_sub.try_recv() {
            lists.push(decode::<WallList>(&s)?);
        }
        let mut truths = Vec::new();
        while let Ok(Some(s)) = truth_sub.try_recv() {
            truths.push(decode::<GroundTruth>(&s)?);
        }
        Ok((lists, truths))
    }
    .await;
    sim.shutdown(&session, &keys, Duration::from_secs(5)).await;
    let _ = stop_tx.send(true);
    let _ = perception.await;
    let _ = services.stop().await;
    let _ = session.close().await;
    let (lists, truths) = result?;
    let truth_at = |tick: u64| truths.iter().find(|t| t.header.map(|h| h.tick) == Some(tick));
    let (mut d_err, mut a_err, mut missing, mut extra) = (Vec::new(), Vec::new(), 0usize, 0usize);
    for list in &lists {
        let tick = list.header.map(|h| h.tick).unwrap_or(0);
        let Some(t) = truth_at(tick) else { continue };
        let q = t.base_orientation_world_wxyz.unwrap_or_default();
        let rot = UnitQuaternion::from_quaternion(Quaternion::new(q.w, q.x, q.y, q.z));
        let b = t.base_position_world_m.unwrap_or_default();
        let sensor = Vector3::new(b.x, b.y, b.z) + rot * lidar;
        let base = Vector2::new(b.x, b.y);
        let long: Vec<_> = list.walls.iter().filter(|w| w.length_m >= 1.0).collect();
        extra += long.len().saturating_sub(case.walls.len());
        for w in &case.walls {
            let Some(est) = long.iter().find(|e| e.side == w.side) else {
                missing += 1;
                continue;
            };
            let (p0, n) = truth_line(w, sensor.z);
            let truth_distance = (base - p0).dot(&n).abs();
            d_err.push((est.distance_m - truth_distance).abs());
            let truth_angle = n.y.atan2(n.x);
            a_err.push(fold_line_angle(est.normal_angle_world_rad - truth_angle).abs().to_degrees());
        }
    }
    let worst_d = d_err.iter().copied().fold(0.0, f64::max);
    let worst_a = a_err.iter().copied().fold(0.0, f64::max);
    let report = json!({
        "case": case.name,
        "scans": lists.len(),
        "walls_expected_per_scan": case.walls.len(),
        "missed": missing,
        "extra_long_lines": extra,
        "distance_error_m": crate::stats::summary(d_err),
        "angle_error_deg": crate::stats::summary(a_err),
        "compute_us": crate::stats::summary(lists.iter().map(|l| l.compute_us).collect()),
    });
    if lists.is_empty() {
        anyhow::bail!("no walls published");
    }
    Ok((report, if missing > 0 { f64::INFINITY } else { worst_d }, if missing > 0 { f64::INFINITY } else { worst_a }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn truth_lines_follow_the_wall_geometry() {
        let (p, n) = truth_line(&wall(WallSide::Left, 0.0, 0.0), 0.86);
        assert!((p - Vector2::new(0.0, 0.5)).norm() < 1e-12 && (n - Vector2::new(0.0, -1.0)).norm() < 1e-12);
        // Leaned 10 degrees toward the robot: at 0.86 m the face is 0.86 tan(10) nearer.
        let (p, _) = truth_line(&wall(WallSide::Right, 0.0, 10.0), 0.86);
        assert!((p.y - (-0.5 + 0.86 * 10f64.to_radians().tan())).abs() < 1e-12);
        // Turned 10 degrees: the far end comes toward the robot.
        let (_, n) = truth_line(&wall(WallSide::Left, 10.0, 0.0), 0.0);
        assert!(n.x < 0.0 && n.y < 0.0, "{n:?}");
        assert!((fold_line_angle(std::f64::consts::PI + 0.01) - 0.01).abs() < 1e-12);
    }
}
