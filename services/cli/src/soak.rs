//! `brace soak --minutes M [--url U] [--seed N] [--json]`: a running stack (`brace up`, containers)
//! driven over REST for M minutes as a busy user would: a push every 3-8 s (force, direction and
//! height drawn from the seed), a new walking velocity now and then, a reset after each fall, and
//! now and then a request the API must refuse. It reports falls, pushes walked through, API errors
//! by class (a 5xx is a bug), deadline misses per minute, each stack process's resident memory at
//! the start and the end, and which processes were restarted.
//!
//! The plan of actions is a pure function of the seed ([`plan`]); the runner only sends it.

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::Serialize;
use serde_json::{Value, json};

/// One thing the soak does to the stack, at `at_s` seconds from its start.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Action {
    pub at_s: f64,
    pub kind: ActionKind,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub enum ActionKind {
    /// A push: force in the world frame, N; its height above the CoM, m; how long, s.
    Push { force_world_n: [f64; 3], height_above_com_m: f64, duration_s: f64 },
    /// A new walking velocity, m/s and rad/s.
    Velocity { vx: f64, vy: f64, wz: f64 },
    /// A request the API must refuse with a 4xx: (method, path, body).
    Bad { method: &'static str, path: &'static str, body: String },
}

/// Requests the API must refuse: a push past the force limit, a malformed body, an unknown field,
/// an unknown controller, an unknown endpoint.
fn bad_request(rng: &mut StdRng) -> ActionKind {
    let cases: [(&str, &str, &str); 5] = [
        ("POST", "/api/v1/push", r#"{"force_world_n": [0, 900, 0], "duration_s": 0.2}"#),
        ("POST", "/api/v1/push", r#"{"force_world_n": [0, 40"#),
        ("PUT", "/api/v1/command/velocity", r#"{"vx": 0.2, "vy": 0, "wz": 0, "speed": 1}"#),
        ("PUT", "/api/v1/controller", r#"{"name": "no-such-controller"}"#),
        ("GET", "/api/v1/no-such-endpoint", ""),
    ];
    let (method, path, body) = cases[rng.random_range(0..cases.len())];
    ActionKind::Bad { method, path, body: body.to_string() }
}

/// The soak's actions over `minutes`, from `seed`: pushes 3-8 s apart (20-80 N in any horizontal
/// direction, 0-0.3 m above the CoM, 0.1-0.3 s), a velocity change every 8-15 s (vx 0-0.5 m/s, |vy|
/// ≤ 0.1 m/s, |wz| ≤ 0.3 rad/s) and a bad request after one push in five.
pub fn plan(minutes: f64, seed: u64) -> Vec<Action> {
    let mut rng = StdRng::seed_from_u64(seed);
    let end_s = minutes * 60.0;
    let mut actions = vec![Action { at_s: 0.0, kind: ActionKind::Velocity { vx: 0.3, vy: 0.0, wz: 0.0 } }];
    let mut next_velocity = rng.random_range(8.0..15.0);
    let mut t: f64 = 2.0;
    loop {
        t += rng.random_range(3.0..8.0);
        while next_velocity < t && next_velocity < end_s {
            let kind = ActionKind::Velocity {
                vx: round3(rng.random_range(0.0..0.5)),
                vy: round3(rng.random_range(-0.1..0.1)),
                wz: round3(rng.random_range(-0.3..0.3)),
            };
            actions.push(Action { at_s: next_velocity, kind });
            next_velocity += rng.random_range(8.0..15.0);
        }
        if t >= end_s {
            break;
        }
        let (force, angle) = (rng.random_range(20.0..80.0), rng.random_range(0.0..std::f64::consts::TAU));
        let kind = ActionKind::Push {
            force_world_n: [round3(force * angle.cos()), round3(force * angle.sin()), 0.0],
            height_above_com_m: round3(rng.random_range(0.0..0.3)),
            duration_s: round3(rng.random_range(0.1..0.3)),
        };
        actions.push(Action { at_s: t, kind });
        if rng.random_bool(0.2) {
            actions.push(Action { at_s: t + 1.0, kind: bad_request(&mut rng) });
        }
    }
    actions.sort_by(|a, b| a.at_s.total_cmp(&b.at_s));
    actions
}

fn round3(x: f64) -> f64 {
    (x * 1000.0).round() / 1000.0
}

/// One HTTP/1.1 request on its own connection: the status and the body.
fn request(addr: SocketAddr, method: &str, path: &str, body: &str) -> Result<(u16, String)> {
    let mut stream = TcpStream::connect_timeout(&addr, Duration::from_secs(5))?;
    stream.set_read_timeout(Some(Duration::from_secs(40)))?;
    let head = format!(
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    );
    stream.write_all(head.as_bytes())?;
    stream.write_all(body.as_bytes())?;
    let mut raw = Vec::new();
    stream.read_to_end(&mut raw)?;
    let text = String::from_utf8_lossy(&raw);
    let (head, body) = text.split_once("\r\n\r\n").context("no HTTP header")?;
    let status = head.split_whitespace().nth(1).and_then(|s| s.parse().ok()).context("no HTTP status")?;
    Ok((status, body.to_string()))
}

/// A process of the stack on this host: its pid and what runs in it.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct StackProcess {
    pub pid: u32,
    pub command: String,
}

/// The stack's processes on this host (`brace up`, `brace service`, `brace router`, the simulator
/// and the 3D view, in containers too): their pids and command lines.
fn stack_processes() -> Vec<StackProcess> {
    let me = std::process::id();
    let mut found = Vec::new();
    for entry in std::fs::read_dir("/proc").into_iter().flatten().flatten() {
        let Some(pid) = entry.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else { continue };
        let Ok(raw) = std::fs::read(entry.path().join("cmdline")) else { continue };
        let args: Vec<String> =
            String::from_utf8_lossy(&raw).split('\0').filter(|s| !s.is_empty()).map(str::to_string).collect();
        let command = args.join(" ");
        // The program itself, not a wrapper (`timeout 60 brace up`) that names it.
        let program = args.first().map(|a| a.rsplit('/').next().unwrap_or(a)).unwrap_or_default();
        let ours = (program == "brace"
            && ["up", "service", "router"].contains(&args.get(1).map_or("", |a| a.as_str())))
            || (program.starts_with("python") && command.contains("brace_sim"));
        if pid != me && ours && !command.contains("brace_sim.alive") && !command.contains(" soak") {
            found.push(StackProcess { pid, command });
        }
    }
    found.sort_by_key(|p| p.pid);
    found
}

/// Resident memory of `pid`, MB (None: gone).
fn rss_mb(pid: u32) -> Option<f64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let kb: f64 =
        status.lines().find_map(|l| l.strip_prefix("VmRSS:"))?.trim().trim_end_matches("kB").trim().parse().ok()?;
    Some(kb / 1024.0)
}

#[derive(Debug, Clone, Serialize)]
pub struct Memory {
    pub command: String,
    pub start: f64,
    /// None: the process is gone (restarted or ended).
    pub end: Option<f64>,
    /// Sampled once a minute from the start (the first is `start`) while the process lives, MB: a
    /// growth that levels off (a bounded cache filling) shows apart from a leak.
    pub per_minute: Vec<f64>,
    /// End against start, %.
    pub growth_pct: Option<f64>,
    /// End against the sample half way through the soak, %: near 0 once the growth has levelled
    /// off (None with fewer than 3 samples, a soak of about 2 minutes or less).
    pub late_growth_pct: Option<f64>,
}

impl Memory {
    fn new(command: String, per_minute: Vec<f64>, end: Option<f64>) -> Memory {
        let start = per_minute[0];
        let pct = |from: f64| end.map(|e| 100.0 * (e - from) / from);
        let half = (per_minute.len() >= 3).then(|| per_minute[(per_minute.len() - 1) / 2]);
        Memory { command, start, end, growth_pct: pct(start), late_growth_pct: half.and_then(pct), per_minute }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct SoakReport {
    pub url: String,
    pub seed: u64,
    pub minutes: f64,
    pub pushes: u64,
    pub falls: u64,
    /// Pushes walked through: no fall within 3 s after them.
    pub recoveries: u64,
    pub resets: u64,
    pub velocity_changes: u64,
    pub bad_requests: u64,
    pub api_4xx: u64,
    pub api_5xx: u64,
    /// Requests that got no HTTP answer at all.
    pub api_unanswered: u64,
    /// Bad requests the API accepted (2xx): each a bug.
    pub bad_requests_accepted: u64,
    pub deadline_misses: u64,
    pub deadline_misses_per_min: f64,
    /// Per process (pid): resident memory at the start and the end, MB.
    pub rss_mb: BTreeMap<u32, Memory>,
    /// Processes of the start that were gone at the end (killed and restarted, or ended).
    pub restarts: u64,
    pub wall_s: f64,
}

/// Counts the deadline misses the simulator reports, across resets (its counter restarts with
/// each run).
#[derive(Default)]
struct MissCounter {
    total: u64,
    last: u64,
}

impl MissCounter {
    fn update(&mut self, reported: u64) {
        self.total += if reported >= self.last { reported - self.last } else { reported };
        self.last = reported;
    }
}

/// Counts an answer by class.
fn tally(report: &mut SoakReport, answer: &Result<(u16, String)>) {
    match answer {
        Ok((s, _)) if (400..500).contains(s) => report.api_4xx += 1,
        Ok((s, _)) if *s >= 500 => report.api_5xx += 1,
        Ok(_) => {}
        Err(_) => report.api_unanswered += 1,
    }
}

/// Runs the soak against the gateway at `url` (`http://127.0.0.1:8080`).
pub fn soak(url: &str, minutes: f64, seed: u64) -> Result<SoakReport> {
    anyhow::ensure!(minutes > 0.0 && minutes.is_finite(), "--minutes {minutes} must be > 0");
    let host = url.trim_start_matches("http://").trim_end_matches('/');
    let addr: SocketAddr = host.parse().with_context(|| format!("--url {url}: http://IP:PORT"))?;
    let get = |path: &str| -> Option<Value> {
        request(addr, "GET", path, "").ok().filter(|(s, _)| *s == 200).and_then(|(_, b)| serde_json::from_str(&b).ok())
    };
    let health = get("/api/v1/health").with_context(|| format!("no gateway answers at {url}"))?;
    let scenario = get("/api/v1/state")
        .and_then(|s| s["scenario"].as_str().map(str::to_string))
        .unwrap_or_else(|| "corridor".to_string());
    let mut memory: Vec<(StackProcess, Vec<f64>)> =
        stack_processes().into_iter().filter_map(|p| rss_mb(p.pid).map(|m| (p, vec![m]))).collect();
    let mut report = SoakReport {
        url: url.to_string(),
        seed,
        minutes,
        pushes: 0,
        falls: 0,
        recoveries: 0,
        resets: 0,
        velocity_changes: 0,
        bad_requests: 0,
        api_4xx: 0,
        api_5xx: 0,
        api_unanswered: 0,
        bad_requests_accepted: 0,
        deadline_misses: 0,
        deadline_misses_per_min: 0.0,
        rss_mb: BTreeMap::new(),
        restarts: 0,
        wall_s: 0.0,
    };
    let reset_body = json!({"scenario": scenario}).to_string();
    let mut misses = MissCounter::default();
    misses.update(health["deadline_misses"].as_u64().unwrap_or(0));
    let mut velocity = json!({"vx": 0.3, "vy": 0.0, "wz": 0.0}).to_string();
    let mut pending_push: Option<Instant> = None;
    let started = Instant::now();
    let end = started + Duration::from_secs_f64(minutes * 60.0);
    let mut actions = plan(minutes, seed).into_iter().peekable();
    while Instant::now() < end {
        let now_s = started.elapsed().as_secs_f64();
        if let Some(action) = actions.next_if(|a| a.at_s <= now_s) {
            match action.kind {
                ActionKind::Push { force_world_n, height_above_com_m, duration_s } => {
                    let body = json!({"force_world_n": force_world_n, "height_above_com_m": height_above_com_m,
                        "duration_s": duration_s})
                    .to_string();
                    let answer = request(addr, "POST", "/api/v1/push", &body);
                    tally(&mut report, &answer);
                    if matches!(answer, Ok((202, _))) {
                        report.pushes += 1;
                        pending_push = Some(Instant::now());
                    }
                }
                ActionKind::Velocity { vx, vy, wz } => {
                    velocity = json!({"vx": vx, "vy": vy, "wz": wz}).to_string();
                    tally(&mut report, &request(addr, "PUT", "/api/v1/command/velocity", &velocity));
                    report.velocity_changes += 1;
                }
                ActionKind::Bad { method, path, body } => {
                    let answer = request(addr, method, path, &body);
                    report.bad_requests += 1;
                    if matches!(answer, Ok((200..=299, _))) {
                        report.bad_requests_accepted += 1;
                    }
                    tally(&mut report, &answer);
                }
            }
            continue;
        }
        std::thread::sleep(Duration::from_millis(200));
        let minutes_done = started.elapsed().as_secs() / 60;
        for (p, samples) in memory.iter_mut().filter(|(_, m)| (m.len() as u64) <= minutes_done) {
            // A process gone has no more samples (and its end is None).
            samples.extend(rss_mb(p.pid));
        }
        let Some(state) = get("/api/v1/state") else {
            report.api_unanswered += 1;
            continue;
        };
        if let Some(m) = state["sim"]["deadline_misses"].as_u64() {
            misses.update(m);
        }
        if state["fallen"].is_object() {
            report.falls += 1;
            pending_push = None;
            let answer = request(addr, "POST", "/api/v1/reset", &reset_body);
            tally(&mut report, &answer);
            report.resets += 1;
            misses.last = 0;
            tally(&mut report, &request(addr, "PUT", "/api/v1/command/velocity", &velocity));
        } else if pending_push.is_some_and(|t| t.elapsed() > Duration::from_secs(3)) {
            report.recoveries += 1;
            pending_push = None;
        }
    }
    report.wall_s = started.elapsed().as_secs_f64();
    report.deadline_misses = misses.total;
    report.deadline_misses_per_min = misses.total as f64 / (report.wall_s / 60.0);
    for (p, per_minute) in memory {
        let end = rss_mb(p.pid);
        report.restarts += u64::from(end.is_none());
        report.rss_mb.insert(p.pid, Memory::new(p.command, per_minute, end));
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_plan_is_the_seeds_and_keeps_its_bounds() {
        let a = plan(2.0, 7);
        assert_eq!(a, plan(2.0, 7), "the same seed, the same soak");
        assert_ne!(a, plan(2.0, 8));
        let pushes: Vec<&Action> = a.iter().filter(|x| matches!(x.kind, ActionKind::Push { .. })).collect();
        // 2 minutes, a push every 3-8 s after the first 2 s: 14 to 40 of them.
        assert!((14..=40).contains(&pushes.len()), "{}", pushes.len());
        for w in pushes.windows(2) {
            let gap = w[1].at_s - w[0].at_s;
            assert!((3.0..8.0).contains(&gap), "{gap}");
        }
        for x in &a {
            assert!(x.at_s < 120.0 + 1.0);
            if let ActionKind::Push { force_world_n: f, height_above_com_m: h, duration_s: d } = x.kind {
                let magnitude = f[0].hypot(f[1]);
                assert!((19.99..80.01).contains(&magnitude) && (0.0..=0.3).contains(&h) && (0.1..=0.3).contains(&d));
            }
        }
        assert!(a.iter().any(|x| matches!(x.kind, ActionKind::Bad { .. })));
        assert!(a.windows(2).all(|w| w[0].at_s <= w[1].at_s), "in time order");
    }

    #[test]
    fn memory_growth_is_reported_over_the_whole_soak_and_over_its_second_half() {
        let levelling_off = Memory::new("brace up".into(), vec![20.0, 26.0, 30.0, 30.0, 30.0], Some(30.3));
        assert!((levelling_off.growth_pct.unwrap() - 51.5).abs() < 1e-9);
        assert!((levelling_off.late_growth_pct.unwrap() - 1.0).abs() < 1e-9, "against minute 2's 30.0");
        let short = Memory::new("brace up".into(), vec![20.0, 21.0], Some(21.0));
        assert_eq!(short.late_growth_pct, None);
        let gone = Memory::new("brace up".into(), vec![20.0, 21.0, 22.0], None);
        assert_eq!((gone.growth_pct, gone.late_growth_pct), (None, None));
    }

    #[test]
    fn deadline_misses_add_up_across_resets() {
        let mut m = MissCounter::default();
        for reported in [0, 3, 5, 5, 1, 4] {
            m.update(reported);
        }
        assert_eq!(m.total, 5 + 4);
    }
}
