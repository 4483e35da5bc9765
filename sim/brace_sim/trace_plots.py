"""Command vs estimate vs truth of one run (the paper's Fig. 3), from `brace run --truth-csv FILE`:
`python -m brace_sim.trace_plots FILE [--out STEM]` writes STEM.png and STEM.svg.

Velocities are in the heading frame (the truth and the estimate rotated by the truth's yaw), so a
forward command compares with forward motion while turning.
"""

import argparse
import csv
import math
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def column(rows: list[dict], key: str) -> list[float]:
    return [float(r[key]) if r[key] != "" else math.nan for r in rows]


def heading(vx: list[float], vy: list[float], yaw: list[float]) -> tuple[list[float], list[float]]:
    fx = [c * x + s * y for x, y, c, s in zip(vx, vy, map(math.cos, yaw), map(math.sin, yaw), strict=True)]
    fy = [-s * x + c * y for x, y, c, s in zip(vx, vy, map(math.cos, yaw), map(math.sin, yaw), strict=True)]
    return fx, fy


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="brace_sim.trace_plots", description=__doc__)
    ap.add_argument("csv", type=Path)
    ap.add_argument("--out", type=Path, default=None, help="output stem (default: the CSV's)")
    args = ap.parse_args(argv)
    with open(args.csv, newline="") as f:
        rows = list(csv.DictReader(f))
    t = column(rows, "t_s")
    yaw = column(rows, "yaw_rad")
    tvx, tvy = heading(column(rows, "com_vx_m_s"), column(rows, "com_vy_m_s"), yaw)
    evx, evy = heading(column(rows, "est_com_vx_m_s"), column(rows, "est_com_vy_m_s"), yaw)
    panels = [
        ("vx (m/s)", column(rows, "cmd_vx_m_s"), evx, tvx),
        ("vy (m/s)", column(rows, "cmd_vy_m_s"), evy, tvy),
        ("yaw rate (rad/s)", column(rows, "cmd_wz_rad_s"), column(rows, "est_wz_rad_s"), column(rows, "wz_rad_s")),
        ("roll (rad)", [0.0] * len(t), column(rows, "est_roll_rad"), column(rows, "roll_rad")),
    ]
    fig, axes = plt.subplots(len(panels), 1, figsize=(10, 9), sharex=True)
    for ax, (label, cmd, est, truth) in zip(axes, panels, strict=True):
        ax.plot(t, truth, color="0.6", lw=0.8, label="truth")
        ax.plot(t, est, color="tab:blue", lw=0.8, label="estimate")
        ax.plot(t, cmd, color="k", lw=1.5, label="command")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time (s)")
    fig.suptitle(f"{args.csv.name}: command vs estimate vs truth (CoM velocity, heading frame)")
    fig.tight_layout()
    stem = args.out or args.csv.with_suffix("")
    for suffix in (".png", ".svg"):
        fig.savefig(stem.with_suffix(suffix), dpi=120)
        print(f"wrote {stem.with_suffix(suffix)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
