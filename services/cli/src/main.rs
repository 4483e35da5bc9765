//! `brace`: the command line of the brace stack. See `brace --help`.

mod bench_gateway;
mod bench_mpc;
mod bench_perception;
mod compare;
mod evaluate;
mod graph;
mod kinematics_cmd;
mod launcher;
mod recording;
mod replay;
mod replay_frames;
mod runner;
mod soak;
mod stats;
mod sweep;
mod sweep_merge;
mod up;

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::{Context, Result};
use brace_core::config::{BraceConfig, documented_toml};
use brace_core::keys::Keys;
use brace_core::node::{Role, open_session};
use brace_core::{Kinematics, RobotModel};
use clap::{Parser, Subcommand};
use serde_json::json;

#[derive(Parser)]
#[command(name = "brace", version, about = "brace: humanoid push recovery with SRB-MPC + HLIP and wall bracing")]
struct Cli {
    /// Configuration file (default: BRACE_CONFIG, else config/brace.toml).
    #[arg(long, global = true)]
    config: Option<PathBuf>,
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Simulator in real time, every service, on loopback; Ctrl-C stops everything.
    Up {
        /// Port of the gateway and dashboard (default gateway.port, 8080; 0 picks a free one).
        #[arg(long)]
        port: Option<u16>,
        /// Scenario to start in (name in scenarios/ or a file).
        #[arg(long, default_value = "stand")]
        scenario: String,
        #[arg(long)]
        controller: Option<String>,
        /// Do not start the 3D view (viser).
        #[arg(long)]
        no_viewer: bool,
        /// Leave these services (estimator, stepping, mpc, perception, control) to `brace service
        /// NAME` processes of their own, started apart (to debug, restart or kill one alone).
        #[arg(long, num_args = 1.., value_delimiter = ',')]
        external: Vec<String>,
    },
    /// One lockstep run of a scenario, evaluated from ground truth.
    Run(RunArgs),
    /// Many lockstep trials (a push grid) in parallel private stacks: trials.csv, summary.json, figures.
    Sweep(SweepArgs),
    /// Sweeps side by side on the trials they share: safe set, by force, side, height and speed,
    /// failure kinds, and the trials one survived and another did not.
    Compare {
        /// Two or more sweep output directories (each with a trials.csv).
        #[arg(required = true, num_args = 2..)]
        dirs: Vec<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// The robot model read from the MJCF.
    Model {
        #[arg(long)]
        json: bool,
    },
    /// The configuration in force (the defaults, `--config FILE` and its `extends` chain, and the
    /// BRACE_ZENOH_* environment): every key with its doc, its range and its value, as TOML, or as
    /// JSON.
    Config {
        #[arg(long)]
        json: bool,
        /// The built-in defaults instead (config/brace.toml is this output).
        #[arg(long)]
        defaults: bool,
    },
    /// The service graph (services/graph.toml): every node, the keys it reads, writes, serves and
    /// queries, and when a stack runs it.
    Graph {
        /// One JSON object: every node with its full key expressions.
        #[arg(long, conflicts_with_all = ["mermaid", "compose"])]
        json: bool,
        /// A Mermaid flowchart (the README's diagram).
        #[arg(long, conflicts_with = "compose")]
        mermaid: bool,
        /// docker/compose.yaml, generated from the graph.
        #[arg(long)]
        compose: bool,
    },
    /// Run one service as its own process, connected to the configured endpoint.
    Service {
        /// One of: estimator, stepping, mpc, perception, control, gateway.
        name: String,
        #[arg(long, default_value = "stand")]
        controller: String,
    },
    /// Drive a running stack over REST for a while, as a busy user would (pushes every 3-8 s drawn
    /// from the seed, velocity changes, a reset after each fall, requests it must refuse), and
    /// report falls, API errors, deadline misses, memory and restarts. Exit status 1 on any 5xx or
    /// a bad request accepted.
    Soak {
        #[arg(long)]
        minutes: f64,
        /// The gateway (default http://127.0.0.1:PORT, PORT from BRACE_GATEWAY_PORT or gateway.port).
        #[arg(long)]
        url: Option<String>,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long)]
        json: bool,
    },
    /// A Zenoh router on the configured endpoint (multicast scouting off), until SIGINT or SIGTERM:
    /// the hub of a deployment whose processes connect in client mode (the containers').
    Router,
    /// Whether services are alive (their Zenoh liveliness tokens), asked in client mode through the
    /// configured endpoint: exit status 0 when every NAME is (with no NAME, when the endpoint
    /// answers). The containers' healthcheck.
    Alive {
        /// Services (graph nodes: sim, estimator, ..., gateway, viewer).
        names: Vec<String>,
        /// How long to wait for the tokens, s.
        #[arg(long, default_value_t = 2.0)]
        timeout: f64,
        #[arg(long)]
        json: bool,
    },
    /// Record a running stack's pub/sub traffic (`brace up`, containers, any peer on the configured
    /// endpoint) to an MCAP file, until --duration, SIGINT or SIGTERM (each finishes the file).
    Record {
        /// The MCAP file to write.
        #[arg(long)]
        out: PathBuf,
        /// Key expressions to record (default: every key of the robot, brace/<robot_id>/**); one
        /// not starting with "brace/" is taken under brace/<robot_id>/ (sim/*, control/joint_cmd).
        #[arg(long, num_args = 1..)]
        keys: Vec<String>,
        /// Stop after this many seconds of wall time.
        #[arg(long)]
        duration: Option<f64>,
        /// Print the recording's figures as one JSON object on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Replay a recording's inputs of one node (alone, on a private session, tick by tick in
    /// lockstep) and compare its outputs with the recorded ones. Exit status 0 only with no
    /// mismatch.
    Replay {
        /// An MCAP file written by `brace run --record F.mcap` or `brace record`.
        recording: PathBuf,
        /// The node: estimator, stepping, mpc, perception or control; or gateway, whose telemetry
        /// frames (in a recording of a live stack) are rebuilt from the messages they name.
        #[arg(long, required_unless_present = "to_stack", conflicts_with = "to_stack")]
        node: Option<String>,
        /// Play the whole recording onto the configured endpoint instead (for the dashboard and
        /// the 3D view), marked as a replay.
        #[arg(long)]
        to_stack: bool,
        /// With --to-stack: this many times the recorded simulated time.
        #[arg(long, default_value_t = 1.0, requires = "to_stack")]
        speed: f64,
        /// Replay up to this tick (inclusive).
        #[arg(long)]
        until_tick: Option<u64>,
        /// Floating-point fields may differ by this much (absolute); 0 (default): bit-identical.
        #[arg(long, default_value_t = 0.0)]
        tolerance: f64,
        /// Print the report as one JSON object on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Benchmarks that print figures.
    Bench {
        #[command(subcommand)]
        which: BenchCmd,
    },
    /// Kinematics of given configurations as JSON (used by the MuJoCo comparison test).
    #[command(hide = true)]
    Kinematics {
        /// JSON file: {"qpos": [[...], ...], "sites": [...], "bodies": [...]}.
        #[arg(long)]
        input: PathBuf,
    },
}

#[derive(clap::Args)]
struct RunArgs {
    /// Scenario name (scenarios/NAME.toml) or path to a scenario file.
    #[arg(long)]
    scenario: String,
    #[arg(long)]
    controller: Option<String>,
    /// Simulated seconds (overrides the scenario's duration).
    #[arg(long)]
    duration: Option<f64>,
    #[arg(long)]
    seed: Option<u64>,
    /// Constant velocity command; replaces the scenario's command schedule.
    #[arg(long, allow_negative_numbers = true)]
    vx: Option<f64>,
    #[arg(long, allow_negative_numbers = true)]
    vy: Option<f64>,
    #[arg(long, allow_negative_numbers = true)]
    wz: Option<f64>,
    /// Print one JSON object on stdout.
    #[arg(long)]
    json: bool,
    /// Show the simulator's log.
    #[arg(long)]
    verbose: bool,
    /// Write the ground-truth trajectory as CSV (one row per control tick).
    #[arg(long)]
    truth_csv: Option<PathBuf>,
    /// Record the run: F.mcap gets every message on every key, truth included and marked as such
    /// (MCAP, protobuf schemas embedded); any other path each tick's estimate, step plan, MPC answer,
    /// recovery state and joint command (length-delimited RecordedTick messages).
    #[arg(long)]
    record: Option<PathBuf>,
    /// With --record F.mcap: record only these key expressions (default: every key, brace/<run's
    /// robot id>/**); one not starting with "brace/" is taken under the run's robot id
    /// (estimator/state, sim/*).
    #[arg(long, num_args = 1.., requires = "record")]
    record_keys: Vec<String>,
    /// Run the scenario's mirror image about the x-z plane (walls swap sides; the y components of
    /// pushes and commands and the yaw rate flip) with the gait starting on the other foot.
    #[arg(long)]
    mirror: bool,
}

#[derive(clap::Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
struct SweepArgs {
    #[command(subcommand)]
    action: Option<SweepCmd>,
    /// paper (1440 trials) | beyond (270, 120-200 N) | open (180, no walls) | in-place (384) | smoke (12) |
    /// corridor-push (18) | corridor-late (18, 8 s trials).
    #[arg(long, required = true)]
    grid: Option<String>,
    /// A controller, or several separated by commas (hlip,srb-mpc-hlip): each then sweeps the
    /// same trials into OUT/CONTROLLER/, and OUT/comparison.json puts them side by side.
    #[arg(long, default_value = "hlip")]
    controller: String,
    #[arg(long, default_value_t = 2)]
    jobs: usize,
    /// Output directory (a rerun with the same one resumes).
    #[arg(long, required_unless_present = "list")]
    out: Option<PathBuf>,
    /// Run only the trials whose id matches this regular expression (ids look like
    /// paper-f30-left-h0.1-v0.0-t2.0; e.g. --only 'v0\.[45]-' for the two fastest speeds), before --limit.
    #[arg(long)]
    only: Option<String>,
    /// Run only the first N trials of the grid.
    #[arg(long)]
    limit: Option<usize>,
    /// Run one part of the sweep: K/N (the trials at positions K, K+N, K+2N, ... of the selection,
    /// K from 0), slurm (K from SLURM_ARRAY_TASK_ID, N from --shards or SLURM_ARRAY_TASK_COUNT) or
    /// k8s (K from JOB_COMPLETION_INDEX, N from --shards). `brace sweep merge` joins the parts.
    #[arg(long)]
    shard: Option<String>,
    /// The number of shards, for --shard k8s (and to override Slurm's array size).
    #[arg(long)]
    shards: Option<usize>,
    /// Print the ids of the trials this sweep (or shard) would run, one a line, and run none.
    #[arg(long)]
    list: bool,
    /// Skip the figures.
    #[arg(long)]
    no_plots: bool,
    /// Start a new stack (simulator process, session) for every trial instead of keeping one warm
    /// per job and resetting it between trials; the trials compute the same either way.
    #[arg(long)]
    fresh_stacks: bool,
}

#[derive(Subcommand)]
enum SweepCmd {
    /// Join the shard directories of one sweep into the directory the sweep unsharded writes:
    /// trials.csv, summary.json, figures. Exits 1 (after writing) when trials are missing.
    Merge {
        /// The merged sweep's directory.
        #[arg(long)]
        out: PathBuf,
        /// The shards' directories, in any order.
        #[arg(required = true)]
        shard_dirs: Vec<PathBuf>,
        /// Skip the figures.
        #[arg(long)]
        no_plots: bool,
    },
}

#[derive(Subcommand)]
enum BenchCmd {
    /// Walls from the LiDAR against the scene's truth (lockstep, standing): the corridor, walls turned
    /// and leaned by 10 degrees, and 10 % of the beams dropped.
    Perception {
        #[arg(long)]
        json: bool,
        /// Simulated seconds per case.
        #[arg(long, default_value_t = 2.0)]
        duration: f64,
    },
    /// The gateway under load on a real-time stack: telemetry latency (simulator tick -> client),
    /// GET /api/v1/state latency at a fixed request rate, and the control loop's deadline misses and
    /// tick latency with and without that load, in one run.
    Gateway {
        #[arg(long)]
        json: bool,
        /// Seconds of each span (without load, then with it).
        #[arg(long, default_value_t = 10.0)]
        phase: f64,
        #[arg(long, default_value_t = 3.0)]
        warmup: f64,
        /// Alternate the spans without and with load this many times (pooled figures).
        #[arg(long, default_value_t = 1)]
        rounds: usize,
        /// Requests per second of the load.
        #[arg(long, default_value_t = 1000.0)]
        rate: f64,
        /// Keep-alive connections of the load generator.
        #[arg(long, default_value_t = 8)]
        connections: usize,
        #[arg(long, default_value = "walk")]
        scenario: String,
        #[arg(long, default_value = "hlip")]
        controller: String,
        /// Also measure the telemetry latency in headless Chromium on the dashboard.
        #[arg(long)]
        browser: bool,
    },
    /// Lockstep loop: real-time factor of `stand` and the sim -> controller -> sim round trip.
    Loop {
        #[arg(long)]
        json: bool,
        #[arg(long, default_value_t = 20.0)]
        duration: f64,
    },
    /// SRB-MPC build + solve time in double support, single support and with a hand on a wall, on the
    /// states of a pushed walk (recorded first unless --states names a `brace run --record F.rec` file).
    Mpc {
        #[arg(long)]
        json: bool,
        /// A recording to use instead of recording a pushed walk: `brace run --record F.rec` (each
        /// tick's estimate and plan; an MCAP file is refused).
        #[arg(long)]
        states: Option<PathBuf>,
        /// sparse, condensed, auto (the service's), both (sparse and condensed) or all.
        #[arg(long, default_value = "all")]
        formulation: String,
        /// Solve every Nth recorded tick.
        #[arg(long, default_value_t = 2)]
        every: usize,
        /// Write the QPs of this many ticks as JSON into DIR (for cross-checks with other solvers).
        #[arg(long)]
        dump_qp: Option<PathBuf>,
        #[arg(long, default_value_t = 5)]
        dump_count: usize,
        /// Solve without the real-time bound `mpc.time_limit_s` (as in lockstep runs).
        #[arg(long)]
        no_time_limit: bool,
    },
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("BRACE_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn,brace=info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().expect("tokio");
    match runtime.block_on(dispatch(cli)) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("brace: error: {e:#}");
            std::process::ExitCode::from(1)
        }
    }
}

