//! `brace sweep`: many lockstep trials, each on its own private stack (own loopback port and robot id,
//! so parallel stacks never hear each other), written to DIR/trials.csv as they finish (a restarted
//! sweep skips the trials already there), summarised in DIR/summary.json, plotted by
//! `python -m brace_sim.sweep_plots DIR`. A failing trial never stops the sweep.
//!
//! Grids:
//! - `paper`: the paper's 1440 trials (REFERENCE.md §1): force 30..100 N step 10, both sides, height
//!   0.1..0.5 m above the CoM, vx 0..0.5 m/s, push at 2.0 / 2.5 / 3.0 s for 0.2 s, in the default
//!   corridor (walls at y = ±0.5 m). A push "from the left" pushes toward −y.
//! - `beyond`: past the paper's forces, in the same corridor: 120..200 N step 20, both sides, 0.1,
//!   0.3 and 0.5 m above the CoM, vx 0, 0.25 and 0.5 m/s, push at 2.0 / 2.5 / 3.0 s: 270 trials.
//! - `open`: the same structure with no walls: 20..60 N step 10, 0 and 0.2 m above the CoM, vx 0,
//!   0.3 and 0.5 m/s: 180 trials.
//! - `in-place`: stepping in place, no walls, pushes at CoM height in 8 directions, 5..80 N step 5,
//!   at three phases of the gait (push at 2.0 s + 0, 1/3, 2/3 of a step), 0.2 s.
//! - `smoke`: 12 trials spread over the paper grid, for CI.
//! - `corridor-push`: the recovery issue's test, walking at 0.5 m/s in the default corridor, pushed
//!   0.1 m above the CoM for 0.2 s with 40, 60 and 100 N from either side at 2.0 / 2.1 / 2.2 s
//!   (three phases of the 1/3 s step): 18 trials.
//! - `corridor-late`: the same pushes a step later in the walk, at 3.0 / 3.1 / 3.2 s, in 8 s trials
//!   (a push at 3.1 or 3.2 s meets the gait in other phases than one at 2.x s).
//!
//! Every trial runs 6 s (`corridor-late`: 8 s) unless it fails first (at least 2.8 s after its push
//! ends).

use std::collections::HashSet;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use crate::runner;
use anyhow::{Context, Result};
use brace_core::config::BraceConfig;
use brace_core::msg;
use serde::Serialize;

pub const TRIAL_DURATION_S: f64 = 6.0;
/// Trial length of the `corridor-late` grid, s.
pub const LATE_TRIAL_DURATION_S: f64 = 8.0;
pub const PUSH_DURATION_S: f64 = 0.2;
/// The simulator's lockstep wait for a sweep with `jobs` trials at a time on `cores` cores: its own
/// (it polls for up to `[sim] lockstep_spin_us` before it blocks, which cuts the round trip when the
/// controllers have a core of their own), or no polling where the trials' simulators and controllers
/// outnumber the cores, since a polling simulator then takes the core another trial's controller
/// needs. Measured on 2 cores, two 8 s walks side by side beside a 2-job sweep: 9.1-9.4 s each
/// without polling, 10.3-11.9 s with it, the same trajectories.
pub fn lockstep_spin_us(jobs: usize, cores: usize) -> Option<f64> {
    (2 * jobs > cores).then_some(0.0)
}

pub const GRIDS: &[&str] = &["paper", "beyond", "open", "in-place", "smoke", "corridor-push", "corridor-late"];
/// Step period of the default gait, s (the in-place grid's phases are fractions of it).
const STEP_PERIOD_S: f64 = 1.0 / 3.0;

#[derive(Debug, Clone, Serialize)]
pub struct Trial {
    pub id: String,
    pub force_n: f64,
    /// "left" | "right" for the paper grid (the side the push comes from), "" otherwise.
    pub side: String,
    /// Push direction in the world frame, degrees (0 = +x, 90 = +y).
    pub direction_deg: f64,
    pub height_m: f64,
    pub vx_m_s: f64,
    pub push_t_s: f64,
    /// In-place grid: 0, 1, 2 for the push at 0, 1/3, 2/3 of a step; paper grid: index of push_t_s.
    pub phase: u32,
    pub walls: bool,
    /// Simulated length of the trial, s.
    pub duration_s: f64,
}

impl Trial {
    pub fn scenario(&self, controller: &str) -> msg::Scenario {
        let rad = self.direction_deg.to_radians();
        let force = [self.force_n * rad.cos(), self.force_n * rad.sin(), 0.0];
        let walls = if self.walls {
            [msg::WallSide::Left, msg::WallSide::Right]
                .into_iter()
                .map(|side| msg::Wall {
                    side: side as i32,
                    distance_m: brace_core::scenario::DEFAULT_WALL_DISTANCE_M,
                    yaw_deg: 0.0,
                    tilt_deg: 0.0,
                    length_m: brace_core::scenario::DEFAULT_WALL_LENGTH_M,
                    height_m: brace_core::scenario::DEFAULT_WALL_HEIGHT_M,
                })
                .collect()
        } else {
            vec![]
        };
        msg::Scenario {
            name: self.id.clone(),
            duration_s: self.duration_s,
            controller: controller.to_string(),
            seed: 1,
            walls,
            commands: vec![msg::ScheduledVelocity {
                t_s: 0.0,
                command: Some(msg::VelocityCommand { vx_m_s: self.vx_m_s, vy_m_s: 0.0, wz_rad_s: 0.0 }),
            }],
            pushes: vec![msg::ScheduledPush {
                t_s: self.push_t_s,
                push: Some(msg::PushCommand {
                    id: "scenario-0".into(),
                    force_world_n: Some(msg::Vec3::from_array(force)),
                    height_above_com_m: self.height_m,
                    duration_s: PUSH_DURATION_S,
                }),
            }],
        }
    }
}

fn round(x: f64) -> f64 {
    (x * 1e6).round() / 1e6
}

/// The structure the paper grid and the grids past it share: lateral pushes from either side for
/// `PUSH_DURATION_S` while walking straight, every combination of force, side, height above the
/// CoM, walking speed and push time, in 6 s trials. Ids read
/// `{prefix}-f{force}-{side}-h{height}-v{vx}-t{push_t}` (vx as written, e.g. `v0.25`).
struct LateralGrid<'a> {
    prefix: &'a str,
    forces_n: &'a [f64],
    heights_m: &'a [f64],
    speeds_m_s: &'a [f64],
    push_times_s: &'a [f64],
    /// The default corridor (walls at y = ±0.5 m), or open ground.
    walls: bool,
}

