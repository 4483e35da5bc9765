#!/usr/bin/env bash
# A one-node Slurm cluster on localhost (Debian's slurmctld, slurmd and munge), for the sweep's
# Slurm path (deploy/slurm/).
#   scripts/slurm.sh up     install what is missing (as root), start munged, slurmctld and slurmd
#   scripts/slurm.sh down   stop them
#   scripts/slurm.sh test   up; the smoke grid unsharded and as a 3-task array plus its merge
#                           (deploy/slurm/submit.sh); the two must agree trial for trial; down
# Its state, configuration and logs live in target/slurm. The daemons listen on loopback ports
# 16817 and 16818, so a cluster already on this machine is left alone. Needs root: elsewhere
# `test` skips with a message.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
state="$root/target/slurm"
export SLURM_CONF="$state/slurm.conf"

log() { echo "slurm.sh: $*" >&2; }

install_packages() {
  local missing=()
  for tool in slurmctld slurmd munged sbatch; do
    command -v "$tool" >/dev/null || missing+=("$tool")
  done
  [ ${#missing[@]} -eq 0 ] && return
  log "installing slurmctld, slurmd, slurm-client and munge"
  DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends slurmctld slurmd slurm-client munge >/dev/null
}

write_config() {
  mkdir -p "$state/spool" "$state/state"
  local cpus
  cpus="$(nproc)"
  cat >"$SLURM_CONF" <<CONF
# Written by scripts/slurm.sh: one node, this machine, on loopback.
ClusterName=brace-local
SlurmctldHost=localhost(127.0.0.1)
SlurmctldPort=16817
SlurmdPort=16818
SlurmUser=root
AuthType=auth/munge
CredType=cred/munge
StateSaveLocation=$state/state
SlurmdSpoolDir=$state/spool
SlurmctldPidFile=$state/slurmctld.pid
SlurmdPidFile=$state/slurmd.pid
SlurmctldLogFile=$state/slurmctld.log
SlurmdLogFile=$state/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
MpiDefault=none
ReturnToService=2
MailProg=/bin/true
NodeName=localhost NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=1000 State=UNKNOWN
PartitionName=local Nodes=localhost Default=YES MaxTime=INFINITE State=UP
CONF
}

up() {
  install_packages
  write_config
  if ! pgrep -x munged >/dev/null; then
    install -d -o munge -g munge -m 0755 /run/munge
    [ -s /etc/munge/munge.key ] || { mungekey --create --force && chown munge:munge /etc/munge/munge.key; }
    runuser -u munge -- /usr/sbin/munged
    echo started >"$state/munged.ours"
  fi
  slurmctld
  slurmd -N localhost
  local deadline=$((SECONDS + 60))
  until sinfo -h -N -o '%T' 2>/dev/null | grep -Eq '^(idle|mixed|allocated)'; do
    if [ $SECONDS -ge $deadline ]; then
      log "the node never came up; slurmctld.log and slurmd.log end:"
      tail -n 20 "$state/slurmctld.log" "$state/slurmd.log" >&2 || true
      return 1
    fi
    sleep 0.5
  done
  log "one-node cluster up ($(sinfo -h -o '%P %D node(s) %c CPUs %T'))"
}

down() {
  scancel --full --quiet --user=root 2>/dev/null || true
  for daemon in slurmd slurmctld; do
    local pidfile="$state/$daemon.pid"
    if [ -s "$pidfile" ]; then
      local pid
      pid="$(cat "$pidfile")"
      kill "$pid" 2>/dev/null || true
      for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
      rm -f "$pidfile"
    fi
  done
  if [ -e "$state/munged.ours" ]; then
    pkill -x munged || true
    rm -f "$state/munged.ours"
  fi
}

test_cluster() {
  if [ "$(id -u)" != 0 ]; then
    log "SKIPPED: the Slurm test installs and starts slurmctld, slurmd and munged, which needs root"
    return 0
  fi
  local started=$SECONDS work="$state/test"
  rm -rf "$work"
  mkdir -p "$work"
  trap down EXIT
  up
  local brace="$root/target/release/brace" controller=srb-mpc-hlip
  log "the smoke grid unsharded (--jobs 2)"
  BRACE_ROOT="$root" "$brace" sweep --grid smoke --controller "$controller" --jobs 2 --out "$work/whole" >/dev/null
  log "the smoke grid as a 3-task array (one CPU each) and its merge"
  local merge_job
  merge_job=$(BRACE_ROOT="$root" BRACE_GRID=smoke BRACE_CONTROLLER="$controller" BRACE_SWEEP_DIR="$work/sharded" \
    BRACE_MERGE_WAIT=1 "$root/deploy/slurm/submit.sh" 3 3 --cpus-per-task=1 --output="$work/%x-%A_%a.out") || {
    log "the merge job failed; job logs:"
    tail -n 30 "$work"/*.out >&2 || true
    return 1
  }
  log "merge job $merge_job done"
  "$brace" compare --json "$work/whole" "$work/sharded/merged" >"$work/comparison.json"
  "$root/.venv/bin/python" - "$work" <<'PY'
import csv, json, sys
from pathlib import Path

work = Path(sys.argv[1])
whole, merged = work / "whole", work / "sharded" / "merged"
pair = json.loads((work / "comparison.json").read_text())["pairs"][0]
shards = sorted((work / "sharded").glob("shard-*"))
assert [json.loads((s / "sweep.json").read_text())["shard"] for s in shards] == [
    {"index": k, "count": 3} for k in range(3)
], "three array tasks, shards 0/3, 1/3 and 2/3"
def rows(d):
    timing = {"wall_s", "rtf", "scenario_file"}
    return {r["id"]: {k: v for k, v in r.items() if k not in timing} for r in csv.DictReader((d / "trials.csv").open())}
a, b = rows(whole), rows(merged)
assert len(a) == 12 and a == b, "the merged trials equal the unsharded ones, every column but timing"
assert pair["outcome_differs"] == 0 and (pair["trajectories_compared"], pair["trajectory_differs"]) == (12, 0), pair
s = json.loads((merged / "summary.json").read_text())
assert s["missing_trials"] == [] and s["merged_shards"] == 3, s
for name in ("safe_set.svg",):
    assert (whole / name).read_bytes() == (merged / name).read_bytes(), f"{name} differs"
print(f"slurm.sh: merged {len(b)} trials equal the unsharded sweep's (outcomes, metrics, trajectory hashes, figure)",
      file=sys.stderr)
PY
  log "PASSED in $((SECONDS - started)) s"
}

case "${1:-}" in
  up) up ;;
  down) down ;;
  test) test_cluster ;;
  *) echo "usage: scripts/slurm.sh up|down|test" >&2; exit 2 ;;
esac