/// What every command starts from: the repository, the configuration read (and its file), the
/// robot model's file.
struct CmdContext {
    root: PathBuf,
    config: BraceConfig,
    config_path: Option<PathBuf>,
    /// Whether `--config` or BRACE_CONFIG named the file (not the shipped default).
    config_given: bool,
    model_path: PathBuf,
}

async fn dispatch(cli: Cli) -> Result<std::process::ExitCode> {
    let root = brace_core::repo_root();
    let (mut config, config_path) = BraceConfig::load(cli.config.as_deref(), &root)?;
    brace_core::node::apply_env(&mut config.zenoh);
    let model_path = root.join(brace_core::model::DEFAULT_MODEL_PATH);
    let config_given = cli.config.is_some() || std::env::var_os("BRACE_CONFIG").is_some();
    let ctx = CmdContext { root, config, config_path, config_given, model_path };
    match cli.command {
        Cmd::Model { json } => model_cmd(&ctx.model_path, json)?,
        Cmd::Config { json, defaults } => {
            let mut shown = if defaults { BraceConfig::default() } else { ctx.config.clone() };
            // A bearer token is a secret: say only that one is set.
            if !shown.gateway.token.is_empty() {
                shown.gateway.token = "(set)".into();
            }
            match json {
                true => println!("{}", serde_json::to_string_pretty(&shown)?),
                false => print!("{}", documented_toml(&shown).map_err(anyhow::Error::msg)?),
            }
        }
        Cmd::Graph { json, mermaid, compose } => graph_cmd(&ctx.config, json, mermaid, compose)?,
        Cmd::Run(args) => run_cmd(ctx, args).await?,
        Cmd::Bench { which } => bench_cmd(ctx, which).await?,
        Cmd::Replay { recording, node: None, speed, json, .. } => {
            let report = replay::play_to_stack(recording, ctx.config, speed).await?;
            match json {
                true => println!("{}", serde_json::to_string_pretty(&report)?),
                false => eprintln!(
                    "brace replay: {} messages as robot {:?}, {:.1} s simulated in {:.1} s",
                    report.messages_published, report.robot_id, report.sim_s, report.wall_s
                ),
            }
        }
        Cmd::Replay { recording, node: Some(node), until_tick, tolerance, json, .. } => {
            return replay_cmd(ctx, recording, node, until_tick, tolerance, json).await;
        }
        Cmd::Record { out, keys, duration, json } => record_cmd(&ctx.config, &out, &keys, duration, json).await?,
        Cmd::Service { name, controller } => service_cmd(ctx, name, controller).await?,
        Cmd::Router => router_cmd(&ctx.config).await?,
        Cmd::Soak { minutes, url, seed, json } => return soak_cmd(&ctx.config, url, minutes, seed, json).await,
        Cmd::Alive { names, timeout, json } => return alive_cmd(&ctx.config, &names, timeout, json).await,
        Cmd::Sweep(args) => sweep_cmd(ctx, args).await?,
        Cmd::Compare { dirs, json } => compare_cmd(&dirs, json)?,
        Cmd::Up { port, scenario, controller, no_viewer, external } => {
            let CmdContext { root, config, config_path, .. } = ctx;
            let opts = up::UpOptions { port, scenario, controller, no_viewer, external };
            up::up(root, config, config_path, opts).await?;
        }
        Cmd::Kinematics { input } => kinematics_cmd::run(&ctx.model_path, &input)?,
    }
    Ok(std::process::ExitCode::SUCCESS)
}