impl LateralGrid<'_> {
    fn trials(&self) -> Vec<Trial> {
        let mut out = Vec::new();
        for &force in self.forces_n {
            for side in ["left", "right"] {
                for &height in self.heights_m {
                    for &vx in self.speeds_m_s {
                        for (phase, &push_t) in self.push_times_s.iter().enumerate() {
                            // From the left pushes toward -y, from the right toward +y.
                            let direction = if side == "left" { -90.0 } else { 90.0 };
                            out.push(Trial {
                                id: format!("{}-f{force:.0}-{side}-h{height:.1}-v{vx:?}-t{push_t:.1}", self.prefix),
                                force_n: force,
                                side: side.into(),
                                direction_deg: direction,
                                height_m: height,
                                vx_m_s: vx,
                                push_t_s: push_t,
                                phase: phase as u32,
                                walls: self.walls,
                                duration_s: TRIAL_DURATION_S,
                            });
                        }
                    }
                }
            }
        }
        out
    }
}

/// The grid's push times, s (the `phase` of a trial is the index).
const LATERAL_PUSH_TIMES_S: [f64; 3] = [2.0, 2.5, 3.0];

pub fn paper_grid() -> Vec<Trial> {
    let forces: Vec<f64> = (0..8).map(|f| 30.0 + 10.0 * f as f64).collect();
    let heights: Vec<f64> = (1..=5).map(|h| round(0.1 * h as f64)).collect();
    let speeds: Vec<f64> = (0..6).map(|v| round(0.1 * v as f64)).collect();
    LateralGrid {
        prefix: "paper",
        forces_n: &forces,
        heights_m: &heights,
        speeds_m_s: &speeds,
        push_times_s: &LATERAL_PUSH_TIMES_S,
        walls: true,
    }
    .trials()
}

/// Past the paper's forces, in the default corridor: 120..200 N step 20 at 0.1, 0.3 and 0.5 m above
/// the CoM, walking at 0, 0.25 and 0.5 m/s: 270 trials.
pub fn beyond_grid() -> Vec<Trial> {
    LateralGrid {
        prefix: "beyond",
        forces_n: &[120.0, 140.0, 160.0, 180.0, 200.0],
        heights_m: &[0.1, 0.3, 0.5],
        speeds_m_s: &[0.0, 0.25, 0.5],
        push_times_s: &LATERAL_PUSH_TIMES_S,
        walls: true,
    }
    .trials()
}

/// No wall in reach: open ground, 20..60 N step 10 at 0 and 0.2 m above the CoM, walking at 0, 0.3
/// and 0.5 m/s: 180 trials.
pub fn open_grid() -> Vec<Trial> {
    LateralGrid {
        prefix: "open",
        forces_n: &[20.0, 30.0, 40.0, 50.0, 60.0],
        heights_m: &[0.0, 0.2],
        speeds_m_s: &[0.0, 0.3, 0.5],
        push_times_s: &LATERAL_PUSH_TIMES_S,
        walls: false,
    }
    .trials()
}

pub fn in_place_grid() -> Vec<Trial> {
    let mut out = Vec::new();
    for f in 1..=16 {
        let force = 5.0 * f as f64;
        for d in 0..8 {
            let direction = 45.0 * d as f64;
            for phase in 0..3u32 {
                let push_t = round(2.0 + STEP_PERIOD_S * phase as f64 / 3.0);
                out.push(Trial {
                    id: format!("inplace-f{force:.0}-d{direction:.0}-p{phase}"),
                    force_n: force,
                    side: String::new(),
                    direction_deg: direction,
                    height_m: 0.0,
                    vx_m_s: 0.0,
                    push_t_s: push_t,
                    phase,
                    walls: false,
                    duration_s: TRIAL_DURATION_S,
                });
            }
        }
    }
    out
}

/// 12 trials spread over the paper grid: every speed, both sides, low and high pushes, each time.
pub fn smoke_grid() -> Vec<Trial> {
    let all = paper_grid();
    let pick = |force: f64, side: &str, height: f64, vx: f64, t: f64| {
        all.iter()
            .find(|tr| {
                tr.force_n == force && tr.side == side && tr.height_m == height && tr.vx_m_s == vx && tr.push_t_s == t
            })
            .cloned()
            .expect("trial in the paper grid")
    };
    vec![
        pick(30.0, "left", 0.1, 0.0, 2.0),
        pick(40.0, "right", 0.1, 0.1, 2.5),
        pick(50.0, "left", 0.2, 0.2, 3.0),
        pick(60.0, "right", 0.3, 0.3, 2.0),
        pick(70.0, "left", 0.4, 0.4, 2.5),
        pick(80.0, "right", 0.5, 0.5, 3.0),
        pick(90.0, "left", 0.1, 0.3, 2.0),
        pick(100.0, "right", 0.2, 0.0, 2.5),
        pick(30.0, "right", 0.5, 0.5, 3.0),
        pick(50.0, "left", 0.3, 0.1, 2.5),
        pick(70.0, "right", 0.2, 0.2, 2.0),
        pick(100.0, "left", 0.5, 0.4, 3.0),
    ]
}

/// 18 trials: 40, 60, 100 N from either side while walking at 0.5 m/s between walls, at three
/// phases of the step (push at 2.0, 2.1, 2.2 s), 0.1 m above the CoM.
pub fn corridor_push_grid() -> Vec<Trial> {
    corridor_pushes("corridor", [2.0, 2.1, 2.2], TRIAL_DURATION_S)
}

/// The corridor pushes a step later (3.0, 3.1, 3.2 s), in 8 s trials: 18 trials.
pub fn corridor_late_grid() -> Vec<Trial> {
    corridor_pushes("corridor-late", [3.0, 3.1, 3.2], LATE_TRIAL_DURATION_S)
}

fn corridor_pushes(prefix: &str, push_times_s: [f64; 3], duration_s: f64) -> Vec<Trial> {
    let mut out = Vec::new();
    for force in [40.0, 60.0, 100.0] {
        for side in ["left", "right"] {
            for (phase, push_t) in push_times_s.into_iter().enumerate() {
                out.push(Trial {
                    id: format!("{prefix}-f{force:.0}-{side}-t{push_t:.1}"),
                    force_n: force,
                    side: side.into(),
                    direction_deg: if side == "left" { -90.0 } else { 90.0 },
                    height_m: 0.1,
                    vx_m_s: 0.5,
                    push_t_s: push_t,
                    phase: phase as u32,
                    walls: true,
                    duration_s,
                });
            }
        }
    }
    out
}

pub fn grid(name: &str) -> Result<Vec<Trial>> {
    match name {
        "paper" => Ok(paper_grid()),
        "beyond" => Ok(beyond_grid()),
        "open" => Ok(open_grid()),
        "in-place" => Ok(in_place_grid()),
        "smoke" => Ok(smoke_grid()),
        "corridor-push" => Ok(corridor_push_grid()),
        "corridor-late" => Ok(corridor_late_grid()),
        other => anyhow::bail!("unknown grid {other:?}; grids: {}", GRIDS.join(", ")),
    }
}

