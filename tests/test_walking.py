"""HLIP walking and the push sweep, through the CLI (small real versions of the long runs)."""

import csv
import json

from .test_closed_loop import brace, run_json


def test_hlip_walks_10_s_at_0_3_m_s_and_tracks_the_command(tmp_path):
    path = tmp_path / "walk.csv"
    out = run_json(
        "--scenario", "walk", "--controller", "hlip", "--vx", "0.3", "--duration", "10", "--truth-csv", str(path)
    )
    assert out["fell"] is False, out
    assert out["vx_rmse_m_s"] < 0.1, out
    rows = list(csv.DictReader(path.open()))
    distance = float(rows[-1]["com_x_m"]) - float(rows[0]["com_x_m"])
    assert 2.0 < distance < 3.4, f"10 s at 0.3 m/s (after the 0.75 s ramp) walks about 2.8 m, not {distance:.2f}"
    # The estimator never sees truth, yet follows it.
    assert out["estimator_roll_pitch_rmse_rad"] < 0.01
    assert out["estimator_com_velocity_rmse_m_s"] < 0.05, "the issue's accuracy target"


def test_a_nan_velocity_command_is_refused_and_the_walk_goes_on():
    # cmd/velocity is checked by the control service (unit-tested in brace-control's CommandSource);
    # here the CLI refuses out-of-range constant commands before any stack starts.
    bad = brace("run", "--scenario", "walk", "--vx", "nan", "--json", check=False)
    assert bad.returncode != 0 and "--vx NaN is outside" in bad.stderr


def test_smoke_sweep_writes_rows_summary_figures_and_resumes(tmp_path):
    out_dir = tmp_path / "smoke"
    first = brace("sweep", "--grid", "smoke", "--controller", "hlip", "--jobs", "2", "--out", str(out_dir), timeout=600)
    summary = json.loads(first.stdout)
    assert summary["grid"] == "smoke" and summary["trials"] == 12 and summary["errors"] == 0
    assert summary["safe_set_pct"] == 100.0 * summary["survived"] / 12
    assert json.loads((out_dir / "summary.json").read_text()) == summary
    rows = list(csv.DictReader((out_dir / "trials.csv").open()))
    assert len(rows) == 12 and {r["survived"] for r in rows} <= {"true", "false"}
    for r in rows:
        assert (out_dir / "trials" / f"{r['id']}.toml").exists(), "every trial can be rerun alone"
        assert r["survived"] == "true" or r["failure"] in {
            "torso_contact",
            "roll",
            "pitch",
            "com_drop",
            "shoulder_contact",
        }
    for name in ("safe_set.png", "safe_set.svg"):
        assert (out_dir / name).stat().st_size > 1000
    # Rerun one trial alone from its scenario file: the same verdict.
    one = rows[0]
    again = run_json("--scenario", str(out_dir / "trials" / f"{one['id']}.toml"))
    assert str(not again["fell"]).lower() == one["survived"]
    # A restarted sweep skips finished trials.
    second = brace("sweep", "--grid", "smoke", "--jobs", "2", "--out", str(out_dir), "--no-plots", timeout=120)
    assert "12 already done, 0 to run" in second.stderr
    assert json.loads(second.stdout)["survived"] == summary["survived"]
    assert len(list(csv.DictReader((out_dir / "trials.csv").open()))) == 12


STEP_START_PUSH = r"^paper-f30-right-h0\.3-v0\.0-t2\.0$"


def test_a_lateral_push_as_a_step_starts_is_stepped_out_by_both_controllers_side_by_side(tmp_path):
    # One paper-grid trial chosen with --only: 30 N from the right for 0.2 s, 0.3 m above the CoM, at
    # 2.0 s as the left foot lifts. Its wide step lands early; before the stance switched at that
    # touchdown, the leg still swinging shoved the body back and both controllers fell about 1.2 s
    # after the push. Two controllers in one sweep: each its own directory, then the comparison.
    out_dir = tmp_path / "both"
    out = brace(
        *("sweep", "--grid", "paper", "--only", STEP_START_PUSH, "--controller", "hlip,srb-mpc-hlip"),
        *("--jobs", "1", "--out", str(out_dir), "--no-plots"),
    )
    both = json.loads(out.stdout)
    assert [s["controller"] for s in both["sweeps"]] == ["hlip", "srb-mpc-hlip"]
    for summary in both["sweeps"]:
        assert summary["trials"] == 1 and summary["only"] == STEP_START_PUSH and summary["errors"] == 0, summary
        assert summary["config_file"].endswith("brace.toml"), summary
        rows = list(csv.DictReader((out_dir / summary["controller"] / "trials.csv").open()))
        assert summary["survived"] == 1, rows
    comparison = json.loads((out_dir / "comparison.json").read_text())
    assert comparison == both["comparison"]
    assert comparison["shared_trials"] == 1
    assert [s["survived"] for s in comparison["sweeps"]] == [1, 1]
    assert comparison["by_force_n"] == [{"value": "30", "trials": 1, "survived": [1, 1]}]
    assert "1 shared trials" in out.stderr
    # The same table from the two directories afterwards.
    table = brace("compare", str(out_dir / "hlip"), str(out_dir / "srb-mpc-hlip")).stdout
    assert "1/1 100.0 %" in table and "hlip survived 0 trials that srb-mpc-hlip did not" in table, table
    # Resumed with nothing left to run, the MPC's totals still cover the trial (trials.csv keeps them).
    hlip, srb = both["sweeps"]
    assert (hlip["mpc_solves"], hlip["mpc_counted_trials"]) == (None, 0), hlip
    assert srb["mpc_solves"] > 1000 and srb["mpc_failed_solves"] == 0 and srb["mpc_counted_trials"] == 1, srb
    again = brace(
        *("sweep", "--grid", "paper", "--only", STEP_START_PUSH, "--controller", "hlip,srb-mpc-hlip"),
        *("--jobs", "1", "--out", str(out_dir), "--no-plots"),
    )
    assert "1 already done, 0 to run" in again.stderr
    resumed = json.loads(again.stdout)["sweeps"][1]
    assert (resumed["mpc_solves"], resumed["mpc_counted_trials"]) == (srb["mpc_solves"], 1), resumed


def test_a_sweep_filter_that_matches_nothing_is_refused(tmp_path):
    out = brace("sweep", "--grid", "smoke", "--only", "no-such-trial", "--out", str(tmp_path / "x"), check=False)
    assert out.returncode != 0 and "matches no trial" in out.stderr