/// `brace model`: the robot read from the MJCF.
fn model_cmd(model_path: &std::path::Path, json: bool) -> Result<()> {
    let model = RobotModel::from_file(model_path)?;
    let out = model_json(&model)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "{} ({}): {:.3} kg, CoM {:.3} m above the soles, {} joints",
            model.name,
            model_path.display(),
            out["total_mass_kg"].as_f64().unwrap_or(0.0),
            out["com_height_m"].as_f64().unwrap_or(0.0),
            model.joints.len()
        );
        for j in &model.joints {
            println!(
                "  {:<22} range [{:+.2}, {:+.2}] rad  limit {:>4.0} N m",
                j.name, j.range_rad[0], j.range_rad[1], j.torque_limit_nm
            );
        }
    }
    Ok(())
}

/// `brace graph`: the service graph as a table, JSON, a Mermaid diagram or the compose file.
fn graph_cmd(config: &BraceConfig, json: bool, mermaid: bool, compose: bool) -> Result<()> {
    let graph = brace_core::graph::Graph::get();
    let keys = Keys::new(&config.robot_id)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&graph.to_json(&keys))?);
    } else if mermaid {
        print!("{}", graph.to_mermaid());
    } else if compose {
        print!("{}", graph::compose(graph));
    } else {
        print!("{}", graph::table(graph, &keys));
    }
    Ok(())
}

