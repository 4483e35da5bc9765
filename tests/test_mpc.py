"""The SRB-MPC: its QPs cross-checked against an independent solver, and walking with srb-mpc-hlip."""

import json
import subprocess

import numpy as np
import quadprog

from .test_closed_loop import BRACE, env


def solve_with_quadprog(qp: dict) -> np.ndarray:
    """min ½ xᵀPx + qᵀx s.t. A[:n_eq] x = b[:n_eq], A[n_eq:] x ≤ b[n_eq:] (Clarabel's form), by
    Goldfarb-Idnani. P is only semidefinite (a zero yaw weight): a 1e-9 ridge makes it definite."""
    p = np.array(qp["P"])
    p = 0.5 * (p + p.T) + 1e-9 * np.eye(len(p))
    a, b, n_eq = np.array(qp["A"]), np.array(qp["b"]), qp["n_eq"]
    # quadprog: min ½ xᵀGx − aᵀx s.t. Cᵀx ≥ b, the first meq rows equalities.
    c = np.vstack([a[:n_eq], -a[n_eq:]]).T
    rhs = np.concatenate([b[:n_eq], -b[n_eq:]])
    return quadprog.solve_qp(p, -np.array(qp["q"]), c, rhs, meq=n_eq)[0]


def test_clarabel_agrees_with_quadprog_on_recorded_qps(tmp_path):
    """QPs of a pushed walk's states (double support, single support, a hand on a wall), as the MPC
    builds them, solved again by quadprog: the optima agree to 1e-4 relative (2-norm)."""
    out = subprocess.run(
        [
            str(BRACE),
            "bench",
            "mpc",
            "--json",
            "--formulation",
            "sparse",
            "--every",
            "40",
            "--no-time-limit",
            "--dump-qp",
            str(tmp_path),
            "--dump-count",
            "4",
        ],
        env=env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    bench = json.loads(out.stdout)["formulations"]["sparse"]
    for case in ("double_support", "single_support", "hand_contact"):
        assert bench[case]["solves"] > 0 and bench[case]["failed"] == 0, bench[case]
    dumps = sorted(tmp_path.glob("*.json"))
    assert len(dumps) == 12, [d.name for d in dumps]
    for path in dumps:
        qp = json.loads(path.read_text())
        clarabel = np.array(qp["x"])
        reference = solve_with_quadprog(qp)
        # Relative in the 2-norm: an interior-point optimum sits a little off the bounds it touches
        # (the hand's 5 N minimum push comes out up to 0.03 N above it).
        relative = np.linalg.norm(clarabel - reference) / np.linalg.norm(reference)
        assert relative <= 1e-4, f"{path.name}: Clarabel and quadprog differ by {relative:.2e} relative"


def test_srb_mpc_hlip_walks_10_s_at_0_3_m_s_steadily_with_every_solve_answered(tmp_path):
    out = subprocess.run(
        [
            str(BRACE),
            "run",
            "--scenario",
            "walk",
            "--controller",
            "srb-mpc-hlip",
            "--vx",
            "0.3",
            "--duration",
            "10",
            "--json",
        ],
        env=env(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    assert s["fell"] is False, s
    assert s["controller"] == "srb-mpc-hlip"
    assert s["vx_rmse_m_s"] < 0.1, s
    # The steadier stance leg and the touchdown solve: the settled roll-rate band was -0.038 ..
    # +0.038 rad/s here (-0.038 .. +0.054 without the touchdown solve), -0.31 .. +0.30 with hlip's
    # baseline law.
    band = max(-s["roll_rate_settled_min_rad_s"], s["roll_rate_settled_max_rad_s"])
    assert band < 0.15, s
    # 250 Hz over 10 s, one more at each touchdown between MPC ticks (at most one a step, 3 a
    # second: [mpc] solve_on_stance_switch), every solve answered.
    assert 2500 < s["mpc_solves"] <= 2530 and s["mpc_failed_solves"] == 0, s


def walk_0_5_m_s(*config: str) -> dict:
    out = subprocess.run(
        [str(BRACE), *config, "run", "--scenario", "walk", "--controller", "srb-mpc-hlip"]
        + ["--vx", "0.5", "--duration", "10", "--json"],
        env=env(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_paper_roll_band_config_walks_at_0_5_m_s_near_the_papers_band():
    """config/paper-roll-band.toml (opt-in): the settled roll-rate band at 0.5 m/s was -0.0241 ..
    +0.0232 rad/s (the paper's ±0.025), the defaults' -0.046 .. +0.047. The bounds leave room for
    another CPU's rounding; one extra MPC solve per touchdown between MPC ticks."""
    s = walk_0_5_m_s("--config", "config/paper-roll-band.toml")
    assert s["fell"] is False and s["mpc_failed_solves"] == 0, s
    band = max(-s["roll_rate_settled_min_rad_s"], s["roll_rate_settled_max_rad_s"])
    assert band < 0.03, s
    assert s["vx_rmse_m_s"] < 0.05, s
    # 2500 on the 250 Hz ticks, and at most one more per step (3 a second).
    assert 2500 < s["mpc_solves"] <= 2530, s
