//! `brace sweep merge --out DIR SHARD_DIR...`: the shards of one sweep (`brace sweep --shard K/N`,
//! one directory each, on one machine or many) as the directory the same sweep unsharded would
//! have written: its `trials.csv` rows in the grid's order, its scenario files, `summary.json` and,
//! drawn by the caller, its figures. Only wall times differ. Shards of different grids,
//! controllers, selections, configurations or commits are refused, as is a trial found twice with
//! different outcomes; trials no shard has are named, and the summary of the rest says so.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use crate::sweep::{
    self, CSV_COLUMNS, MANIFEST_FILE, SweepManifest, SweepSummary, TIMING_COLUMNS, column, csv_header,
    read_done_trials, read_rows,
};

/// A shard directory as read: its manifest, rows (every one of [`CSV_COLUMNS`]) and figures.
struct ShardDir {
    dir: PathBuf,
    manifest: SweepManifest,
    rows: Vec<Vec<String>>,
    /// `summary.json`'s wall time and jobs, where the shard finished.
    wall_s: Option<f64>,
    jobs: Option<usize>,
}

fn read_shard(dir: &Path) -> Result<ShardDir> {
    let manifest = SweepManifest::read(dir)?.with_context(|| {
        format!("{} has no {MANIFEST_FILE}: it is not the directory of a `brace sweep`", dir.display())
    })?;
    let (columns, mut rows) = read_rows(&dir.join("trials.csv"))?;
    for row in &mut rows {
        row.truncate(columns);
        row.resize(CSV_COLUMNS.len(), String::new());
    }
    let summary: Option<serde_json::Value> =
        std::fs::read_to_string(dir.join("summary.json")).ok().and_then(|s| serde_json::from_str(&s).ok());
    let field = |k: &str| summary.as_ref().and_then(|s| s.get(k)).and_then(|v| v.as_f64());
    Ok(ShardDir {
        dir: dir.to_path_buf(),
        manifest,
        rows,
        wall_s: field("wall_s"),
        jobs: field("jobs").map(|j| j as usize),
    })
}

/// The first column (timing aside) on which two rows of one trial disagree.
fn first_difference(a: &[String], b: &[String]) -> Option<(&'static str, String, String)> {
    CSV_COLUMNS
        .iter()
        .zip(a.iter().zip(b))
        .find(|(name, (x, y))| !TIMING_COLUMNS.contains(name) && x != y)
        .map(|(name, (x, y))| (*name, x.clone(), y.clone()))
}

/// What a merge wrote: the summary (with `missing_trials`), and where.
pub struct Merged {
    pub summary: SweepSummary,
    pub out: PathBuf,
}