/// `brace run`: one lockstep run, its summary on stdout.
async fn run_cmd(ctx: CmdContext, args: RunArgs) -> Result<()> {
    let CmdContext { root, mut config, config_path, .. } = ctx;
    let (mut scenario, _) = brace_core::scenario::load(&root, &args.scenario)?;
    let velocity = (args.vx.is_some() || args.vy.is_some() || args.wz.is_some())
        .then(|| [args.vx.unwrap_or(0.0), args.vy.unwrap_or(0.0), args.wz.unwrap_or(0.0)]);
    runner::apply_overrides(&mut scenario, args.controller, args.duration, args.seed, velocity)?;
    check_controller(&scenario.controller)?;
    if args.mirror {
        scenario = brace_core::scenario::mirror(&scenario);
        config.stepping.mirror_first_swing_foot();
    }
    let summary = runner::run(runner::RunOptions {
        root,
        config,
        config_path,
        scenario,
        quiet_sim: !args.verbose,
        truth_csv: args.truth_csv,
        record: args.record,
        record_keys: args.record_keys,
        sim_lockstep_spin_us: None,
    })
    .await?;
    if args.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    }
    Ok(())
}

/// `brace bench`: benchmarks that print figures.
async fn bench_cmd(ctx: CmdContext, which: BenchCmd) -> Result<()> {
    let (out, json) = match which {
        BenchCmd::Mpc { json, states, formulation, every, dump_qp, dump_count, no_time_limit } => {
            let formulations = parse_formulations(&formulation)?;
            let CmdContext { root, config, config_path, .. } = ctx;
            let options = bench_mpc::BenchOptions {
                root,
                config,
                config_path,
                states,
                formulations,
                every,
                dump_qp,
                dump_count,
                no_time_limit,
            };
            (serde_json::to_value(bench_mpc::run(options).await?)?, json)
        }
        BenchCmd::Gateway { json, phase, warmup, rounds, rate, connections, scenario, controller, browser } => {
            check_controller(&controller)?;
            if !(phase > 0.0 && rate > 0.0 && rate <= 20_000.0 && connections > 0 && connections <= 256) {
                anyhow::bail!("--phase > 0, --rate in (0, 20000], --connections in 1..=256");
            }
            let CmdContext { root, config, config_path, .. } = ctx;
            let options = bench_gateway::GatewayBenchOptions {
                root,
                config,
                config_path,
                scenario,
                controller: Some(controller),
                phase_s: phase,
                warmup_s: warmup,
                rounds: rounds.max(1),
                rate_per_s: rate,
                connections,
                browser,
            };
            (bench_gateway::run(options).await?, json)
        }
        BenchCmd::Perception { json, duration } => {
            if !(duration > 0.0 && duration <= 60.0) {
                anyhow::bail!("--duration must be in (0, 60] s");
            }
            (bench_perception::run(ctx.root, ctx.config, ctx.config_path, duration).await?, json)
        }
        BenchCmd::Loop { json, duration } => (bench_loop(ctx, duration).await?, json),
    };
    if json {
        println!("{out}");
    } else {
        println!("{}", serde_json::to_string_pretty(&out)?);
    }
    Ok(())
}

