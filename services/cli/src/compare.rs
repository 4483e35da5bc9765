//! `brace compare DIR DIR…`: sweeps side by side, on the trials they share.
//!
//! A sweep directory holds `trials.csv` (one row per finished trial) and, once the sweep ended,
//! `summary.json`. Sweeps are compared on the trial ids every one of them finished, so a partial or
//! `--only` sweep is compared on its part: the safe set of each, the same broken down by push force,
//! side, height and walking speed, the failure kinds, the worst-case all-direction force of the
//! in-place grid, and for each pair the trials one survived and the other did not.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use anyhow::Result;
use serde::Serialize;

use crate::sweep::{Outcome, read_done, worst_case_all_direction};

/// The trials of one sweep directory.
#[derive(Debug, Clone)]
pub struct SweepResult {
    pub dir: PathBuf,
    /// The directory's name, or its path where two directories share a name.
    pub label: String,
    pub grid: Option<String>,
    pub controller: Option<String>,
    pub config_file: Option<String>,
    trials: BTreeMap<String, Outcome>,
}

/// Reads `DIR/trials.csv` (as a resumed sweep does) and, when present, `DIR/summary.json`.
pub fn load(dir: &Path) -> Result<SweepResult> {
    let csv_path = dir.join("trials.csv");
    anyhow::ensure!(csv_path.is_file(), "{} does not exist", csv_path.display());
    let trials = read_done(&csv_path)?.into_iter().map(|o| (o.id.clone(), o)).collect();
    let summary: Option<serde_json::Value> =
        std::fs::read_to_string(dir.join("summary.json")).ok().and_then(|s| serde_json::from_str(&s).ok());
    let field = |k: &str| summary.as_ref().and_then(|s| s.get(k)).and_then(|v| v.as_str()).map(str::to_string);
    let label = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| dir.display().to_string());
    Ok(SweepResult {
        dir: dir.to_path_buf(),
        label,
        grid: field("grid"),
        controller: field("controller"),
        config_file: field("config_file"),
        trials,
    })
}

/// [`compare`] of the sweeps in `dirs`.
pub fn compare_dirs(dirs: &[PathBuf]) -> Result<Comparison> {
    compare(dirs.iter().map(|d| load(d)).collect::<Result<_>>()?)
}

/// One sweep's figures on the shared trials.
#[derive(Debug, Serialize)]
pub struct ComparedSweep {
    pub label: String,
    pub dir: String,
    pub grid: Option<String>,
    pub controller: Option<String>,
    pub config_file: Option<String>,
    /// Trials in the directory, shared or not.
    pub trials_in_dir: usize,
    pub survived: usize,
    pub safe_set_pct: f64,
    /// Failure criterion (or `error`) → trials, on the shared trials.
    pub failures: BTreeMap<String, usize>,
    /// In-place grid: the largest force at or below which every shared trial survived, N.
    pub worst_case_all_direction_n: Option<f64>,
}

/// Survivors per sweep in one slice of the shared trials (one force, side, height or speed).
#[derive(Debug, Serialize)]
pub struct Slice {
    pub value: String,
    pub trials: usize,
    pub survived: Vec<usize>,
}

/// Between two sweeps (by index into `sweeps`): the shared trials only one of them survived.
#[derive(Debug, Serialize)]
pub struct PairDifference {
    pub a: String,
    pub b: String,
    pub survived_only_by_a: usize,
    pub survived_only_by_b: usize,
    /// Up to 20 ids of each, to rerun with `--only` or `brace run --scenario DIR/trials/ID.toml`.
    pub examples_only_a: Vec<String>,
    pub examples_only_b: Vec<String>,
    /// Shared trials that ended differently: survived in one and not the other, or fell on another
    /// criterion (an error counts as its own ending); up to 20 ids.
    pub outcome_differs: usize,
    pub examples_outcome_differs: Vec<String>,
    /// Shared trials both of which carry a trajectory hash, and those whose hashes differ (the two
    /// runs computed different motions); up to 20 ids.
    pub trajectories_compared: usize,
    pub trajectory_differs: usize,
    pub examples_trajectory_differs: Vec<String>,
}

