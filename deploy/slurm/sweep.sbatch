#!/bin/bash
# One shard of a brace push sweep per task of a Slurm array job. Queue it with the merge that
# follows it through deploy/slurm/submit.sh, or alone (array indices from 0, `%` caps how many run
# at once):
#   BRACE_GRID=paper sbatch --array=0-7%4 deploy/slurm/sweep.sbatch
# Settings come from the environment sbatch exports: BRACE_ROOT (a brace checkout every node sees,
# set up once with ./brace; default: the directory you submit from), BRACE_GRID (paper),
# BRACE_CONTROLLER (srb-mpc-hlip), BRACE_SWEEP_DIR (BRACE_ROOT/sweeps/GRID; shard K writes
# shard-K/ in it), BRACE_CONFIG (a config file) and BRACE_SWEEP_ARGS (more `brace sweep` flags,
# e.g. --only 'v0\.5-').
#SBATCH --job-name=brace-sweep
#SBATCH --array=0-7%4
#SBATCH --cpus-per-task=2
#SBATCH --output=%x-%A_%a.out
set -euo pipefail
root="${BRACE_ROOT:-$SLURM_SUBMIT_DIR}"
grid="${BRACE_GRID:-paper}"
dir="${BRACE_SWEEP_DIR:-$root/sweeps/$grid}"
# A trial is one simulator and its services: one a core keeps the lockstep stacks from starving.
# shellcheck disable=SC2086  # BRACE_SWEEP_ARGS is a list of flags
exec env BRACE_NO_SETUP=1 "$root/brace" sweep --grid "$grid" --controller "${BRACE_CONTROLLER:-srb-mpc-hlip}" \
  --jobs "${SLURM_CPUS_PER_TASK:-1}" --shard slurm --out "$dir/shard-$SLURM_ARRAY_TASK_ID" --no-plots \
  ${BRACE_SWEEP_ARGS:-}
