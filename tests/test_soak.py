"""`brace soak`: two minutes of a busy user against `brace up` (pushes every 3-8 s, velocity changes,
a reset after each fall, requests it must refuse): no 5xx, nothing invalid accepted, no request
unanswered, no process restarted."""

import json
import subprocess

from .test_closed_loop import BRACE, env
from .test_up import running_stack


def test_a_two_minute_soak_gets_no_server_error_and_restarts_nothing(tmp_path):
    with running_stack(tmp_path, "--scenario", "corridor", "--controller", "srb-mpc-hlip") as up:
        out = subprocess.run(
            [str(BRACE), "soak", "--minutes", "2", "--url", up.url, "--seed", "3", "--json"],
            env=env(),
            capture_output=True,
            text=True,
            timeout=240,
        )
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout)
    assert r["api_5xx"] == 0 and r["bad_requests_accepted"] == 0 and r["api_unanswered"] == 0, r
    assert r["pushes"] >= 14 and r["bad_requests"] >= 1 and r["api_4xx"] >= r["bad_requests"], r
    assert r["resets"] == r["falls"] and r["restarts"] == 0, r
    # brace up and its simulator, each with its resident memory at both ends.
    assert len(r["rss_mb"]) >= 2 and all(m["end"] for m in r["rss_mb"].values()), r["rss_mb"]
    # Sampled each minute from the start: at least minutes 0 and 1 of the 2.
    assert all(len(m["per_minute"]) >= 2 and m["per_minute"][0] == m["start"] for m in r["rss_mb"].values())
    assert all(m["growth_pct"] is not None for m in r["rss_mb"].values()), r["rss_mb"]
    print(json.dumps({k: r[k] for k in ("pushes", "falls", "recoveries", "deadline_misses_per_min")}))
