//! `brace bench mpc`: the SRB-MPC's build + solve time on recorded states of a pushed walk, in three
//! cases (double support, single support as planned, a hand on a wall), per formulation.
//!
//! The recording is a lockstep `walk` at 0.3 m/s with the `hlip` controller, pushed sideways (60 N at
//! 0.3 m above the CoM for 0.2 s at 2.0 s), so the states include the push and the recovery steps.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result};
use brace_core::RobotModel;
use brace_core::config::BraceConfig;
use brace_core::msg;
use brace_mpc::{Formulation, HandContact, Mpc, MpcConfig, ProblemBuilder};
use nalgebra::Vector3;
use serde_json::{Value, json};

use crate::runner;

pub struct BenchOptions {
    pub root: PathBuf,
    pub config: BraceConfig,
    pub config_path: Option<PathBuf>,
    pub states: Option<PathBuf>,
    pub formulations: Vec<Formulation>,
    pub every: usize,
    pub dump_qp: Option<PathBuf>,
    pub dump_count: usize,
    pub no_time_limit: bool,
}

/// The pushed walk the benchmark records.
pub fn pushed_walk(root: &Path) -> Result<msg::Scenario> {
    let (mut scenario, _) = brace_core::scenario::load(root, "walk")?;
    runner::apply_overrides(&mut scenario, Some("hlip".into()), Some(4.0), None, Some([0.3, 0.0, 0.0]))?;
    scenario.pushes.push(msg::ScheduledPush {
        t_s: 2.0,
        push: Some(msg::PushCommand {
            id: "bench".into(),
            force_world_n: Some(msg::Vec3 { x: 0.0, y: 60.0, z: 0.0 }),
            height_above_com_m: 0.3,
            duration_s: 0.2,
        }),
    });
    Ok(scenario)
}

use crate::stats::percentile;

#[derive(Clone, Copy, PartialEq)]
enum Case {
    DoubleSupport,
    SingleSupport,
    HandContact,
}

impl Case {
    fn name(self) -> &'static str {
        match self {
            Case::DoubleSupport => "double_support",
            Case::SingleSupport => "single_support",
            Case::HandContact => "hand_contact",
        }
    }
}

