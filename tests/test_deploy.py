"""The sweep on a cluster: deploy/k8s/'s Jobs and deploy/slurm/'s scripts run their command lines here.

What runs in a cluster is the same `brace sweep --shard ...` command: each index's command line is run
on this machine (with `--list`, or on a few trials), and together the shards must make the unsharded
sweep. scripts/slurm.sh test submits the same scripts to a real one-node Slurm; scripts/containers.sh
test runs the k8s Jobs' pods in the brace-sweep image.
"""

import importlib.util
import json
import os
import subprocess
from pathlib import Path

import yaml

from .test_closed_loop import BRACE, REPO, brace, env

K8S = REPO / "deploy" / "k8s"
SLURM = REPO / "deploy" / "slurm"

# The Job readers the container test uses too (scripts/k8s_jobs.py), so both read the files alike.
_spec = importlib.util.spec_from_file_location("k8s_jobs", REPO / "scripts" / "k8s_jobs.py")
k8s_jobs = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(k8s_jobs)
the_job, container_of = k8s_jobs.job, k8s_jobs.container


def env_of(c: dict) -> dict:
    return k8s_jobs.env_of(c, {})


def run_pod(c: dict, tmp_path: Path, index: int | None = None, results: Path | None = None, **overrides: str):
    """The container's command, as the Job runs it, on this machine: `brace` on PATH, the Job's env
    (with `overrides`), JOB_COMPLETION_INDEX as the Job controller sets it, and the volume's mount
    path replaced by `results`."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(exist_ok=True)
    if not (bin_dir / "brace").exists():
        (bin_dir / "brace").symlink_to(BRACE)
    pod_env = env() | env_of(c) | overrides | {"PATH": f"{bin_dir}:{os.environ['PATH']}"}
    if index is not None:
        pod_env["JOB_COMPLETION_INDEX"] = str(index)
    mount = k8s_jobs.mount_path(c)
    args = [a.replace(mount, str(results)) if results else a for a in c["args"]]
    return subprocess.run([*c["command"], *args], env=pod_env, capture_output=True, text=True, timeout=600)


def test_the_k8s_sweep_is_an_indexed_job_of_the_sweep_image_on_a_shared_volume():
    docs = [d for d in yaml.safe_load_all((K8S / "sweep-job.yaml").read_text()) if d]
    job = the_job(K8S / "sweep-job.yaml")
    spec = job["spec"]
    c = container_of(job)
    assert spec["completionMode"] == "Indexed"
    assert spec["completions"] == int(env_of(c)["BRACE_SHARDS"]), "one shard per completion index"
    assert 1 <= spec["parallelism"] <= spec["completions"]
    assert job["spec"]["template"]["spec"]["restartPolicy"] == "Never"
    assert c["image"] == "brace-sweep:latest" and (REPO / "docker" / "Dockerfile.sweep").is_file()
    assert "sweep" in (REPO / "scripts" / "containers.sh").read_text().split("for image in ")[1].split(";")[0]
    (args,) = c["args"]
    assert "--shard k8s --shards" in args and '--out "/results/' in args and "$JOB_COMPLETION_INDEX" in args
    # --jobs matches the CPUs the pod asks for.
    assert f"--jobs {c['resources']['requests']['cpu']}" in args
    (claim,) = [d for d in docs if d["kind"] == "PersistentVolumeClaim"]
    (volume,) = job["spec"]["template"]["spec"]["volumes"]
    assert volume["persistentVolumeClaim"]["claimName"] == claim["metadata"]["name"]
    assert "ReadWriteMany" in claim["spec"]["accessModes"], "every pod writes its shard to one volume"
    merge = the_job(K8S / "merge-job.yaml")
    m = container_of(merge)
    assert m["image"] == c["image"] and m["volumeMounts"] == c["volumeMounts"]
    assert merge["spec"]["template"]["spec"]["volumes"] == job["spec"]["template"]["spec"]["volumes"]
    assert env_of(m)["BRACE_GRID"] == env_of(c)["BRACE_GRID"]
    assert "brace sweep merge" in m["args"][0]


def test_each_index_of_the_k8s_job_runs_its_own_shard_and_together_they_make_the_grid(tmp_path):
    job = the_job(K8S / "sweep-job.yaml")
    c = container_of(job)
    grid = env_of(c)["BRACE_GRID"]
    whole = brace("sweep", "--grid", grid, "--list").stdout.split()
    seen: list[str] = []
    for index in range(job["spec"]["completions"]):
        pod = run_pod(c, tmp_path, index, BRACE_SWEEP_ARGS="--list")
        assert pod.returncode == 0, pod.stderr
        ids = pod.stdout.split()
        assert abs(len(ids) - len(whole) / job["spec"]["completions"]) <= 1, "balanced shards"
        seen += ids
    assert sorted(seen) == sorted(whole) and len(set(seen)) == len(whole), "each trial in exactly one pod"
    without_index = run_pod(c, tmp_path, None, BRACE_SWEEP_ARGS="--list")
    assert without_index.returncode != 0 and "JOB_COMPLETION_INDEX" in without_index.stderr


def test_the_k8s_pods_and_merge_job_write_the_unsharded_sweep(tmp_path):
    # Two pods of two trials each (hlip, the first 4 smoke trials: each pod's second trial runs on its
    # warm stack), the merge Job's command, and the same sweep unsharded on a fresh stack per trial:
    # brace compare finds them equal, outcomes and trajectories.
    c, m = container_of(the_job(K8S / "sweep-job.yaml")), container_of(the_job(K8S / "merge-job.yaml"))
    results = tmp_path / "results"
    small = {"BRACE_GRID": "smoke", "BRACE_CONTROLLER": "hlip", "BRACE_SHARDS": "2", "BRACE_SWEEP_ARGS": "--limit 4"}
    for index in range(2):
        pod = run_pod(c, tmp_path, index, results, **small)
        assert pod.returncode == 0, pod.stderr
    shard = json.loads((results / "smoke" / "shard-1" / "sweep.json").read_text())
    assert shard["shard"] == {"index": 1, "count": 2} and shard["grid"] == "smoke" and shard["limit"] == 4
    merged = run_pod(m, tmp_path, None, results, BRACE_GRID="smoke")
    assert merged.returncode == 0, merged.stderr
    summary = json.loads(merged.stdout)
    assert (summary["trials"], summary["merged_shards"], summary["missing_trials"]) == (4, 2, []), summary
    assert (results / "smoke" / "merged" / "safe_set.svg").is_file()
    whole = tmp_path / "whole"
    brace(
        *("sweep", "--grid", "smoke", "--limit", "4", "--controller", "hlip", "--out", str(whole)),
        *("--no-plots", "--fresh-stacks"),
    )
    pair = json.loads(brace("compare", "--json", str(whole), str(results / "smoke" / "merged")).stdout)["pairs"][0]
    assert pair["outcome_differs"] == 0 and (pair["trajectories_compared"], pair["trajectory_differs"]) == (4, 0), pair
    # A pod that never ran: the merge names its trials, still writes the rest, and fails.
    os.rename(results / "smoke" / "shard-1", tmp_path / "shard-1")
    partial = run_pod(m, tmp_path, None, results, BRACE_GRID="smoke")
    listed = brace("sweep", "--grid", "smoke", "--limit", "4", "--list").stdout.split()
    absent = [listed[1], listed[3]]
    assert partial.returncode == 1 and "2 missing" in partial.stderr and absent[0] in partial.stderr, partial.stderr
    assert json.loads((results / "smoke" / "merged" / "summary.json").read_text())["missing_trials"] == absent


def test_the_slurm_array_task_runs_its_shard_and_the_merge_waits_for_every_task(tmp_path):
    script = (SLURM / "sweep.sbatch").read_text()
    array = next(line for line in script.splitlines() if line.startswith("#SBATCH --array="))
    assert array.startswith("#SBATCH --array=0-") and "%" in array, "indices from 0, concurrency capped"
    submit = (SLURM / "submit.sh").read_text()
    assert '--dependency="afterok:$array"' in submit and "merge.sbatch" in submit
    whole = brace("sweep", "--grid", "smoke", "--list").stdout.split()
    seen: list[str] = []
    for task in range(3):
        task_env = env() | {
            "SLURM_ARRAY_TASK_ID": str(task),
            "SLURM_ARRAY_TASK_COUNT": "3",
            "SLURM_CPUS_PER_TASK": "1",
            "SLURM_SUBMIT_DIR": str(REPO),
            "BRACE_GRID": "smoke",
            "BRACE_SWEEP_DIR": str(tmp_path),
            "BRACE_SWEEP_ARGS": "--list",
        }
        out = subprocess.run(["bash", str(SLURM / "sweep.sbatch")], env=task_env, capture_output=True, text=True)
        assert out.returncode == 0, out.stderr
        seen += out.stdout.split()
    assert sorted(seen) == sorted(whole) and len(set(seen)) == len(whole)