/// `trials.csv`'s columns: one row per finished trial. The MPC's solves and failed solves of the
/// trial (empty under a controller without the MPC, or for an error) and the hash of its simulated
/// trajectory come last.
pub const CSV_COLUMNS: &[&str] = &[
    "id",
    "force_n",
    "side",
    "direction_deg",
    "height_m",
    "vx_m_s",
    "push_t_s",
    "phase",
    "walls",
    "survived",
    "failure",
    "t_fail_s",
    "max_abs_roll_rad",
    "max_abs_pitch_rad",
    "max_com_drop_m",
    "hand_contact_s",
    "wall_s",
    "rtf",
    "error",
    "scenario_file",
    "mpc_solves",
    "mpc_failed_solves",
    "trajectory_sha256",
];

/// Columns every `trials.csv` has: files written by older versions stop after `scenario_file` or
/// after the solve counts. They are still read, resumed (in their own format) and compared; their
/// rows carry no solve counts or trajectory hash.
const REQUIRED_COLUMNS: usize = 20;

/// The current header of `trials.csv`.
pub fn csv_header() -> String {
    CSV_COLUMNS.join(",")
}

/// Columns whose values depend on the machine and its load, not on what the trial computed: two runs
/// of one trial agree on every other column.
pub const TIMING_COLUMNS: &[&str] = &["wall_s", "rtf", "scenario_file"];

/// One finished trial, as `trials.csv` has it.
#[derive(Debug, Clone)]
pub struct Outcome {
    pub id: String,
    pub force_n: f64,
    /// The trial's `side`, `height_m` and `vx_m_s` (what `brace compare` breaks the safe set down by).
    pub side: String,
    pub height_m: f64,
    pub vx_m_s: f64,
    pub survived: bool,
    /// The failure criterion of a trial that fell (empty for a survivor or an error).
    pub failure: String,
    pub error: bool,
    /// The trial's MPC solves and failed solves (None: no MPC, an error, or a row without them).
    pub mpc_counts: Option<(u64, u64)>,
    /// The hash of the trial's simulated trajectory (None: an error, or a row without it): two
    /// runs of a trial that computed the same thing have the same.
    pub trajectory_sha256: Option<String>,
}

/// A sweep's `trials.csv` as read: its rows, and how many of [`CSV_COLUMNS`] its header has.
pub struct DoneTrials {
    pub outcomes: Vec<Outcome>,
    pub columns: usize,
}

/// Reads the finished trials of a sweep (an interrupted one, to resume; or any, to compare); no
/// file is none.
pub fn read_done(path: &Path) -> Result<Vec<Outcome>> {
    Ok(read_done_trials(path)?.outcomes)
}

/// The rows of a `trials.csv`, each as its fields, and how many of [`CSV_COLUMNS`] the header has:
/// a missing or empty file has none and the current format. A row cut short by an interruption is
/// left out (its trial runs again).
pub fn read_rows(path: &Path) -> Result<(usize, Vec<Vec<String>>)> {
    let Ok(text) = std::fs::read_to_string(path) else { return Ok((CSV_COLUMNS.len(), vec![])) };
    let mut lines = text.lines();
    let Some(header) = lines.next() else { return Ok((CSV_COLUMNS.len(), vec![])) };
    let names: Vec<&str> = header.split(',').collect();
    anyhow::ensure!(
        names.len() >= REQUIRED_COLUMNS && names.len() <= CSV_COLUMNS.len() && CSV_COLUMNS[..names.len()] == names[..],
        "{} has another header: remove it or use another --out",
        path.display()
    );
    let rows = lines
        .filter(|l| !l.trim().is_empty())
        .map(|l| l.split(',').map(str::to_string).collect::<Vec<_>>())
        .filter(|cols| cols.len() >= names.len())
        .collect();
    Ok((names.len(), rows))
}

/// The value of the named column in a row of `trials.csv` (empty where the file has no such column).
pub fn column<'a>(row: &'a [String], name: &str) -> &'a str {
    CSV_COLUMNS.iter().position(|c| *c == name).and_then(|i| row.get(i)).map_or("", String::as_str)
}

/// [`read_done`] with the file's format.
pub fn read_done_trials(path: &Path) -> Result<DoneTrials> {
    let (columns, rows) = read_rows(path)?;
    let outcomes = rows
        .iter()
        .map(|cols| {
            let num = |name: &str| column(cols, name).parse().unwrap_or(f64::NAN);
            let count = |name: &str| column(cols, name).parse::<u64>().ok();
            Outcome {
                id: column(cols, "id").to_string(),
                force_n: num("force_n"),
                side: column(cols, "side").to_string(),
                height_m: num("height_m"),
                vx_m_s: num("vx_m_s"),
                survived: column(cols, "survived") == "true",
                failure: column(cols, "failure").to_string(),
                error: !column(cols, "error").is_empty(),
                mpc_counts: count("mpc_solves").zip(count("mpc_failed_solves")),
                trajectory_sha256: Some(column(cols, "trajectory_sha256").to_string()).filter(|h| !h.is_empty()),
            }
        })
        .collect();
    Ok(DoneTrials { outcomes, columns })
}

/// The solves and failed solves summed over `outcomes`, and how many trials had counts (None: none).
fn mpc_totals(outcomes: &[Outcome]) -> Option<(u64, u64, usize)> {
    outcomes.iter().filter_map(|o| o.mpc_counts).fold(None, |acc, (solves, failed)| {
        let (s, f, n) = acc.unwrap_or((0, 0, 0));
        Some((s + solves, f + failed, n + 1))
    })
}

