"""The sweep's Kubernetes Jobs (deploy/k8s/) read and run the way a cluster runs them, for tests.

`python scripts/k8s_jobs.py run --engine DOCKER --results DIR [--set NAME=VALUE ...]` runs every
index of sweep-job.yaml's Indexed Job, one container at a time, in the Job's image with the Job's
command, arguments and environment (JOB_COMPLETION_INDEX set as the Job controller sets it; NAME=VALUE
overrides an env entry, e.g. a small grid), DIR mounted at the Job's volume mount; then merge-job.yaml
the same way. Host networking, as every brace container. Prints the merged summary as JSON.
"""

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import yaml

DEPLOY = Path(__file__).resolve().parent.parent / "deploy" / "k8s"


def job(path: Path) -> dict:
    """The one Job in a manifest file (it may also hold other objects, such as the volume claim)."""
    jobs = [d for d in yaml.safe_load_all(path.read_text()) if d and d.get("kind") == "Job"]
    assert len(jobs) == 1, f"{path}: expected one Job, found {len(jobs)}"
    return jobs[0]


def container(spec: dict) -> dict:
    containers = spec["spec"]["template"]["spec"]["containers"]
    assert len(containers) == 1, "one container a pod"
    return containers[0]


def env_of(c: dict, overrides: dict[str, str]) -> dict[str, str]:
    env = {e["name"]: str(e["value"]) for e in c.get("env", [])}
    unknown = set(overrides) - set(env)
    assert not unknown, f"no such env entry in the Job: {sorted(unknown)}"
    return env | overrides


def mount_path(c: dict) -> str:
    (mount,) = c["volumeMounts"]
    return mount["mountPath"]


def docker_run(engine: str, c: dict, env: dict[str, str], results: Path) -> subprocess.CompletedProcess:
    args = [engine, "run", "--rm", "--network", "host", "-v", f"{results}:{mount_path(c)}"]
    for name, value in env.items():
        args += ["-e", f"{name}={value}"]
    args += ["--entrypoint", c["command"][0], c["image"], *c["command"][1:], *c.get("args", [])]
    return subprocess.run(args, capture_output=True, text=True, timeout=900)


def run(engine: str, results: Path, overrides: dict[str, str]) -> dict:
    sweep = job(DEPLOY / "sweep-job.yaml")
    c = container(sweep)
    env = env_of(c, overrides)
    shards = int(env["BRACE_SHARDS"])
    started = time.monotonic()
    for index in range(shards):
        done = docker_run(engine, c, env | {"JOB_COMPLETION_INDEX": str(index)}, results)
        assert done.returncode == 0, f"pod {index} failed ({done.returncode}):\n{done.stderr[-3000:]}"
    merge = container(job(DEPLOY / "merge-job.yaml"))
    done = docker_run(engine, merge, env_of(merge, {"BRACE_GRID": env["BRACE_GRID"]}), results)
    assert done.returncode == 0, f"the merge failed ({done.returncode}):\n{done.stderr[-3000:]}"
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    print(
        f"[k8s] {shards} indexed pods and the merge in {time.monotonic() - started:.0f} s: "
        f"{summary['trials']} trials, {summary['survived']} survived, missing {summary['missing_trials']}",
        file=sys.stderr,
    )
    return summary


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--engine", required=True)
    r.add_argument("--results", type=Path, required=True)
    r.add_argument("--set", action="append", default=[], metavar="NAME=VALUE")
    a = parser.parse_args()
    overrides = dict(s.split("=", 1) for s in a.set)
    a.results.mkdir(parents=True, exist_ok=True)
    print(json.dumps(run(a.engine, a.results.resolve(), overrides)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
