#!/bin/bash
# Joins the shards of a brace sweep (deploy/slurm/sweep.sbatch) into BRACE_SWEEP_DIR/merged:
# trials.csv, summary.json and the figures, as the sweep unsharded writes them. Queued by
# deploy/slurm/submit.sh to run after every array task succeeded (--dependency=afterok:ARRAY_JOB).
# It fails, after writing, when a trial is missing; summary.json's missing_trials names them.
#SBATCH --job-name=brace-sweep-merge
#SBATCH --cpus-per-task=1
#SBATCH --output=%x-%j.out
set -euo pipefail
root="${BRACE_ROOT:-$SLURM_SUBMIT_DIR}"
dir="${BRACE_SWEEP_DIR:-$root/sweeps/${BRACE_GRID:-paper}}"
exec env BRACE_NO_SETUP=1 "$root/brace" sweep merge --out "$dir/merged" "$dir"/shard-*