#[derive(Debug, Serialize)]
pub struct Comparison {
    /// Trial ids every sweep finished: what the figures below count.
    pub shared_trials: usize,
    pub sweeps: Vec<ComparedSweep>,
    pub by_force_n: Vec<Slice>,
    pub by_side: Vec<Slice>,
    pub by_height_m: Vec<Slice>,
    pub by_vx_m_s: Vec<Slice>,
    pub pairs: Vec<PairDifference>,
}

fn pct(n: usize, of: usize) -> f64 {
    if of == 0 { 0.0 } else { 100.0 * n as f64 / of as f64 }
}

/// Compares sweeps on the trials all of them finished. Needs at least two, of one grid where the
/// summaries say so, and at least one shared trial.
pub fn compare(mut sweeps: Vec<SweepResult>) -> Result<Comparison> {
    anyhow::ensure!(sweeps.len() >= 2, "compare needs at least two sweep directories");
    let grids: BTreeSet<&str> = sweeps.iter().filter_map(|s| s.grid.as_deref()).collect();
    anyhow::ensure!(
        grids.len() <= 1,
        "these sweeps ran different grids: {}",
        grids.into_iter().collect::<Vec<_>>().join(", ")
    );
    let grid = sweeps.iter().find_map(|s| s.grid.clone());
    // Two directories of one name (runs/a/out, runs/b/out) are told apart by their path.
    let names: Vec<String> = sweeps.iter().map(|s| s.label.clone()).collect();
    for s in &mut sweeps {
        if names.iter().filter(|n| **n == s.label).count() > 1 {
            s.label = s.dir.display().to_string();
        }
    }
    let mut shared: Vec<&String> = sweeps[0].trials.keys().collect();
    for s in &sweeps[1..] {
        shared.retain(|id| s.trials.contains_key(*id));
    }
    anyhow::ensure!(
        !shared.is_empty(),
        "these sweeps share no finished trial ({})",
        sweeps.iter().map(|s| format!("{}: {}", s.label, s.trials.len())).collect::<Vec<_>>().join(", ")
    );
    let compared = sweeps
        .iter()
        .map(|s| {
            let rows: Vec<Outcome> = shared.iter().map(|id| s.trials[*id].clone()).collect();
            let survived = rows.iter().filter(|r| r.survived).count();
            let mut failures = BTreeMap::new();
            for r in rows.iter().filter(|r| !r.survived) {
                let kind = match (r.error, r.failure.as_str()) {
                    (true, _) => "error",
                    (false, "") => "unknown",
                    (false, kind) => kind,
                };
                *failures.entry(kind.to_string()).or_insert(0) += 1;
            }
            ComparedSweep {
                label: s.label.clone(),
                dir: s.dir.display().to_string(),
                grid: s.grid.clone(),
                controller: s.controller.clone(),
                config_file: s.config_file.clone(),
                trials_in_dir: s.trials.len(),
                survived,
                safe_set_pct: pct(survived, rows.len()),
                failures,
                worst_case_all_direction_n: (grid.as_deref() == Some("in-place"))
                    .then(|| worst_case_all_direction(&rows)),
            }
        })
        .collect();
    let slices = |key: &dyn Fn(&Outcome) -> (f64, String)| -> Vec<Slice> {
        crate::sweep::group_sorted(&shared, |id| key(&sweeps[0].trials[*id]))
            .into_iter()
            .map(|(value, ids)| Slice {
                value,
                trials: ids.len(),
                survived: sweeps.iter().map(|s| ids.iter().filter(|id| s.trials[***id].survived).count()).collect(),
            })
            .collect()
    };
    let fmt = |x: f64| format!("{x}");
    let by_force_n = slices(&|r| (r.force_n, fmt(r.force_n)));
    let by_side = slices(&|r| (0.0, r.side.clone()));
    let by_height_m = slices(&|r| (r.height_m, fmt(r.height_m)));
    let by_vx_m_s = slices(&|r| (r.vx_m_s, fmt(r.vx_m_s)));
    let mut pairs = Vec::new();
    for i in 0..sweeps.len() {
        for j in i + 1..sweeps.len() {
            let only = |a: &SweepResult, b: &SweepResult| -> Vec<String> {
                shared
                    .iter()
                    .filter(|id| a.trials[**id].survived && !b.trials[**id].survived)
                    .map(|id| (*id).clone())
                    .collect()
            };
            let (only_a, only_b) = (only(&sweeps[i], &sweeps[j]), only(&sweeps[j], &sweeps[i]));
            let (a, b) = (&sweeps[i].trials, &sweeps[j].trials);
            let ending = |o: &Outcome| (o.survived, o.error, o.failure.clone());
            let differs: Vec<String> =
                shared.iter().filter(|id| ending(&a[**id]) != ending(&b[**id])).map(|id| (*id).clone()).collect();
            let hashed: Vec<&&String> = shared
                .iter()
                .filter(|id| a[**id].trajectory_sha256.is_some() && b[**id].trajectory_sha256.is_some())
                .collect();
            let moved: Vec<String> = hashed
                .iter()
                .filter(|id| a[***id].trajectory_sha256 != b[***id].trajectory_sha256)
                .map(|id| (**id).clone())
                .collect();
            pairs.push(PairDifference {
                a: sweeps[i].label.clone(),
                b: sweeps[j].label.clone(),
                survived_only_by_a: only_a.len(),
                survived_only_by_b: only_b.len(),
                examples_only_a: only_a.into_iter().take(20).collect(),
                examples_only_b: only_b.into_iter().take(20).collect(),
                outcome_differs: differs.len(),
                examples_outcome_differs: differs.into_iter().take(20).collect(),
                trajectories_compared: hashed.len(),
                trajectory_differs: moved.len(),
                examples_trajectory_differs: moved.into_iter().take(20).collect(),
            });
        }
    }
    Ok(Comparison { shared_trials: shared.len(), sweeps: compared, by_force_n, by_side, by_height_m, by_vx_m_s, pairs })
}