#[derive(Debug, Serialize)]
pub struct SweepSummary {
    pub grid: String,
    /// The `--only` pattern the trials were chosen by, if any.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub only: Option<String>,
    /// The `--shard` this directory ran (absent for the whole selection).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub shard: Option<Shard>,
    pub controller: String,
    /// The configuration file the sweep read: `--config`, else BRACE_CONFIG, else config/brace.toml
    /// (null: none, the built-in defaults).
    pub config_file: Option<String>,
    /// The source the sweep ran (see [`SweepManifest::commit`]).
    pub commit: String,
    pub trials: usize,
    pub survived: usize,
    pub safe_set_pct: f64,
    /// Trials that ended in an error of the stack rather than a verdict (counted as not survived).
    pub errors: usize,
    /// Wall time of the sweep (of a merge: of its longest shard), s.
    pub wall_s: f64,
    pub jobs: usize,
    /// In-place grid: the largest F such that every trial with force <= F survived, N.
    pub worst_case_all_direction_n: Option<f64>,
    /// MPC controllers: solves and failed solves over the trials that counted them
    /// (`mpc_counted_trials`: all of them, but for rows resumed from a file written before the
    /// count columns).
    pub mpc_solves: Option<u64>,
    pub mpc_failed_solves: Option<u64>,
    pub mpc_counted_trials: usize,
    /// Survival by push force, side the push came from, height above the CoM and walking speed.
    pub by_force_n: Vec<SliceSurvival>,
    pub by_side: Vec<SliceSurvival>,
    pub by_height_m: Vec<SliceSurvival>,
    pub by_vx_m_s: Vec<SliceSurvival>,
    /// A merge of shards: how many directories it read, and the trials of the selection none of
    /// them had (the summary then covers only the others).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub merged_shards: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub missing_trials: Option<Vec<String>>,
}

/// The trials of one value of a grid dimension (a force, a side, ...) and how many survived.
#[derive(Debug, Serialize, PartialEq)]
pub struct SliceSurvival {
    pub value: String,
    pub trials: usize,
    pub survived: usize,
}

/// `outcomes` grouped by `key` (a sort order and the value's text), in the key's order.
fn survival_by(outcomes: &[Outcome], key: impl Fn(&Outcome) -> (f64, String)) -> Vec<SliceSurvival> {
    group_sorted(outcomes, key)
        .into_iter()
        .map(|(value, group)| SliceSurvival {
            value,
            trials: group.len(),
            survived: group.iter().filter(|o| o.survived).count(),
        })
        .collect()
}

/// The items grouped by `key`'s text, the groups sorted by its number (then the text), so 100 N
/// comes after 90 N.
pub fn group_sorted<'a, T>(
    items: impl IntoIterator<Item = &'a T>,
    key: impl Fn(&T) -> (f64, String),
) -> Vec<(String, Vec<&'a T>)> {
    let mut groups: std::collections::BTreeMap<(i64, String), Vec<&'a T>> = Default::default();
    for item in items {
        let (order, value) = key(item);
        groups.entry(((order * 1000.0).round() as i64, value)).or_default().push(item);
    }
    groups.into_iter().map(|((_, value), group)| (value, group)).collect()
}

pub fn worst_case_all_direction(outcomes: &[Outcome]) -> f64 {
    let mut forces: Vec<f64> = outcomes.iter().map(|o| o.force_n).collect();
    forces.sort_by(f64::total_cmp);
    forces.dedup();
    let mut best = 0.0;
    for f in forces {
        if outcomes.iter().filter(|o| o.force_n <= f).all(|o| o.survived) {
            best = f;
        } else {
            break;
        }
    }
    best
}

/// The summary of a sweep's finished trials, whatever order they finished in (the slices are
/// sorted, the counts order-free): a sweep and the merge of its shards summarise alike.
pub fn summarize(manifest: &SweepManifest, outcomes: &[Outcome], wall_s: f64, jobs: usize) -> SweepSummary {
    let survived = outcomes.iter().filter(|o| o.survived).count();
    let mpc_totals = mpc_totals(outcomes);
    SweepSummary {
        grid: manifest.grid.clone(),
        only: manifest.only.clone(),
        shard: manifest.shard,
        controller: manifest.controller.clone(),
        config_file: manifest.config_file.clone(),
        commit: manifest.commit.clone(),
        trials: outcomes.len(),
        survived,
        safe_set_pct: if outcomes.is_empty() { 0.0 } else { 100.0 * survived as f64 / outcomes.len() as f64 },
        errors: outcomes.iter().filter(|o| o.error).count(),
        wall_s,
        jobs,
        worst_case_all_direction_n: (manifest.grid == "in-place").then(|| worst_case_all_direction(outcomes)),
        mpc_solves: mpc_totals.map(|t| t.0),
        mpc_failed_solves: mpc_totals.map(|t| t.1),
        mpc_counted_trials: mpc_totals.map_or(0, |t| t.2),
        by_force_n: survival_by(outcomes, |o| (o.force_n, format!("{}", o.force_n))),
        by_side: survival_by(outcomes, |o| (0.0, o.side.clone())),
        by_height_m: survival_by(outcomes, |o| (o.height_m, format!("{}", o.height_m))),
        by_vx_m_s: survival_by(outcomes, |o| (o.vx_m_s, format!("{}", o.vx_m_s))),
        merged_shards: None,
        missing_trials: None,
    }
}

/// One part of a sweep split N ways: the trials whose position in the selection (the grid's
/// stable order after `--only` and `--limit`) is `index` mod `count`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl Shard {
    /// `--shard SPEC` with `--shards N`: `K/N`; `slurm` (K from `SLURM_ARRAY_TASK_ID`, N from
    /// `--shards` or else `SLURM_ARRAY_TASK_COUNT`); `k8s` (K from `JOB_COMPLETION_INDEX`, N from
    /// `--shards`). `env` looks a variable up.
    pub fn resolve(spec: &str, shards: Option<usize>, env: impl Fn(&str) -> Option<String>) -> Result<Shard> {
        let var = |name: &str| -> Result<usize> {
            let value = env(name).with_context(|| format!("--shard {spec} reads {name}, which is not set"))?;
            value.trim().parse().with_context(|| format!("{name}={value:?} is not a shard index"))
        };
        let (index, count) = match spec {
            "slurm" => {
                let count = match shards {
                    Some(n) => n,
                    None => var("SLURM_ARRAY_TASK_COUNT")?,
                };
                (var("SLURM_ARRAY_TASK_ID")?, count)
            }
            "k8s" => {
                (var("JOB_COMPLETION_INDEX")?, shards.context("--shard k8s needs --shards N (the Job's completions)")?)
            }
            k_of_n => {
                let (k, n) = k_of_n
                    .split_once('/')
                    .with_context(|| format!("--shard {k_of_n:?}: expected K/N, slurm or k8s"))?;
                let parse = |x: &str| {
                    x.trim().parse::<usize>().with_context(|| format!("--shard {k_of_n:?}: {x:?} is not a number"))
                };
                let (k, n) = (parse(k)?, parse(n)?);
                if let Some(s) = shards {
                    anyhow::ensure!(s == n, "--shard {k_of_n} and --shards {s} disagree");
                }
                (k, n)
            }
        };
        anyhow::ensure!(
            count > 0 && index < count,
            "shard {index} of {count} does not exist: K runs from 0 to N-1 (a Slurm array is --array=0-{})",
            count.saturating_sub(1)
        );
        Ok(Shard { index, count })
    }

    pub fn keeps(&self, position: usize) -> bool {
        position % self.count == self.index
    }
}