/// `--formulation`: sparse, condensed, auto (the service's), both (sparse and condensed) or all.
fn parse_formulations(name: &str) -> Result<Vec<brace_mpc::Formulation>> {
    use brace_mpc::Formulation;
    Ok(match name {
        "sparse" => vec![Formulation::Sparse],
        "condensed" => vec![Formulation::Condensed],
        "auto" => vec![Formulation::Auto],
        "both" => vec![Formulation::Sparse, Formulation::Condensed],
        "all" => vec![Formulation::Sparse, Formulation::Condensed, Formulation::Auto],
        other => anyhow::bail!("--formulation {other:?}: one of sparse, condensed, auto, both, all"),
    })
}

/// `brace bench loop`: a lockstep `stand` run's real-time factor and round trip.
async fn bench_loop(ctx: CmdContext, duration: f64) -> Result<serde_json::Value> {
    let CmdContext { root, config, config_path, .. } = ctx;
    let (mut scenario, _) = brace_core::scenario::load(&root, "stand")?;
    runner::apply_overrides(&mut scenario, None, Some(duration), None, None)?;
    let s = runner::run(runner::RunOptions {
        root,
        config,
        config_path,
        scenario,
        quiet_sim: true,
        truth_csv: None,
        record: None,
        record_keys: Vec::new(),
        sim_lockstep_spin_us: None,
    })
    .await?;
    Ok(json!({
        "rtf": s.rtf,
        "rtt_p50_us": s.rtt_p50_us,
        "rtt_p99_us": s.rtt_p99_us,
        "rtt_max_us": s.rtt_max_us,
        "ticks": s.ticks,
        "control_rate_hz": s.control_rate_hz,
        "simulated_s": duration,
        "fell": s.fell,
    }))
}

