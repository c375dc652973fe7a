"""Every energy evaluation against the target: ``fluid-streams energy-frontier``.

The energy target asks for two things at once, a volume cut >= 70% and a mean final distance <= 1.5x the move
policy's. This reads every ``metrics.json`` of the energy task under results/ (results/energy/ and
results/<policy>/energy/, as ``fluid-streams eval --task energy --out-dir ...`` writes them), prints each one's
cut and distance ratio against results/move/ (or another move evaluation, `--move`: the bars a candidate move
policy would set), and plots them with the target's corner shaded, so that the trade-off the fine-tunes move
along is seen at once.
"""

from __future__ import annotations

import json
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from models.evaluate import RESULTS_DIR  # noqa: E402
from models.results_table import (  # noqa: E402
    ENERGY_CUT_TARGET,
    ENERGY_RATIO_TARGET,
    against_move,
    read_metrics,
    target_met,
)


def frontier(
    results_dir: pathlib.Path = RESULTS_DIR, steps: int = 600, move_dir: pathlib.Path | None = None
) -> list[dict]:
    """One row per energy evaluation: policy, folder, volume, mean final distance, off-table share, cut, ratio.

    Sorted by volume cut. move_dir: the move evaluation both ratios are taken against (None: results/move/);
    raises ValueError without its metrics.json.
    """
    move_dir = move_dir or results_dir / "move"
    move = read_metrics(move_dir.parent, move_dir.name)
    if move is None or f"steps_{steps}" not in move:
        raise ValueError(f"no {steps}-step move evaluation in {move_dir}: run `fluid-streams eval --task move` first")
    move_summary = move[f"steps_{steps}"]
    rows = []
    for path in sorted(results_dir.glob("**/metrics.json")):
        result = json.loads(path.read_text())
        summary = result.get(f"steps_{steps}")
        if result.get("task") != "energy" or summary is None or result.get("min_goal_height") is not None:
            continue
        if result.get("seed") != move.get("seed"):  # other episodes than move's: no like-for-like ratio
            continue
        cut, ratio = against_move(summary, move_summary)
        policy = result["policy"]
        reach, ramp = result.get("emitter_reach") or (0.0, 0.0)  # absent from metrics written before it existed
        lift, lift_ramp = result.get("emitter_reach_lift") or (0.0, 0.0)  # as emitter_reach
        if reach > 0:
            lifted = f", lift {lift:g}, ramp {lift_ramp:g}" if lift > 0 else ""
            policy = f"{policy} (reach {reach:g}, ramp {ramp:g}{lifted})"
        rows.append(
            {
                "policy": policy,
                "folder": str(path.parent.relative_to(results_dir)),
                "volume": summary["emitted_volume_mean"],
                "mean_distance": summary["final_distance"]["mean"],
                "off_table": summary.get("off_table_final"),  # absent from metrics written before it existed
                "cut": cut,
                "ratio": ratio,
                "met": target_met("energy", summary, move_summary) == "yes",
            }
        )
    return sorted(rows, key=lambda row: row["cut"])


def markdown(rows: list[dict]) -> str:
    lines = [
        "| policy | results | volume | cut | mean final distance | vs move | off the table | target |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        off_table = "-" if row["off_table"] is None else f"{100 * row['off_table']:.0f}%"
        lines.append(
            f"| {row['policy']} | {row['folder']} | {row['volume']:.3f} | {100 * row['cut']:.1f}% | "
            f"{row['mean_distance']:.1f} | {row['ratio']:.2f}x | {off_table} | "
            f"{'met' if row['met'] else '-'} |"
        )
    return "\n".join(lines)


def _label(row: dict) -> str:
    """The policy's results folder names it: a policy evaluated while shipped as "energy" was renamed since."""
    top = row["folder"].split("/")[0]
    return f"{row['policy']} (shipped)" if top == "energy" else top


def plot(rows: list[dict], path: pathlib.Path) -> None:
    fig, ax = plt.subplots(figsize=(7, 5))
    top = max([ENERGY_RATIO_TARGET * 1.5, *(row["ratio"] * 1.1 for row in rows)])
    target_cuts = [100 * ENERGY_CUT_TARGET, 100]
    ax.fill_between(target_cuts, 0, ENERGY_RATIO_TARGET, color="tab:green", alpha=0.15, label="target")
    ax.scatter([100 * row["cut"] for row in rows], [row["ratio"] for row in rows], color="tab:blue")
    for row in rows:
        point = (100 * row["cut"], row["ratio"])
        ax.annotate(_label(row), point, fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.set_xlim(0, 100)
    ax.set_ylim(0, top)
    ax.set_xlabel("emitted volume cut against move (%)")
    ax.set_ylabel("mean final distance / move's")
    ax.set_title("energy: every evaluated policy, 600 steps")
    ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(
    results_dir: pathlib.Path = RESULTS_DIR, out: pathlib.Path | None = None, move: pathlib.Path | None = None
) -> None:
    """Print every energy evaluation's cut and distance ratio against move and plot them.

    Args:
        results_dir: the folder of the evaluations (results/).
        out: the figure; None -> results_dir/energy_frontier.png.
        move: the move evaluation's folder to measure against (e.g. results/move_pair_still2/move); None ->
            results_dir/move.
    """
    rows = frontier(results_dir, move_dir=move)
    print(markdown(rows))
    figure = out or results_dir / "energy_frontier.png"
    plot(rows, figure)
    print(f"wrote {figure}")


if __name__ == "__main__":
    import tyro

    tyro.cli(main)
