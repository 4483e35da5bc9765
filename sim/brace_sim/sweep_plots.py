"""Figures of a sweep directory, like the paper's Fig. 4: `python -m brace_sim.sweep_plots DIR`.

- paper, beyond, open and smoke grids: the safe set over push force x height, one panel per walking speed and push
  side; each cell is coloured by the fraction of its push times that were survived.
- in-place grid: a polar plot of push direction x force, each point coloured by the fraction of the
  three gait phases survived, with the worst-case all-direction force drawn as a circle.
Writes PNG and SVG next to trials.csv.
"""

import csv
import json
import math
import sys
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
# The same trials draw the same files: a sweep and the merge of its shards compare byte for byte.
matplotlib.rcParams["svg.hashsalt"] = "brace-sweep"
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.colors import LinearSegmentedColormap  # noqa: E402

CMAP = LinearSegmentedColormap.from_list("survive", ["#c0392b", "#f1c40f", "#27ae60"])


def read_trials(directory: Path) -> list[dict]:
    with open(directory / "trials.csv", newline="") as f:
        return list(csv.DictReader(f))


def title_of(summary: dict) -> str:
    return (
        f"{summary['controller']}: {summary['survived']}/{summary['trials']} survived "
        f"({summary['safe_set_pct']:.1f} %), grid {summary['grid']}"
    )


def plot_paper(rows: list[dict], summary: dict, out: Path) -> list[Path]:
    cells: dict = defaultdict(lambda: [0, 0])
    for r in rows:
        key = (r["side"], float(r["vx_m_s"]), float(r["force_n"]), float(r["height_m"]))
        cells[key][0] += r["survived"] == "true"
        cells[key][1] += 1
    speeds = sorted({k[1] for k in cells})
    forces = sorted({k[2] for k in cells})
    heights = sorted({k[3] for k in cells})
    sides = [s for s in ("left", "right") if any(k[0] == s for k in cells)]
    fig, axes = plt.subplots(
        len(sides),
        len(speeds),
        figsize=(2.4 * len(speeds) + 1, 2.4 * len(sides) + 0.8),
        squeeze=False,
        sharex=True,
        sharey=True,
    )
    for i, side in enumerate(sides):
        for j, vx in enumerate(speeds):
            ax = axes[i][j]
            for f in forces:
                for h in heights:
                    ok, n = cells.get((side, vx, f, h), (0, 0))
                    if n:
                        ax.scatter([f], [h], s=120, marker="s", c=[CMAP(ok / n)], edgecolors="k", linewidths=0.3)
            ax.set_title(f"push from {side}, vx {vx:g} m/s", fontsize=8)
            ax.set_xticks(forces)
            ax.set_yticks(heights)
            ax.tick_params(labelsize=6)
            if i == len(sides) - 1:
                ax.set_xlabel("force (N)", fontsize=8)
            if j == 0:
                ax.set_ylabel("height above CoM (m)", fontsize=8)
    fig.suptitle(title_of(summary) + "\ncolour: fraction of push times survived (red 0, green 1)", fontsize=9)
    fig.tight_layout()
    return save(fig, out / "safe_set")


def plot_in_place(rows: list[dict], summary: dict, out: Path) -> list[Path]:
    cells: dict = defaultdict(lambda: [0, 0])
    for r in rows:
        key = (float(r["direction_deg"]), float(r["force_n"]))
        cells[key][0] += r["survived"] == "true"
        cells[key][1] += 1
    fig = plt.figure(figsize=(5.5, 5.5))
    ax = fig.add_subplot(projection="polar")
    for (direction, force), (ok, n) in cells.items():
        ax.scatter([math.radians(direction)], [force], s=40, c=[CMAP(ok / n)], edgecolors="k", linewidths=0.3)
    worst = summary.get("worst_case_all_direction_n")
    if worst:
        theta = [i * 2 * math.pi / 180 for i in range(181)]
        ax.plot(theta, [worst] * len(theta), "b--", lw=1.2, label=f"worst case, all directions: {worst:.0f} N")
        ax.legend(loc="lower left", bbox_to_anchor=(0.0, -0.15), fontsize=8)
    ax.set_title(title_of(summary) + "\npush direction (world) x force (N); colour: phases survived", fontsize=8)
    fig.tight_layout()
    return save(fig, out / "in_place_polar")


def save(fig, stem: Path) -> list[Path]:
    paths = [stem.with_suffix(".png"), stem.with_suffix(".svg")]
    for p in paths:
        fig.savefig(p, dpi=130, metadata={"Date": None} if p.suffix == ".svg" else None)
    plt.close(fig)
    return paths


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python -m brace_sim.sweep_plots DIR", file=sys.stderr)
        return 2
    directory = Path(argv[0])
    summary = json.loads((directory / "summary.json").read_text())
    rows = [r for r in read_trials(directory) if not r["error"]]
    if not rows:
        print("no finished trials to plot", file=sys.stderr)
        return 1
    plot = plot_in_place if summary["grid"] == "in-place" else plot_paper
    for p in plot(rows, summary, directory):
        print(f"wrote {p}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