/// `brace replay F.mcap --node NAME`: the report, and exit status 1 on any mismatch.
async fn replay_cmd(
    ctx: CmdContext,
    recording: PathBuf,
    node: String,
    until_tick: Option<u64>,
    tolerance: f64,
    json: bool,
) -> Result<std::process::ExitCode> {
    // The recording's own configuration unless one is given on the command line.
    let config = ctx.config_given.then_some(ctx.config);
    let opts = replay::ReplayOptions { root: ctx.root, recording, node, config, until_tick, tolerance };
    let report = replay::replay_node(opts).await?;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        eprintln!(
            "brace replay {}: {} ticks, {} messages compared, {} mismatches ({} missing, {} extra), {:.2} s, {:.0} ticks/s",
            report.node,
            report.ticks_replayed,
            report.messages_compared,
            report.mismatches,
            report.missing,
            report.extra,
            report.wall_s,
            report.ticks_per_s
        );
        if let Some(d) = &report.first_divergence {
            eprintln!(
                "  first divergence: tick {} {} {}: recorded {} replayed {}",
                d.tick, d.key, d.field, d.recorded, d.replayed
            );
        }
    }
    Ok(if report.mismatches == 0 { std::process::ExitCode::SUCCESS } else { std::process::ExitCode::from(1) })
}

/// `brace soak`: the stack driven over REST for `minutes`.
async fn soak_cmd(
    config: &BraceConfig,
    url: Option<String>,
    minutes: f64,
    seed: u64,
    json: bool,
) -> Result<std::process::ExitCode> {
    let url = match url {
        Some(u) => u,
        None => format!("http://127.0.0.1:{}", brace_gateway::port_from(&config.gateway, None)?),
    };
    let report = tokio::task::spawn_blocking(move || soak::soak(&url, minutes, seed)).await??;
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        eprintln!(
            "brace soak: {:.1} min, {} pushes, {} falls, {} walked through, API 4xx {} 5xx {}, {:.1} deadline misses/min, {} restarts",
            report.wall_s / 60.0,
            report.pushes,
            report.falls,
            report.recoveries,
            report.api_4xx,
            report.api_5xx,
            report.deadline_misses_per_min,
            report.restarts
        );
        for m in report.rss_mb.values() {
            // No growth figure: the process is gone, or (second half) the soak was too short.
            let pct = |p: Option<f64>| p.map_or("-".to_string(), |p| format!("{p:+.1} %"));
            eprintln!(
                "  {:.1} MB -> {}: {} ({} over the second half)  {}",
                m.start,
                m.end.map_or("gone".to_string(), |e| format!("{e:.1} MB")),
                pct(m.growth_pct),
                pct(m.late_growth_pct),
                m.command
            );
        }
    }
    let ok = report.api_5xx == 0 && report.bad_requests_accepted == 0;
    Ok(if ok { std::process::ExitCode::SUCCESS } else { std::process::ExitCode::from(1) })
}

/// `brace router`: a Zenoh router until SIGINT or SIGTERM.
async fn router_cmd(config: &BraceConfig) -> Result<()> {
    let session = brace_core::node::open_router(&config.zenoh).await?;
    eprintln!("brace router: listening on {} (SIGINT or SIGTERM stops it)", config.zenoh.endpoint);
    launcher::StopSignals::new()?.recv().await;
    let _ = session.close().await;
    Ok(())
}

/// `brace alive NAME...`: exit status 0 when every NAME holds its liveliness token.
async fn alive_cmd(
    config: &BraceConfig,
    names: &[String],
    timeout_s: f64,
    json: bool,
) -> Result<std::process::ExitCode> {
    let keys = Keys::new(&config.robot_id)?;
    // A client: a probe that joined as a peer would have every peer connect to it and exchange
    // declarations, a stall of the control loop at each healthcheck.
    let mut zenoh = config.zenoh.clone();
    zenoh.mode = "client".into();
    let session = open_session(&zenoh, Role::Member).await?;
    let replies = session
        .liveliness()
        .get(keys.alive_all())
        .timeout(std::time::Duration::from_secs_f64(timeout_s.max(0.1)))
        .await
        .map_err(|e| anyhow::anyhow!("liveliness query: {e}"))?;
    let mut alive = std::collections::BTreeSet::new();
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result()
            && let Some(name) = keys.service_of_alive_key(sample.key_expr().as_str())
        {
            alive.insert(name.to_string());
        }
    }
    let _ = session.close().await;
    let missing: Vec<&String> = names.iter().filter(|n| !alive.contains(n.as_str())).collect();
    if json {
        println!("{}", json!({"endpoint": config.zenoh.endpoint, "alive": alive, "missing": missing}));
    } else if !missing.is_empty() {
        eprintln!(
            "brace alive: not alive: {} (alive: {})",
            missing.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", "),
            alive.iter().map(String::as_str).collect::<Vec<_>>().join(", ")
        );
    }
    Ok(if missing.is_empty() { std::process::ExitCode::SUCCESS } else { std::process::ExitCode::from(1) })
}