/// Merges `shard_dirs` into `out` (see the module's documentation); the order of `shard_dirs`
/// does not matter.
pub fn merge(shard_dirs: &[PathBuf], out: &Path) -> Result<Merged> {
    anyhow::ensure!(!shard_dirs.is_empty(), "sweep merge needs at least one shard directory");
    let mut shards = shard_dirs.iter().map(|d| read_shard(d)).collect::<Result<Vec<_>>>()?;
    shards.sort_by(|a, b| a.dir.cmp(&b.dir));
    let out_abs = std::path::absolute(out)?;
    for s in &shards {
        anyhow::ensure!(
            std::path::absolute(&s.dir)? != out_abs,
            "--out {} is one of the shards: merge into a directory of its own",
            out.display()
        );
    }
    let first = &shards[0];
    for s in &shards[1..] {
        if let Some((field, a, b)) = first.manifest.differs_from(&s.manifest) {
            anyhow::bail!(
                "{} and {} are not shards of one sweep: {field} {a} against {b}",
                first.dir.display(),
                s.dir.display()
            );
        }
    }
    let manifest = SweepManifest { shard: None, ..first.manifest.clone() };
    let selection = sweep::select_trials(&manifest.grid, manifest.only.as_deref(), manifest.limit, None)?;
    let selected: std::collections::HashSet<&str> = selection.iter().map(|t| t.id.as_str()).collect();

    // Every trial once: the same trial from two shards (a shard run twice, or a rerun) must agree.
    let mut found: BTreeMap<String, (&ShardDir, &Vec<String>)> = BTreeMap::new();
    for s in &shards {
        for row in &s.rows {
            let id = column(row, "id");
            anyhow::ensure!(
                selected.contains(id),
                "{} holds trial {id}, which the {} sweep does not select",
                s.dir.display(),
                manifest.grid
            );
            if let Some((other, earlier)) = found.get(id) {
                if let Some((name, a, b)) = first_difference(earlier, row) {
                    anyhow::bail!(
                        "trial {id} is in {} and {} with different outcomes ({name} {a:?} against {b:?}): \
                         remove one of its rows, or rerun it",
                        other.dir.display(),
                        s.dir.display()
                    );
                }
                continue;
            }
            found.insert(id.to_string(), (s, row));
        }
    }

    std::fs::create_dir_all(out.join("trials")).with_context(|| format!("create {}", out.display()))?;
    match SweepManifest::read(out)? {
        Some(existing) if existing != manifest => {
            anyhow::bail!("{} holds another sweep's merge: use another --out, or remove it", out.display())
        }
        _ => manifest.write(out)?,
    }
    let scenario_column = CSV_COLUMNS.iter().position(|c| *c == "scenario_file").expect("a column");
    let mut csv = format!("{}\n", csv_header());
    let mut missing = Vec::new();
    for trial in &selection {
        let Some((shard, row)) = found.get(&trial.id) else {
            missing.push(trial.id.clone());
            continue;
        };
        let name = format!("{}.toml", trial.id);
        let scenario = out.join("trials").join(&name);
        let source = shard.dir.join("trials").join(&name);
        std::fs::copy(&source, &scenario).with_context(|| format!("copy {}", source.display()))?;
        let mut row = (*row).clone();
        row[scenario_column] = scenario.display().to_string();
        csv += &row.join(",");
        csv.push('\n');
    }
    let csv_path = out.join("trials.csv");
    let mut file = std::fs::File::create(&csv_path).with_context(|| format!("write {}", csv_path.display()))?;
    file.write_all(csv.as_bytes())?;
    let outcomes = read_done_trials(&csv_path)?.outcomes;
    let wall_s = shards.iter().filter_map(|s| s.wall_s).fold(0.0, f64::max);
    let jobs = shards.iter().filter_map(|s| s.jobs).max().unwrap_or(1);
    let mut summary = sweep::summarize(&manifest, &outcomes, wall_s, jobs);
    summary.merged_shards = Some(shards.len());
    summary.missing_trials = Some(missing);
    std::fs::write(out.join("summary.json"), serde_json::to_string_pretty(&summary)? + "\n")?;
    Ok(Merged { summary, out: out.to_path_buf() })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sweep::{Shard, config_sha256};
    use brace_core::config::BraceConfig;

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("brace-merge-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    fn manifest(shard: Option<Shard>) -> SweepManifest {
        SweepManifest {
            grid: "smoke".into(),
            controller: "hlip".into(),
            only: None,
            limit: None,
            shard,
            config_file: None,
            config_sha256: config_sha256(&BraceConfig::default()),
            commit: "abc".into(),
        }
    }

    /// A row of `trials.csv` for a smoke trial, as a sweep in `dir` writes it.
    fn row(dir: &Path, trial: &sweep::Trial, survived: bool, wall_s: f64) -> String {
        let failure = if survived { "" } else { "roll" };
        let scenario = dir.join("trials").join(format!("{}.toml", trial.id));
        format!(
            "{},{},{},{},{},{},{},{},{},{survived},{failure},,0.1,0.1,0.01,0,{wall_s},2,,{},1500,0,hash-{}",
            trial.id,
            trial.force_n,
            trial.side,
            trial.direction_deg,
            trial.height_m,
            trial.vx_m_s,
            trial.push_t_s,
            trial.phase,
            trial.walls,
            scenario.display(),
            trial.id
        )
    }

    /// Writes a sweep directory of `trials` (survived where `survives` says), finished or not.
    fn write_dir(
        dir: &Path,
        manifest: &SweepManifest,
        trials: &[sweep::Trial],
        survives: impl Fn(&str) -> bool,
        wall_s: f64,
    ) {
        std::fs::create_dir_all(dir.join("trials")).unwrap();
        manifest.write(dir).unwrap();
        let mut csv = format!("{}\n", csv_header());
        for t in trials {
            std::fs::write(
                dir.join("trials").join(format!("{}.toml", t.id)),
                brace_core::scenario::to_toml(&t.scenario("hlip")),
            )
            .unwrap();
            csv += &row(dir, t, survives(&t.id), wall_s);
            csv.push('\n');
        }
        std::fs::write(dir.join("trials.csv"), csv).unwrap();
        let outcomes = read_done_trials(&dir.join("trials.csv")).unwrap().outcomes;
        let summary = sweep::summarize(manifest, &outcomes, 10.0 * wall_s, 2);
        std::fs::write(dir.join("summary.json"), serde_json::to_string(&summary).unwrap()).unwrap();
    }

    fn shard(k: usize, n: usize) -> Option<Shard> {
        Some(Shard { index: k, count: n })
    }

    fn survives(id: &str) -> bool {
        !id.contains("f100")
    }

    /// The unsharded sweep and its three shards, written by hand with the outcomes of `survives`.
    fn sweep_and_shards(root: &Path) -> Vec<PathBuf> {
        let whole = sweep::select_trials("smoke", None, None, None).unwrap();
        write_dir(&root.join("whole"), &manifest(None), &whole, survives, 3.0);
        (0..3)
            .map(|k| {
                let dir = root.join(format!("shard-{k}"));
                let part = sweep::select_trials("smoke", None, None, shard(k, 3)).unwrap();
                write_dir(&dir, &manifest(shard(k, 3)), &part, survives, 4.0 + k as f64);
                dir
            })
            .collect()
    }

    /// `trials.csv` without its timing columns, as (id → fields).
    fn rows_without_timing(dir: &Path) -> BTreeMap<String, Vec<String>> {
        let (_, rows) = read_rows(&dir.join("trials.csv")).unwrap();
        rows.into_iter()
            .map(|r| {
                let kept =
                    CSV_COLUMNS.iter().zip(&r).filter(|(c, _)| !TIMING_COLUMNS.contains(c)).map(|(_, v)| v.clone());
                (r[0].clone(), kept.collect())
            })
            .collect()
    }

    #[test]
    fn merged_shards_are_the_unsharded_sweep_whatever_the_order_of_the_arguments() {
        let root = scratch("order");
        let shards = sweep_and_shards(&root);
        let whole = rows_without_timing(&root.join("whole"));
        let whole_summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(root.join("whole/summary.json")).unwrap()).unwrap();
        let mut texts = Vec::new();
        for (i, order) in [[0, 1, 2], [2, 0, 1], [1, 2, 0]].into_iter().enumerate() {
            let out = root.join(format!("merged-{i}"));
            let args: Vec<PathBuf> = order.iter().map(|&k| shards[k].clone()).collect();
            let merged = merge(&args, &out).unwrap();
            assert_eq!(merged.summary.missing_trials.as_deref(), Some(&[][..]));
            assert_eq!(rows_without_timing(&out), whole, "the same rows");
            let summary = serde_json::to_value(&merged.summary).unwrap();
            for key in [
                "trials",
                "survived",
                "safe_set_pct",
                "by_force_n",
                "by_side",
                "by_height_m",
                "by_vx_m_s",
                "mpc_solves",
            ] {
                assert_eq!(summary[key], whole_summary[key], "{key}");
            }
            assert_eq!(summary["wall_s"], 60.0, "the longest shard's");
            let ids: Vec<String> =
                read_rows(&out.join("trials.csv")).unwrap().1.into_iter().map(|r| r[0].clone()).collect();
            let grid: Vec<String> = sweep::smoke_grid().into_iter().map(|t| t.id).collect();
            assert_eq!(ids, grid, "rows in the grid's order");
            for id in &ids {
                assert!(out.join("trials").join(format!("{id}.toml")).is_file());
            }
            let text =
                std::fs::read_to_string(out.join("trials.csv")).unwrap().replace(&format!("merged-{i}"), "merged");
            texts.push(text);
        }
        assert!(texts.windows(2).all(|w| w[0] == w[1]), "the same file from any order");
        // A merged directory is a sweep directory: brace compare takes it.
        let c = crate::compare::compare_dirs(&[root.join("whole"), root.join("merged-0")]).unwrap();
        assert_eq!((c.shared_trials, c.pairs[0].outcome_differs, c.pairs[0].trajectory_differs), (12, 0, 0));
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn a_missing_shard_is_named_and_the_partial_summary_says_so() {
        let root = scratch("missing");
        let shards = sweep_and_shards(&root);
        let merged = merge(&shards[..2], &root.join("partial")).unwrap();
        let expected: Vec<String> =
            sweep::select_trials("smoke", None, None, shard(2, 3)).unwrap().into_iter().map(|t| t.id).collect();
        assert_eq!(merged.summary.missing_trials, Some(expected));
        assert_eq!(merged.summary.trials, 8);
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn shards_of_different_sweeps_or_disagreeing_trials_are_refused() {
        let root = scratch("refused");
        let shards = sweep_and_shards(&root);
        let part = sweep::select_trials("smoke", None, None, shard(1, 3)).unwrap();
        for (name, other, needle) in [
            ("commit", SweepManifest { commit: "def".into(), ..manifest(shard(1, 3)) }, "commit"),
            ("grid", SweepManifest { grid: "paper".into(), ..manifest(shard(1, 3)) }, "grid"),
            ("config", SweepManifest { config_sha256: "0".into(), ..manifest(shard(1, 3)) }, "config"),
            ("controller", SweepManifest { controller: "srb-mpc-hlip".into(), ..manifest(shard(1, 3)) }, "controller"),
        ] {
            let dir = root.join(format!("other-{name}"));
            write_dir(&dir, &other, &part, survives, 1.0);
            let err = merge(&[shards[0].clone(), dir], &root.join("out")).err().expect("refused").to_string();
            assert!(err.contains("not shards of one sweep") && err.contains(needle), "{err}");
        }
        // The same trial twice: agreeing (a shard given twice) is fine, disagreeing is refused.
        merge(&[shards[0].clone(), shards[1].clone(), shards[1].clone(), shards[2].clone()], &root.join("twice"))
            .unwrap();
        let rerun = root.join("rerun");
        write_dir(&rerun, &manifest(shard(1, 3)), &part, |id| !survives(id), 1.0);
        let err = merge(&[shards[1].clone(), rerun], &root.join("out")).err().expect("refused").to_string();
        assert!(err.contains(&format!("trial {} is in", part[0].id)) && err.contains("survived"), "{err}");
        // A directory without a manifest is not a shard; a merge never writes into a shard.
        std::fs::create_dir_all(root.join("plain")).unwrap();
        assert!(merge(&[root.join("plain")], &root.join("out")).is_err());
        assert!(merge(&shards, &shards[0]).err().unwrap().to_string().contains("is one of the shards"));
        let _ = std::fs::remove_dir_all(&root);
    }
}