pub async fn run(opts: BenchOptions) -> Result<Value> {
    let model = Arc::new(RobotModel::from_file(opts.root.join(brace_core::model::DEFAULT_MODEL_PATH))?);
    let recording = match &opts.states {
        Some(p) => p.clone(),
        None => {
            let path = std::env::temp_dir().join(format!("brace-bench-mpc-{}.rec", std::process::id()));
            let summary = runner::run(runner::RunOptions {
                root: opts.root.clone(),
                config: opts.config.clone(),
                config_path: opts.config_path.clone(),
                scenario: pushed_walk(&opts.root)?,
                quiet_sim: true,
                truth_csv: None,
                record: Some(path.clone()),
                record_keys: Vec::new(),
                sim_lockstep_spin_us: None,
            })
            .await
            .context("recording the pushed walk")?;
            eprintln!("brace bench mpc: recorded a pushed walk (fell: {})", summary.fell);
            path
        }
    };
    let ticks = runner::read_recording(&recording)?;
    if opts.states.is_none() {
        let _ = std::fs::remove_file(&recording);
    }
    let ticks: Vec<_> = ticks.into_iter().filter(|t| t.plan.is_some()).step_by(opts.every.max(1)).collect();
    anyhow::ensure!(!ticks.is_empty(), "the recording has no ticks with a step plan");
    let mpc_config = opts.config.mpc.clone();
    let mut cases = serde_json::Map::new();
    for &formulation in &opts.formulations {
        let fname = match formulation {
            Formulation::Sparse => "sparse",
            Formulation::Condensed => "condensed",
            Formulation::Auto => "auto",
        };
        let mut per_case = serde_json::Map::new();
        for case in [Case::DoubleSupport, Case::SingleSupport, Case::HandContact] {
            let hands = usize::from(case == Case::HandContact);
            let mut mpc = Mpc::new(mpc_config.clone(), formulation, hands).map_err(anyhow::Error::msg)?;
            mpc.deterministic = opts.no_time_limit;
            let mut builder = ProblemBuilder::new(model.clone(), mpc_config.clone())?;
            let (mut times, mut iters, mut failed) = (Vec::new(), Vec::new(), 0u64);
            let mut solver_times = Vec::new();
            let mut failures: std::collections::BTreeMap<String, u64> = Default::default();
            for (i, t) in ticks.iter().enumerate() {
                let state = t.state.as_ref().expect("recorded");
                let mut plan = t.plan.clone().expect("filtered");
                if case == Case::DoubleSupport {
                    plan.schedule.clear(); // both feet where they are over the whole horizon
                }
                let com = state.com_position_world_m.unwrap_or_default();
                // The left wall of the default corridor (y = +0.5), at shoulder height.
                let hand =
                    HandContact { point_world_m: Vector3::new(com.x, 0.5, com.z + 0.25), normal_world: -Vector3::y() };
                let hand_slots = if hands > 0 { vec![Some(hand)] } else { vec![] };
                let started = std::time::Instant::now();
                let result = builder.build(state, &plan, &hand_slots).map_err(anyhow::Error::from).and_then(|p| {
                    if let Some(dir) = &opts.dump_qp
                        && i < opts.dump_count
                    {
                        let r = mpc.solve(&p).map_err(anyhow::Error::from);
                        dump(dir, &format!("{fname}_{}", case.name()), i, &mpc, &mpc_config)?;
                        return r;
                    }
                    mpc.solve(&p).map_err(anyhow::Error::from)
                });
                let us = started.elapsed().as_secs_f64() * 1e6;
                match result {
                    Ok(sol) => {
                        times.push(us);
                        iters.push(sol.iterations as f64);
                        solver_times.push(sol.solver_us);
                    }
                    Err(e) => {
                        failed += 1;
                        let kind = format!("{e:#}");
                        let kind = kind.split(" after ").next().unwrap_or("").to_string();
                        *failures.entry(kind).or_default() += 1;
                    }
                }
            }
            times.sort_by(f64::total_cmp);
            iters.sort_by(f64::total_cmp);
            solver_times.sort_by(f64::total_cmp);
            let (vars, rows) = mpc.size();
            per_case.insert(
                case.name().into(),
                json!({
                    "p50_us": percentile(&times, 0.5),
                    "p99_us": percentile(&times, 0.99),
                    "max_us": times.last().copied().unwrap_or(f64::NAN),
                    "iters_p50": percentile(&iters, 0.5),
                    // Where the time goes: Clarabel's solve alone; the rest is building the problem.
                    "solver_p50_us": percentile(&solver_times, 0.5),
                    "solves": times.len() as u64 + failed,
                    "failed": failed,
                    "failures": failures,
                    "variables": vars,
                    "constraints": rows,
                    // Contact patterns met (one Clarabel set-up each) and the solvers kept.
                    "setups": mpc.setups,
                    "patterns": mpc.cached_patterns(),
                }),
            );
        }
        cases.insert(fname.into(), Value::Object(per_case));
    }
    Ok(json!({
        "horizon": mpc_config.horizon,
        "dt_s": mpc_config.dt_s,
        "states": ticks.len(),
        "max_patterns": brace_mpc::qp::MAX_PATTERNS,
        "formulations": cases,
    }))
}

/// One QP as JSON: P (dense, full), q, A (dense), b, the number of equality rows; and the solution.
fn dump(dir: &Path, case: &str, i: usize, mpc: &Mpc, _config: &MpcConfig) -> Result<()> {
    std::fs::create_dir_all(dir)?;
    let (p, q, a, b, n_eq) = mpc.last_qp();
    let rows = |m: &nalgebra::DMatrix<f64>| -> Vec<Vec<f64>> {
        (0..m.nrows()).map(|r| m.row(r).iter().copied().collect()).collect()
    };
    let x = mpc.last_solution().unwrap_or_default();
    let v = json!({"P": rows(&p), "q": q, "A": rows(&a), "b": b, "n_eq": n_eq, "x": x});
    let path = dir.join(format!("{case}_{i:03}.json"));
    std::fs::write(&path, serde_json::to_vec(&v)?).with_context(|| format!("write {}", path.display()))
}