/// The trials a sweep runs: the grid in its stable order, those matching `only`, the first `limit`
/// of them, and of those the shard's.
pub fn select_trials(
    grid_name: &str,
    only: Option<&str>,
    limit: Option<usize>,
    shard: Option<Shard>,
) -> Result<Vec<Trial>> {
    let mut trials = grid(grid_name)?;
    if let Some(pattern) = only {
        let re = regex::Regex::new(pattern).with_context(|| format!("--only {pattern:?}"))?;
        trials.retain(|t| re.is_match(&t.id));
        anyhow::ensure!(!trials.is_empty(), "--only {pattern:?} matches no trial of the {grid_name} grid");
    }
    if let Some(n) = limit {
        trials.truncate(n);
    }
    if let Some(shard) = shard {
        trials = trials.into_iter().enumerate().filter(|(i, _)| shard.keeps(*i)).map(|(_, t)| t).collect();
    }
    Ok(trials)
}

/// What a sweep directory holds, written as `sweep.json` before its first trial: a directory
/// resumes only the sweep it was started with, and shards merge only with shards of the same
/// sweep.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct SweepManifest {
    pub grid: String,
    pub controller: String,
    pub only: Option<String>,
    pub limit: Option<usize>,
    /// None: the whole selection (an unsharded sweep, or a merge).
    pub shard: Option<Shard>,
    /// The configuration file as given (paths differ between machines: `config_sha256` decides).
    pub config_file: Option<String>,
    /// SHA-256 of the effective configuration (the file with its overlays and defaults), as JSON.
    pub config_sha256: String,
    /// The checkout's `git rev-parse HEAD` (with `+dirty` for uncommitted changes to tracked
    /// files), else `BRACE_COMMIT` (set in the container images), else `unknown`.
    pub commit: String,
}