/// `brace record`: a live stack's traffic to an MCAP file, until `duration_s`, SIGINT or SIGTERM.
async fn record_cmd(
    config: &BraceConfig,
    out: &std::path::Path,
    exprs: &[String],
    duration_s: Option<f64>,
    json: bool,
) -> Result<()> {
    let keys = Keys::new(&config.robot_id)?;
    let exprs = recording::record_exprs(&config.robot_id, exprs);
    let session = open_session(&config.zenoh, Role::Member).await?;
    let recorder = recording::Recorder::start(&session, &keys, &exprs, out, "brace record (live)", config).await?;
    // A live stack puts sim/scene only when a run starts: the recording begins with the scene in
    // force, so that a node's replay (which needs it) works without a reset during the recording.
    if recording::records_key(&exprs, &keys.sim_scene)
        && let Some(scene) = recording::query_scene(&session, &keys).await
    {
        recorder.write(recording::Received {
            key: keys.sim_scene.clone(),
            payload: scene,
            log_time_ns: recording::now_ns(),
        });
    }
    eprintln!("brace record: {} -> {} (SIGINT or SIGTERM ends it)", exprs.join(" "), out.display());
    let mut stop = launcher::StopSignals::new()?;
    let until = async {
        match duration_s {
            Some(s) => tokio::time::sleep(std::time::Duration::from_secs_f64(s.max(0.0))).await,
            None => std::future::pending().await,
        }
    };
    tokio::select! {
        _ = until => {}
        _ = stop.recv() => {}
    }
    let stats = recorder.stop().await?;
    let _ = session.close().await;
    if json {
        println!("{}", serde_json::to_string_pretty(&stats)?);
    } else {
        eprintln!(
            "brace record: {} messages on {} channels in {}",
            stats.messages,
            stats.channels.len(),
            out.display()
        );
    }
    Ok(())
}

/// `brace service NAME`: one service as its own process, until Ctrl-C.
async fn service_cmd(ctx: CmdContext, name: String, controller: String) -> Result<()> {
    let CmdContext { root, config, model_path, .. } = ctx;
    if name == "gateway" {
        let keys = Keys::new(&config.robot_id)?;
        let session = open_session(&config.zenoh, Role::Member).await?;
        let (tx, rx) = tokio::sync::watch::channel(false);
        let expected = launcher::health_watch_list(true);
        let opts = brace_gateway::Options { root: root.clone(), config, port: None, expected_services: expected };
        let gateway = brace_gateway::Gateway::start(&session, &keys, opts, rx).await?;
        eprintln!("brace gateway: dashboard and REST API on {}", gateway.url);
        let _ = tokio::signal::ctrl_c().await;
        let _ = tx.send(true);
        gateway.join().await?;
        let _ = session.close().await;
        return Ok(());
    }
    let loop_services = launcher::control_loop_services();
    if !loop_services.contains(&name.as_str()) {
        let services = brace_core::graph::Graph::get().rust_services();
        anyhow::bail!("unknown service {name:?}; services: {}", services.join(", "));
    }
    let start_controller: brace_core::Controller = controller.parse()?;
    let model = Arc::new(RobotModel::from_file(&model_path)?);
    let keys = Keys::new(&config.robot_id)?;
    let session = open_session(&config.zenoh, Role::Member).await?;
    let (tx, rx) = tokio::sync::watch::channel(false);
    let scenario = brace_core::msg::Scenario { controller, ..Default::default() };
    let task = launcher::spawn_service(
        &name,
        session.clone(),
        keys,
        model,
        config,
        launcher::StartFor { scenario: &scenario, controller: start_controller, realtime: true },
        rx,
    );
    tokio::select! {
        r = task => r.context("service task")??,
        _ = tokio::signal::ctrl_c() => { let _ = tx.send(true); }
    }
    let _ = session.close().await;
    Ok(())
}