/// The comparison as a text table: one column per sweep.
pub fn render(c: &Comparison) -> String {
    use std::fmt::Write;
    let width = c.sweeps.iter().map(|s| s.label.len()).max().unwrap_or(0).clamp(14, 40);
    let mut out = String::new();
    let _ = writeln!(out, "{} shared trials", c.shared_trials);
    let _ = write!(out, "{:<22}", "");
    for s in &c.sweeps {
        let _ = write!(out, " {:>width$}", s.label);
    }
    out.push('\n');
    let row = |out: &mut String, name: &str, cells: Vec<String>| {
        let _ = write!(out, "{name:<22}");
        for cell in cells {
            let _ = write!(out, " {cell:>width$}");
        }
        out.push('\n');
    };
    row(&mut out, "controller", c.sweeps.iter().map(|s| s.controller.clone().unwrap_or_else(|| "?".into())).collect());
    if c.sweeps.iter().any(|s| s.config_file.is_some()) {
        row(
            &mut out,
            "config",
            c.sweeps
                .iter()
                .map(|s| {
                    s.config_file.as_deref().map_or("default".into(), |f| {
                        Path::new(f).file_name().map_or(f.to_string(), |n| n.to_string_lossy().into_owned())
                    })
                })
                .collect(),
        );
    }
    row(
        &mut out,
        "safe set",
        c.sweeps.iter().map(|s| format!("{}/{} {:.1} %", s.survived, c.shared_trials, s.safe_set_pct)).collect(),
    );
    if c.sweeps.iter().any(|s| s.worst_case_all_direction_n.is_some()) {
        row(
            &mut out,
            "worst case",
            c.sweeps
                .iter()
                .map(|s| s.worst_case_all_direction_n.map_or("-".into(), |f| format!("{f} N all dirs")))
                .collect(),
        );
    }
    for (title, slices, unit) in [
        ("force", &c.by_force_n, " N"),
        ("side", &c.by_side, ""),
        ("height", &c.by_height_m, " m"),
        ("vx", &c.by_vx_m_s, " m/s"),
    ] {
        if slices.len() < 2 {
            continue;
        }
        for slice in slices {
            row(
                &mut out,
                &format!("{title} {}{unit}", slice.value),
                slice.survived.iter().map(|n| format!("{n}/{}", slice.trials)).collect(),
            );
        }
    }
    let kinds: BTreeSet<&String> = c.sweeps.iter().flat_map(|s| s.failures.keys()).collect();
    for kind in kinds {
        row(
            &mut out,
            &format!("fell: {kind}"),
            c.sweeps.iter().map(|s| s.failures.get(kind).copied().unwrap_or(0).to_string()).collect(),
        );
    }
    for p in &c.pairs {
        let _ = writeln!(
            out,
            "{} survived {} trials that {} did not; {} the other way",
            p.a, p.survived_only_by_a, p.b, p.survived_only_by_b
        );
        let _ = write!(out, "{} and {}: {} trials end differently", p.a, p.b, p.outcome_differs);
        if p.trajectories_compared > 0 {
            let _ = write!(out, "; {} of {} trajectories differ", p.trajectory_differs, p.trajectories_compared);
        }
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::sweep::csv_header;

    fn write_sweep(dir: &Path, controller: &str, rows: &[(&str, f64, bool, &str)]) {
        std::fs::create_dir_all(dir).unwrap();
        let mut csv = format!("{}\n", csv_header());
        for (id, force, survived, failure) in rows {
            let error = if *failure == "error" { "stack died" } else { "" };
            let failure = if *failure == "error" { "" } else { failure };
            csv += &format!(
                "{id},{force},left,-90,0.1,0.2,2,0,true,{survived},{failure},,0,0,0,0,1,1,{error},x.toml,,,\n"
            );
        }
        csv += "paper-cut-short,30,left"; // an interrupted row
        std::fs::write(dir.join("trials.csv"), csv).unwrap();
        let summary = serde_json::json!({ "grid": "paper", "controller": controller });
        std::fs::write(dir.join("summary.json"), summary.to_string()).unwrap();
    }

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("brace-compare-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    #[test]
    fn sweeps_are_compared_on_the_trials_they_share() {
        let root = scratch("shared");
        write_sweep(
            &root.join("a"),
            "hlip",
            &[("t1", 30.0, true, ""), ("t2", 30.0, false, "roll"), ("t3", 100.0, true, ""), ("t4", 100.0, true, "")],
        );
        // b has not run t4 yet, and fails t3 where a survives it.
        write_sweep(
            &root.join("b"),
            "srb-mpc-hlip",
            &[("t1", 30.0, true, ""), ("t2", 30.0, true, ""), ("t3", 100.0, false, "error")],
        );
        let c = compare(vec![load(&root.join("a")).unwrap(), load(&root.join("b")).unwrap()]).unwrap();
        assert_eq!(c.shared_trials, 3);
        assert_eq!((c.sweeps[0].survived, c.sweeps[1].survived), (2, 2));
        assert_eq!(c.sweeps[0].trials_in_dir, 4);
        assert_eq!(c.sweeps[1].controller.as_deref(), Some("srb-mpc-hlip"));
        assert_eq!(c.sweeps[0].failures.get("roll"), Some(&1));
        assert_eq!(c.sweeps[1].failures.get("error"), Some(&1));
        // 100 N sorts after 30 N.
        let forces: Vec<&str> = c.by_force_n.iter().map(|s| s.value.as_str()).collect();
        assert_eq!(forces, ["30", "100"]);
        assert_eq!(c.by_force_n[0].survived, [1, 2]);
        assert_eq!(c.by_force_n[1].survived, [1, 0]);
        assert_eq!((c.pairs[0].survived_only_by_a, c.pairs[0].survived_only_by_b), (1, 1));
        assert_eq!(c.pairs[0].examples_only_a, ["t3"]);
        assert_eq!((c.pairs[0].outcome_differs, c.pairs[0].trajectories_compared), (2, 0));
        assert_eq!(c.pairs[0].examples_outcome_differs, ["t2", "t3"]);
        let table = render(&c);
        assert!(table.contains("3 shared trials"), "{table}");
        assert!(table.contains("a survived 1 trials that b did not; 1 the other way"), "{table}");
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn trials_that_fell_differently_or_moved_differently_are_counted() {
        let root = scratch("endings");
        let row = |id: &str, failure: &str, hash: &str| {
            format!("{id},30,left,-90,0.1,0.2,2,0,true,false,{failure},2.5,0,0,0,0,1,1,,x.toml,,,{hash}\n")
        };
        for (dir, rows) in [
            ("a", [row("t1", "roll", "aa"), row("t2", "pitch", "bb"), row("t3", "roll", "cc")]),
            ("b", [row("t1", "roll", "aa"), row("t2", "roll", "bb"), row("t3", "roll", "dd")]),
        ] {
            std::fs::create_dir_all(root.join(dir)).unwrap();
            std::fs::write(root.join(dir).join("trials.csv"), format!("{}\n{}", csv_header(), rows.concat())).unwrap();
        }
        let c = compare_dirs(&[root.join("a"), root.join("b")]).unwrap();
        let p = &c.pairs[0];
        assert_eq!((p.survived_only_by_a, p.survived_only_by_b), (0, 0), "all fell");
        assert_eq!(p.examples_outcome_differs, ["t2"], "pitch against roll");
        assert_eq!((p.trajectories_compared, p.trajectory_differs), (3, 1));
        assert_eq!(p.examples_trajectory_differs, ["t3"], "the same ending, another motion");
        assert!(render(&c).contains("a and b: 1 trials end differently; 1 of 3 trajectories differ"), "{}", render(&c));
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn in_place_sweeps_are_compared_by_their_worst_case_force_too() {
        let root = scratch("in-place");
        write_sweep(
            &root.join("hlip"),
            "hlip",
            &[("f5", 5.0, true, ""), ("f10", 10.0, false, "com_drop"), ("f15", 15.0, true, "")],
        );
        write_sweep(
            &root.join("srb"),
            "srb-mpc-hlip",
            &[("f5", 5.0, true, ""), ("f10", 10.0, true, ""), ("f15", 15.0, true, "")],
        );
        for d in ["hlip", "srb"] {
            std::fs::write(root.join(d).join("summary.json"), r#"{"grid":"in-place"}"#).unwrap();
        }
        let c = compare(vec![load(&root.join("hlip")).unwrap(), load(&root.join("srb")).unwrap()]).unwrap();
        assert_eq!(c.sweeps[0].worst_case_all_direction_n, Some(5.0));
        assert_eq!(c.sweeps[1].worst_case_all_direction_n, Some(15.0));
        assert!(render(&c).contains("15 N all dirs"));
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn sweeps_of_different_grids_or_without_shared_trials_are_refused() {
        let root = scratch("refused");
        write_sweep(&root.join("a"), "hlip", &[("t1", 30.0, true, "")]);
        write_sweep(&root.join("b"), "hlip", &[("t2", 30.0, true, "")]);
        let err = compare(vec![load(&root.join("a")).unwrap(), load(&root.join("b")).unwrap()]).unwrap_err();
        assert!(err.to_string().contains("share no finished trial"), "{err}");
        std::fs::write(root.join("b/summary.json"), r#"{"grid":"in-place"}"#).unwrap();
        let err = compare(vec![load(&root.join("a")).unwrap(), load(&root.join("b")).unwrap()]).unwrap_err();
        assert!(err.to_string().contains("different grids"), "{err}");
        assert!(compare(vec![load(&root.join("a")).unwrap()]).is_err());
        assert!(load(&root.join("missing")).is_err());
        let _ = std::fs::remove_dir_all(&root);
    }
}