impl SweepManifest {
    /// The first field two manifests disagree on (the shard aside), with both values.
    pub fn differs_from(&self, other: &SweepManifest) -> Option<(&'static str, String, String)> {
        let pairs: [(&'static str, String, String); 6] = [
            ("grid", self.grid.clone(), other.grid.clone()),
            ("controller", self.controller.clone(), other.controller.clone()),
            ("only", format!("{:?}", self.only), format!("{:?}", other.only)),
            ("limit", format!("{:?}", self.limit), format!("{:?}", other.limit)),
            ("config", self.config_sha256.clone(), other.config_sha256.clone()),
            ("commit", self.commit.clone(), other.commit.clone()),
        ];
        pairs.into_iter().find(|(_, a, b)| a != b)
    }

    pub fn read(dir: &Path) -> Result<Option<SweepManifest>> {
        let path = dir.join(MANIFEST_FILE);
        match std::fs::read_to_string(&path) {
            Ok(text) => Ok(Some(serde_json::from_str(&text).with_context(|| format!("read {}", path.display()))?)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e).with_context(|| format!("read {}", path.display())),
        }
    }

    pub fn write(&self, dir: &Path) -> Result<()> {
        let path = dir.join(MANIFEST_FILE);
        std::fs::write(&path, serde_json::to_string_pretty(self)? + "\n")
            .with_context(|| format!("write {}", path.display()))
    }
}

pub const MANIFEST_FILE: &str = "sweep.json";

/// SHA-256 of the effective configuration (see [`SweepManifest::config_sha256`]).
pub fn config_sha256(config: &BraceConfig) -> String {
    use sha2::{Digest, Sha256};
    let json = serde_json::to_vec(config).expect("the configuration serialises");
    hex::encode(Sha256::digest(json))
}

/// The source a sweep runs (see [`SweepManifest::commit`]).
pub fn source_commit(root: &Path) -> String {
    let git = |args: &[&str]| {
        std::process::Command::new("git")
            .arg("-C")
            .arg(root)
            .args(args)
            .stderr(std::process::Stdio::null())
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    match git(&["rev-parse", "HEAD"]) {
        Some(head) if !head.is_empty() => {
            let dirty = git(&["status", "--porcelain", "--untracked-files=no"]).is_some_and(|s| !s.is_empty());
            if dirty { format!("{head}+dirty") } else { head }
        }
        _ => std::env::var("BRACE_COMMIT").ok().filter(|c| !c.is_empty()).unwrap_or_else(|| "unknown".into()),
    }
}

pub struct SweepOptions {
    pub root: PathBuf,
    pub config: BraceConfig,
    pub config_path: Option<PathBuf>,
    pub grid: String,
    pub controller: String,
    pub jobs: usize,
    pub out: PathBuf,
    /// A regular expression: only the trials whose id it matches.
    pub only: Option<String>,
    pub limit: Option<usize>,
    pub shard: Option<Shard>,
    /// Start and stop a stack for every trial instead of keeping one per job.
    pub fresh_stacks: bool,
}

impl SweepOptions {
    pub fn manifest(&self) -> SweepManifest {
        SweepManifest {
            grid: self.grid.clone(),
            controller: self.controller.clone(),
            only: self.only.clone(),
            limit: self.limit,
            shard: self.shard,
            config_file: self.config_path.as_ref().map(|p| p.display().to_string()),
            config_sha256: config_sha256(&self.config),
            commit: source_commit(&self.root),
        }
    }
}

fn fmt_duration(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    if s >= 3600 { format!("{}h{:02}m", s / 3600, (s % 3600) / 60) } else { format!("{}m{:02}s", s / 60, s % 60) }
}

/// Writes the manifest of a new sweep directory, or checks that an existing one holds this sweep.
fn claim_directory(out: &Path, manifest: &SweepManifest) -> Result<()> {
    match SweepManifest::read(out)? {
        None => manifest.write(out),
        Some(earlier) => {
            if let Some((field, was, now)) = earlier.differs_from(manifest) {
                anyhow::bail!(
                    "{} holds another sweep ({field} {was} there, {now} now): use another --out, or remove it",
                    out.display()
                );
            }
            anyhow::ensure!(
                earlier.shard == manifest.shard,
                "{} holds shard {} of this sweep, not {}: use another --out",
                out.display(),
                earlier.shard.map_or("all".into(), |s| s.to_string()),
                manifest.shard.map_or("all".into(), |s| s.to_string())
            );
            Ok(())
        }
    }
}

pub async fn sweep(opts: SweepOptions) -> Result<SweepSummary> {
    let trials = select_trials(&opts.grid, opts.only.as_deref(), opts.limit, opts.shard)?;
    let jobs = opts.jobs.max(1);
    std::fs::create_dir_all(opts.out.join("trials")).with_context(|| format!("create {}", opts.out.display()))?;
    let manifest = opts.manifest();
    claim_directory(&opts.out, &manifest)?;
    let csv_path = opts.out.join("trials.csv");
    let DoneTrials { outcomes: earlier, columns } = read_done_trials(&csv_path)?;
    let done_ids: HashSet<String> = earlier.iter().map(|o| o.id.clone()).collect();
    let mut csv = std::fs::OpenOptions::new().create(true).append(true).open(&csv_path)?;
    if earlier.is_empty() && std::fs::metadata(&csv_path)?.len() == 0 {
        writeln!(csv, "{}", csv_header())?;
    }
    // Rows go on in the file's own format, so an older sweep resumes as one table.
    let csv = &mut CsvFile { file: csv, columns };
    let todo: Vec<Trial> = trials.iter().filter(|t| !done_ids.contains(&t.id)).cloned().collect();
    let wanted: HashSet<&str> = trials.iter().map(|t| t.id.as_str()).collect();
    let mut outcomes: Vec<Outcome> = earlier.into_iter().filter(|o| wanted.contains(o.id.as_str())).collect();
    eprintln!(
        "brace sweep: grid {} controller {}{}: {} trials, {} already done, {} to run with {} jobs",
        opts.grid,
        opts.controller,
        opts.shard.map(|s| format!(" shard {s}")).unwrap_or_default(),
        trials.len(),
        trials.len() - todo.len(),
        todo.len(),
        jobs
    );
    let started = Instant::now();
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let spin_us = lockstep_spin_us(jobs, cores);
    let mut queue = std::collections::VecDeque::new();
    for trial in todo {
        let scenario = trial.scenario(&opts.controller);
        let file = opts.out.join("trials").join(format!("{}.toml", trial.id));
        std::fs::write(&file, brace_core::scenario::to_toml(&scenario))?;
        queue.push_back((trial, file, scenario));
    }
    let queue = Arc::new(std::sync::Mutex::new(queue));
    let uses_mpc = opts.controller.parse::<brace_core::Controller>()?.uses_mpc();
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<Finished>();
    let mut workers = tokio::task::JoinSet::new();
    for _ in 0..jobs {
        let (queue, tx) = (queue.clone(), tx.clone());
        let job = Job {
            root: opts.root.clone(),
            config: opts.config.clone(),
            config_path: opts.config_path.clone(),
            uses_mpc,
            spin_us,
            fresh_stacks: opts.fresh_stacks,
        };
        workers.spawn(async move { job.work(&queue, &tx).await });
    }
    drop(tx);
    while let Some(done) = rx.recv().await {
        record(done, csv, &mut outcomes, trials.len(), started)?;
    }
    while let Some(ended) = workers.join_next().await {
        ended?;
    }
    eprintln!();
    let summary = summarize(&manifest, &outcomes, started.elapsed().as_secs_f64(), jobs);
    std::fs::write(opts.out.join("summary.json"), serde_json::to_string_pretty(&summary)? + "\n")?;
    Ok(summary)
}

type Finished = (Trial, PathBuf, Result<runner::RunSummary>, f64);

/// One of a sweep's `jobs`: takes trials off the shared queue one at a time and runs each on its
/// warm stack (see [`runner::WarmStack`]), which it starts on its first trial and starts anew after
/// a trial that ended in an error (the simulator may be gone); `fresh_stacks` starts and stops a
/// stack for every trial instead.
struct Job {
    root: PathBuf,
    config: BraceConfig,
    config_path: Option<PathBuf>,
    uses_mpc: bool,
    spin_us: Option<f64>,
    fresh_stacks: bool,
}

type TrialQueue = std::sync::Mutex<std::collections::VecDeque<(Trial, PathBuf, msg::Scenario)>>;

impl Job {
    async fn work(self, queue: &TrialQueue, done: &tokio::sync::mpsc::UnboundedSender<Finished>) {
        let mut stack: Option<runner::WarmStack> = None;
        loop {
            let Some((trial, file, scenario)) = queue.lock().expect("the queue's lock").pop_front() else { break };
            let t0 = Instant::now();
            let result = self.run(&mut stack, scenario).await;
            // After an error the simulator may be gone: the next trial starts a stack of its own.
            if (result.is_err() || self.fresh_stacks)
                && let Some(s) = stack.take()
            {
                s.close().await;
            }
            if done.send((trial, file, result, t0.elapsed().as_secs_f64())).is_err() {
                break; // the sweep stopped listening
            }
        }
        if let Some(s) = stack {
            s.close().await;
        }
    }

    async fn run(&self, stack: &mut Option<runner::WarmStack>, scenario: msg::Scenario) -> Result<runner::RunSummary> {
        if stack.is_none() {
            let started = runner::WarmStack::start(
                &self.root,
                self.config.clone(),
                self.config_path.as_deref(),
                self.uses_mpc,
                true,
                self.spin_us,
            )
            .await?;
            *stack = Some(started);
        }
        stack.as_mut().expect("started above").run(scenario).await
    }
}

/// `trials.csv` open for appending, with the first `columns` of [`CSV_COLUMNS`] its header has.
struct CsvFile {
    file: std::fs::File,
    columns: usize,
}

/// A finished trial's fields, one per [`CSV_COLUMNS`] entry.
fn csv_fields(t: &Trial, file: &Path, result: &Result<runner::RunSummary>, wall: f64) -> Vec<String> {
    let opt = |x: Option<f64>| x.map(|x| x.to_string()).unwrap_or_default();
    let count = |x: Option<u64>| x.map(|x| x.to_string()).unwrap_or_default();
    let trial = [
        t.id.clone(),
        t.force_n.to_string(),
        t.side.clone(),
        t.direction_deg.to_string(),
        t.height_m.to_string(),
        t.vx_m_s.to_string(),
        t.push_t_s.to_string(),
        t.phase.to_string(),
        t.walls.to_string(),
    ];
    let verdict: [String; 14] = match result {
        Ok(s) => {
            let failure = s
                .failure
                .map(|f| serde_json::to_value(f).ok().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_default());
            let (solves, failed) = s.mpc_solves.zip(s.mpc_failed_solves).unzip();
            [
                (!s.fell).to_string(),
                failure.unwrap_or_default(),
                opt(s.t_fail_s),
                s.max_abs_roll_rad.to_string(),
                s.max_abs_pitch_rad.to_string(),
                s.max_com_drop_m.to_string(),
                s.hand_contact_s.to_string(),
                format!("{wall:.3}"),
                s.rtf.to_string(),
                String::new(),
                file.display().to_string(),
                count(solves),
                count(failed),
                s.trajectory_sha256.clone(),
            ]
        }
        Err(e) => {
            let nan = f64::NAN.to_string();
            let error = format!("{e:#}").replace([',', '\n', '"'], ";");
            let e = String::new();
            [
                "false".into(),
                e.clone(),
                e.clone(),
                nan.clone(),
                nan.clone(),
                nan.clone(),
                nan.clone(),
                format!("{wall:.3}"),
                nan,
                error,
                file.display().to_string(),
                e.clone(),
                e.clone(),
                e,
            ]
        }
    };
    trial.into_iter().chain(verdict).collect()
}

fn record(
    done: Finished,
    csv: &mut CsvFile,
    outcomes: &mut Vec<Outcome>,
    total: usize,
    started: Instant,
) -> Result<()> {
    let (t, file, result, wall) = done;
    let fields = csv_fields(&t, &file, &result, wall);
    debug_assert_eq!(fields.len(), CSV_COLUMNS.len());
    writeln!(csv.file, "{}", fields[..csv.columns].join(","))?;
    csv.file.flush()?;
    let error = column(&fields, "error");
    if !error.is_empty() {
        eprintln!("\rbrace sweep: trial {} failed to run: {error}", t.id);
    }
    let count = |name: &str| column(&fields, name).parse::<u64>().ok();
    outcomes.push(Outcome {
        id: t.id,
        force_n: t.force_n,
        side: t.side,
        height_m: t.height_m,
        vx_m_s: t.vx_m_s,
        survived: column(&fields, "survived") == "true",
        failure: column(&fields, "failure").to_string(),
        error: !error.is_empty(),
        mpc_counts: count("mpc_solves").zip(count("mpc_failed_solves")),
        trajectory_sha256: Some(column(&fields, "trajectory_sha256").to_string()).filter(|h| !h.is_empty()),
    });
    let n = outcomes.len();
    let elapsed = started.elapsed().as_secs_f64();
    let rate = elapsed / n.max(1) as f64;
    let bar_len = 30;
    let filled = bar_len * n / total.max(1);
    eprint!(
        "\r[{}{}] {n}/{total} {:5.1}%  survived {}  elapsed {}  ETA {}   ",
        "#".repeat(filled),
        "-".repeat(bar_len - filled),
        100.0 * n as f64 / total.max(1) as f64,
        outcomes.iter().filter(|o| o.survived).count(),
        fmt_duration(elapsed),
        fmt_duration(rate * (total - n) as f64)
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grids_have_the_papers_sizes_and_unique_ids() {
        assert_eq!(paper_grid().len(), 1440);
        assert_eq!(in_place_grid().len(), 384);
        assert!(smoke_grid().len() <= 16);
        assert_eq!(corridor_push_grid().len(), 18);
        assert_eq!(corridor_late_grid().len(), 18);
        assert_eq!(beyond_grid().len(), 270);
        assert_eq!(open_grid().len(), 180);
        for g in [paper_grid(), beyond_grid(), open_grid(), in_place_grid(), corridor_push_grid(), corridor_late_grid()]
        {
            let ids: HashSet<_> = g.iter().map(|t| t.id.clone()).collect();
            assert_eq!(ids.len(), g.len());
            assert!(g.iter().all(|t| t.push_t_s + PUSH_DURATION_S + 2.8 <= t.duration_s + 1e-9));
        }
        let late = corridor_late_grid();
        assert!(late.iter().all(|t| t.duration_s == LATE_TRIAL_DURATION_S && t.walls && t.vx_m_s == 0.5));
        assert_eq!(late[0].scenario("srb-mpc-hlip").duration_s, LATE_TRIAL_DURATION_S);
        assert!(corridor_push_grid().iter().all(|t| t.duration_s == TRIAL_DURATION_S));
        let p = paper_grid();
        let s = p[0].scenario("hlip");
        assert_eq!(s.walls.len(), 2);
        assert_eq!(s.pushes[0].push.clone().unwrap().duration_s, 0.2);
    }

    #[test]
    fn lateral_grids_name_their_trials_as_documented() {
        let ids = |g: Vec<Trial>| g.into_iter().map(|t| t.id).collect::<Vec<_>>();
        let paper = ids(paper_grid());
        assert_eq!(paper[0], "paper-f30-left-h0.1-v0.0-t2.0");
        assert!(paper.contains(&"paper-f100-right-h0.5-v0.5-t3.0".to_string()));
        assert!(paper.contains(&"paper-f60-left-h0.3-v0.3-t2.5".to_string()));
        let beyond = ids(beyond_grid());
        assert_eq!(beyond[0], "beyond-f120-left-h0.1-v0.0-t2.0");
        assert!(beyond.contains(&"beyond-f200-right-h0.5-v0.25-t3.0".to_string()));
        let open = open_grid();
        assert_eq!(open[0].id, "open-f20-left-h0.0-v0.0-t2.0");
        assert!(open.iter().all(|t| !t.walls && t.scenario("hlip").walls.is_empty()));
        assert!(beyond_grid().iter().all(|t| t.walls && t.duration_s == TRIAL_DURATION_S));
        // Both sides of every other combination.
        for g in [paper_grid(), beyond_grid(), open_grid()] {
            let left = g.iter().filter(|t| t.side == "left" && t.direction_deg == -90.0).count();
            assert_eq!(2 * left, g.len());
        }
    }

    #[test]
    fn the_simulator_polls_only_where_every_trial_has_two_cores() {
        assert_eq!(lockstep_spin_us(1, 2), None);
        assert_eq!(lockstep_spin_us(2, 2), Some(0.0));
        assert_eq!(lockstep_spin_us(2, 4), None);
        assert_eq!(lockstep_spin_us(3, 4), Some(0.0));
    }

    #[test]
    fn worst_case_is_the_largest_force_below_every_failure() {
        let o = |f: f64, ok: bool| Outcome {
            id: String::new(),
            force_n: f,
            side: String::new(),
            height_m: 0.0,
            vx_m_s: 0.0,
            survived: ok,
            failure: String::new(),
            error: false,
            mpc_counts: None,
            trajectory_sha256: None,
        };
        assert_eq!(worst_case_all_direction(&[o(5.0, true), o(10.0, true), o(15.0, false), o(20.0, true)]), 10.0);
        assert_eq!(worst_case_all_direction(&[o(5.0, false), o(10.0, true)]), 0.0);
        assert_eq!(worst_case_all_direction(&[o(5.0, true), o(10.0, true)]), 10.0);
        let by_force =
            survival_by(&[o(100.0, true), o(20.0, false), o(100.0, false)], |o| (o.force_n, o.force_n.to_string()));
        let slice = |value: &str, trials, survived| SliceSurvival { value: value.into(), trials, survived };
        assert_eq!(by_force, [slice("20", 1, 0), slice("100", 2, 1)], "numeric order");
    }

    #[test]
    fn solve_counts_are_read_back_so_a_resumed_sweep_totals_every_trial() {
        let dir = std::env::temp_dir().join(format!("brace-sweep-counts-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("trials.csv");
        let row =
            |id: &str, tail: &str| format!("{id},30,left,-90,0.1,0.2,2,0,true,true,,,0,0,0,0,1,1,,x.toml{tail}\n");
        // Two MPC trials and one without the MPC (hlip: empty counts), then a row cut short.
        let text = format!(
            "{}\n{}{}{}paper-cut,30",
            csv_header(),
            row("a", ",1500,0,ab12"),
            row("b", ",1490,2,cd34"),
            row("c", ",,,ef56")
        );
        std::fs::write(&path, text).unwrap();
        let done = read_done_trials(&path).unwrap();
        assert_eq!(done.columns, CSV_COLUMNS.len());
        let counts: Vec<_> = done.outcomes.iter().map(|o| o.mpc_counts).collect();
        assert_eq!(counts, [Some((1500, 0)), Some((1490, 2)), None]);
        assert_eq!(mpc_totals(&done.outcomes), Some((2990, 2, 2)));
        let (_, rows) = read_rows(&path).unwrap();
        assert_eq!(column(&rows[1], "trajectory_sha256"), "cd34");
        // Files from before the count columns, and from before the hash, still read (and resume in
        // their own format).
        let before_counts = CSV_COLUMNS[..REQUIRED_COLUMNS].join(",");
        std::fs::write(&path, format!("{before_counts}\n{}", row("a", ""))).unwrap();
        let done = read_done_trials(&path).unwrap();
        assert!(done.columns == REQUIRED_COLUMNS && done.outcomes.len() == 1 && done.outcomes[0].mpc_counts.is_none());
        assert_eq!(mpc_totals(&done.outcomes), None);
        let before_hash = CSV_COLUMNS[..REQUIRED_COLUMNS + 2].join(",");
        std::fs::write(&path, format!("{before_hash}\n{}", row("a", ",7,0"))).unwrap();
        let done = read_done_trials(&path).unwrap();
        assert_eq!((done.columns, done.outcomes[0].mpc_counts), (REQUIRED_COLUMNS + 2, Some((7, 0))));
        std::fs::write(&path, "id,force,something\n").unwrap();
        assert!(read_done_trials(&path).is_err(), "a foreign header is refused");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn shards_split_the_selection_into_disjoint_parts_that_cover_it() {
        let whole = select_trials("paper", Some("v0\\.[45]-"), None, None).unwrap();
        for n in [1, 2, 3, 7] {
            let mut seen = Vec::new();
            for k in 0..n {
                let part =
                    select_trials("paper", Some("v0\\.[45]-"), None, Some(Shard { index: k, count: n })).unwrap();
                assert!(part.len().abs_diff(whole.len() / n) <= 1, "shards are balanced");
                seen.extend(part.into_iter().map(|t| t.id));
            }
            let mut ids: Vec<_> = whole.iter().map(|t| t.id.clone()).collect();
            assert_eq!(seen.len(), ids.len(), "no trial in two shards");
            seen.sort();
            ids.sort();
            assert_eq!(seen, ids, "every trial in one shard");
        }
        // Shard K of N holds positions K, K+N, ... of the selection.
        let second = select_trials("smoke", None, None, Some(Shard { index: 1, count: 3 })).unwrap();
        let smoke = smoke_grid();
        assert_eq!(
            second.iter().map(|t| &t.id).collect::<Vec<_>>(),
            [&smoke[1].id, &smoke[4].id, &smoke[7].id, &smoke[10].id]
        );
    }

    #[test]
    fn a_shard_is_read_from_its_flag_or_the_cluster_s_environment() {
        let none = |_: &str| None;
        assert_eq!(Shard::resolve("2/5", None, none).unwrap(), Shard { index: 2, count: 5 });
        assert!(Shard::resolve("5/5", None, none).is_err());
        assert!(Shard::resolve("0/0", None, none).is_err());
        assert!(Shard::resolve("1/3", Some(4), none).is_err(), "--shards must agree with N");
        assert!(Shard::resolve("two", None, none).is_err());
        let slurm = |name: &str| match name {
            "SLURM_ARRAY_TASK_ID" => Some("2".to_string()),
            "SLURM_ARRAY_TASK_COUNT" => Some("3".to_string()),
            _ => None,
        };
        assert_eq!(Shard::resolve("slurm", None, slurm).unwrap(), Shard { index: 2, count: 3 });
        assert_eq!(Shard::resolve("slurm", Some(8), slurm).unwrap(), Shard { index: 2, count: 8 });
        let err = Shard::resolve("slurm", None, none).unwrap_err().to_string();
        assert!(err.contains("SLURM_ARRAY_TASK_COUNT") || err.contains("SLURM_ARRAY_TASK_ID"), "{err}");
        let k8s = |name: &str| (name == "JOB_COMPLETION_INDEX").then(|| "3".to_string());
        assert_eq!(Shard::resolve("k8s", Some(4), k8s).unwrap(), Shard { index: 3, count: 4 });
        assert!(Shard::resolve("k8s", None, k8s).is_err(), "k8s needs --shards");
        assert!(Shard::resolve("k8s", Some(3), k8s).is_err(), "index 3 of 3");
    }

    #[test]
    fn a_directory_resumes_only_the_sweep_it_was_started_with() {
        let dir = std::env::temp_dir().join(format!("brace-sweep-manifest-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let manifest = SweepManifest {
            grid: "smoke".into(),
            controller: "hlip".into(),
            only: None,
            limit: None,
            shard: Some(Shard { index: 0, count: 2 }),
            config_file: Some("config/brace.toml".into()),
            config_sha256: config_sha256(&BraceConfig::default()),
            commit: "abc".into(),
        };
        claim_directory(&dir, &manifest).unwrap();
        claim_directory(&dir, &manifest).unwrap();
        let moved = SweepManifest { config_file: Some("/elsewhere/brace.toml".into()), ..manifest.clone() };
        claim_directory(&dir, &moved).expect("the same configuration from another path");
        let other = SweepManifest { commit: "def".into(), ..manifest.clone() };
        let err = claim_directory(&dir, &other).unwrap_err().to_string();
        assert!(err.contains("commit abc there, def now"), "{err}");
        let other = SweepManifest { shard: Some(Shard { index: 1, count: 2 }), ..manifest.clone() };
        assert!(claim_directory(&dir, &other).unwrap_err().to_string().contains("shard 0/2"));
        let mut config = BraceConfig::default();
        config.run.tracking_settle_s += 1.0;
        let other = SweepManifest { config_sha256: config_sha256(&config), ..manifest };
        assert!(claim_directory(&dir, &other).unwrap_err().to_string().contains("config"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