/// `brace sweep`: a push grid under one or more controllers, summaries on stdout.
async fn sweep_cmd(ctx: CmdContext, args: SweepArgs) -> Result<()> {
    let CmdContext { root, config, config_path, .. } = ctx;
    let SweepArgs { action, grid, controller, jobs, out, only, limit, shard, shards, list, no_plots, fresh_stacks } =
        args;
    if let Some(SweepCmd::Merge { out, shard_dirs, no_plots }) = action {
        return sweep_merge_cmd(&root, &out, &shard_dirs, no_plots);
    }
    let grid = grid.context("--grid is required")?;
    let shard = match (shard, shards) {
        (Some(spec), shards) => Some(sweep::Shard::resolve(&spec, shards, |name| std::env::var(name).ok())?),
        (None, Some(_)) => anyhow::bail!("--shards goes with --shard slurm or --shard k8s"),
        (None, None) => None,
    };
    if list {
        for trial in sweep::select_trials(&grid, only.as_deref(), limit, shard)? {
            println!("{}", trial.id);
        }
        return Ok(());
    }
    let out = out.context("--out is required")?;
    let controllers: Vec<String> =
        controller.split(',').map(str::trim).filter(|c| !c.is_empty()).map(str::to_string).collect();
    anyhow::ensure!(!controllers.is_empty(), "--controller names no controller");
    let distinct: std::collections::HashSet<&String> = controllers.iter().collect();
    anyhow::ensure!(distinct.len() == controllers.len(), "--controller {controller:?} names a controller twice");
    for c in &controllers {
        check_controller(c)?;
    }
    let several = controllers.len() > 1;
    let (mut summaries, mut dirs) = (Vec::new(), Vec::new());
    for controller in &controllers {
        let dir = if several { out.join(controller) } else { out.clone() };
        let summary = sweep::sweep(sweep::SweepOptions {
            root: root.clone(),
            config: config.clone(),
            config_path: config_path.clone(),
            grid: grid.clone(),
            controller: controller.clone(),
            jobs,
            out: dir.clone(),
            only: only.clone(),
            limit,
            shard,
            fresh_stacks,
        })
        .await?;
        if !no_plots {
            plot_sweep(&root, &dir)?;
        }
        summaries.push(summary);
        dirs.push(dir);
    }
    if several {
        let comparison = compare::compare_dirs(&dirs)?;
        std::fs::write(out.join("comparison.json"), serde_json::to_string_pretty(&comparison)? + "\n")?;
        eprint!("{}", compare::render(&comparison));
        println!("{}", serde_json::to_string(&json!({ "sweeps": summaries, "comparison": comparison }))?);
    } else {
        println!("{}", serde_json::to_string(&summaries[0])?);
    }
    Ok(())
}

/// `brace sweep merge`: the summary on stdout; missing trials on stderr and as exit status 1.
fn sweep_merge_cmd(
    root: &std::path::Path,
    out: &std::path::Path,
    shard_dirs: &[PathBuf],
    no_plots: bool,
) -> Result<()> {
    let merged = sweep_merge::merge(shard_dirs, out)?;
    if !no_plots {
        plot_sweep(root, &merged.out)?;
    }
    println!("{}", serde_json::to_string(&merged.summary)?);
    let missing = merged.summary.missing_trials.as_deref().unwrap_or_default();
    if !missing.is_empty() {
        let shown = missing.iter().take(20).cloned().collect::<Vec<_>>().join(" ");
        eprintln!(
            "brace sweep merge: {} of {} trials merged; {} missing (all listed in {}): {shown}{}",
            merged.summary.trials,
            merged.summary.trials + missing.len(),
            missing.len(),
            out.join("summary.json").display(),
            if missing.len() > 20 { " ..." } else { "" }
        );
        std::process::exit(1);
    }
    eprintln!("brace sweep merge: {} trials from {} shards", merged.summary.trials, shard_dirs.len());
    Ok(())
}

/// `brace compare`: finished sweeps side by side.
fn compare_cmd(dirs: &[PathBuf], json: bool) -> Result<()> {
    let comparison = compare::compare_dirs(dirs)?;
    if json {
        println!("{}", serde_json::to_string_pretty(&comparison)?);
    } else {
        print!("{}", compare::render(&comparison));
    }
    Ok(())
}

/// The sweep's Fig. 4-style figures, drawn by `brace_sim.sweep_plots` next to its trials.csv.
fn plot_sweep(root: &std::path::Path, dir: &std::path::Path) -> Result<()> {
    let status = std::process::Command::new(launcher::python(root))
        .args(["-m", "brace_sim.sweep_plots"])
        .arg(dir)
        .env("PYTHONPATH", root.join("sim"))
        .status()
        .context("run the plotting script")?;
    anyhow::ensure!(status.success(), "plotting the sweep failed ({status})");
    Ok(())
}

fn check_controller(name: &str) -> Result<()> {
    name.parse::<brace_core::Controller>()?;
    Ok(())
}

fn model_json(model: &RobotModel) -> Result<serde_json::Value> {
    let key = model.keyframe("nominal")?;
    let kin = Kinematics::new(model, &key.qpos);
    let com_height_m = brace_core::kinematics::NominalStance::of(model)?.com_above_soles_m;
    let inertia = kin.composite_inertia_world_kg_m2(model);
    let joints: Vec<_> = model
        .joints
        .iter()
        .map(|j| {
            json!({
                "name": j.name,
                "axis": [j.axis.x, j.axis.y, j.axis.z],
                "range_rad": j.range_rad,
                "torque_limit_nm": j.torque_limit_nm,
            })
        })
        .collect();
    Ok(json!({
        "name": model.name,
        "total_mass_kg": model.total_mass_kg(),
        "com_height_m": com_height_m,
        "composite_inertia_nominal_kg_m2": [
            [inertia[(0, 0)], inertia[(0, 1)], inertia[(0, 2)]],
            [inertia[(1, 0)], inertia[(1, 1)], inertia[(1, 2)]],
            [inertia[(2, 0)], inertia[(2, 1)], inertia[(2, 2)]],
        ],
        "timestep_s": model.timestep_s,
        "joints": joints,
    }))
}
