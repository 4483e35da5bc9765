#!/bin/bash
# Queues a brace push sweep on Slurm: SHARDS array tasks (one shard each, at most CONCURRENT at a
# time) and the merge, which runs once all of them succeeded.
#   deploy/slurm/submit.sh SHARDS [CONCURRENT] [MORE SBATCH FLAGS FOR BOTH JOBS...]
# e.g. BRACE_GRID=paper deploy/slurm/submit.sh 8 4 --partition=batch
# The environment settings are sweep.sbatch's (BRACE_ROOT, BRACE_GRID, BRACE_CONTROLLER,
# BRACE_SWEEP_DIR, BRACE_CONFIG, BRACE_SWEEP_ARGS). BRACE_MERGE_WAIT=1 waits for the merge and
# exits with its status.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
shards="${1:?usage: submit.sh SHARDS [CONCURRENT] [SBATCH FLAGS...]}"
cap="${2:-$shards}"
shift $(($# < 2 ? $# : 2))
[ "$shards" -ge 1 ] 2>/dev/null || { echo "submit.sh: SHARDS must be a positive number, not $shards" >&2; exit 2; }
export BRACE_ROOT="${BRACE_ROOT:-$(cd "$here/../.." && pwd)}"
array=$(sbatch --parsable "$@" --array="0-$((shards - 1))%$cap" "$here/sweep.sbatch")
array="${array%%;*}"
wait_flag=()
[ "${BRACE_MERGE_WAIT:-0}" = 1 ] && wait_flag=(--wait)
echo "brace sweep: array job $array ($shards shards, $cap at a time); merge after it" >&2
exec sbatch --parsable "$@" "${wait_flag[@]}" --dependency="afterok:$array" --kill-on-invalid-dep=yes "$here/merge.sbatch"
