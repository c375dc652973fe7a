"""The README's results table from the evaluations: ``fluid-streams results``.

Reads results/<task>/metrics.json (written by ``fluid-streams eval``) for every task and prints, beside the
paper's numbers and our targets, what was measured and whether each target is met. A task not yet evaluated
reads "not evaluated"; nothing in the table is typed in by hand but the paper's numbers and the targets. The
shares of episodes held within 5 units at every step and of both spheres on their side come with their 95%
(Wilson) intervals: on 100 episodes they are known to a few points only (``fluid-streams compare`` pairs two
policies on the same episodes).
"""

from __future__ import annotations

import json
import pathlib

from models.compare import wilson_interval
from models.ensemble import shares_text
from models.evaluate import RESULTS_DIR

PAPER = {
    "keep": "all trajectories but one within 5 units",
    "keep_wind": "qualitative",
    "move": "median final distance 4.0, median excess 1.3%",
    "move_wind": "median 6.7, excess 14.4%",
    "two_objects": "both reach their side (qualitative)",
    "energy": "volume 0.32 -> 0.05, mean distance 3.32 -> 4.74",
}
# metrics.json's "pursuit" settings (models.evaluate), each named in the policy column when on
PURSUIT_LABELS = (
    ("lead", "pursuing the line to its goal {:g} units ahead"),
    ("output_smoothing", "outputs smoothed at {:g}"),
    ("goal_damping", "goal moved back by {:g} time units of velocity"),
    ("goal_integral", "goal moved by {:g} x its integrated error"),
)
TARGET = {
    "keep": "100% within 5 for 600 steps",
    "keep_wind": "-",
    "move": "median <= 3.0, excess <= 1.3%",
    "move_wind": "median <= 5.0, excess <= 10%",
    "two_objects": ">= 95% of episodes",
    "energy": "volume cut >= 70%, mean distance <= 1.5x move's",
}

# The energy target: emitted volume cut against move, and mean final distance as a multiple of move's.
ENERGY_CUT_TARGET, ENERGY_RATIO_TARGET = 0.70, 1.5


def read_metrics(results_dir: pathlib.Path, task: str) -> dict | None:
    path = results_dir / task / "metrics.json"
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except ValueError as err:
        raise ValueError(f"{path} is not valid JSON: {err}") from err


def _interval(summary: dict, share: str) -> str:
    """' (95% interval a-b%)' for a share of the summary's episodes, '' where it does not say how many."""
    if "episodes" not in summary:  # absent from metrics written before it existed
        return ""
    episodes = summary["episodes"]
    low, high = wilson_interval(round(summary[share] * episodes), episodes)
    return f" (95% interval {100 * low:.1f}-{100 * high:.1f}%)"


def describe(summary: dict) -> str:
    """One cell: the measured numbers of one task at one episode length."""
    final = summary["final_distance"]
    parts = [f"median {final['median']:.1f}, mean {final['mean']:.1f}, p90 {final['p90']:.1f}"]
    if "within_5_every_step" in summary:
        held = summary["within_5_every_step"]
        parts.append(f"within 5 at every step {100 * held:.0f}%{_interval(summary, 'within_5_every_step')}")
    else:
        parts.append(f"within 5 {100 * summary['within_5_final']:.0f}%")
    if "path_excess_percent" in summary and summary["path_excess_percent"]["median"] is not None:
        parts.append(f"excess {summary['path_excess_percent']['median']:.1f}%")
    if "on_their_sides" in summary:
        parts.append(f"both on their side {100 * summary['on_their_sides']:.0f}%{_interval(summary, 'on_their_sides')}")
    if "on_its_side_by_sphere" in summary:  # absent from metrics written before it existed
        first, second = (100 * share for share in summary["on_its_side_by_sphere"])
        parts.append(f"sphere 1 / 2 on its side {first:.0f}% / {second:.0f}%")
    parts.append(f"volume {summary['emitted_volume_mean']:.2f}")
    return "; ".join(parts)


def against_move(summary: dict, move_summary: dict) -> tuple[float, float]:
    """(emitted volume cut, mean final distance ratio) of a policy against the move policy, as the energy target."""
    cut = 1 - summary["emitted_volume_mean"] / move_summary["emitted_volume_mean"]
    return cut, summary["final_distance"]["mean"] / move_summary["final_distance"]["mean"]


def target_met(task: str, summary: dict, move_summary: dict | None) -> str:
    """'yes' / 'no' for the task's target at 600 steps; '-' where it has none or needs another task's numbers."""
    final = summary["final_distance"]
    excess = summary.get("path_excess_percent", {}).get("median")
    if task == "keep":
        met = summary["within_5_every_step"] >= 1.0
    elif task == "move":
        met = final["median"] <= 3.0 and excess is not None and excess <= 1.3
    elif task == "move_wind":
        met = final["median"] <= 5.0 and excess is not None and excess <= 10.0
    elif task == "two_objects":
        met = summary["on_their_sides"] >= 0.95
    elif task == "energy" and move_summary is not None:
        cut, ratio = against_move(summary, move_summary)
        met = cut >= ENERGY_CUT_TARGET and ratio <= ENERGY_RATIO_TARGET
    else:
        return "-"
    return "yes" if met else "no"


def table(results_dir: pathlib.Path = RESULTS_DIR, steps: int = 600, long_steps: int = 1200) -> str:
    lines = [
        f"| task | paper | target | policy (iterations) | ours, {steps} steps | ours, {long_steps} steps | met |",
        "|---|---|---|---|---|---|---|",
    ]
    move = read_metrics(results_dir, "move")
    move_summary = move.get(f"steps_{steps}") if move else None
    for task in PAPER:
        result = read_metrics(results_dir, task)
        if result is None:
            lines.append(f"| {task} | {PAPER[task]} | {TARGET[task]} | - | not evaluated | not evaluated | - |")
            continue
        short, long = result.get(f"steps_{steps}"), result.get(f"steps_{long_steps}")
        training = result.get("policy_training", {})
        iterations = training.get("iterations", "?")
        if training.get("init_from"):
            iterations = f"{iterations} after {training['init_from']}"
        if training.get("averaged_from"):
            iterations = "weight average of " + ", ".join(training["averaged_from"])
        if training.get("ensemble_of"):
            iterations = "outputs of " + " and ".join(training["ensemble_of"]) + " averaged"
            if training.get("weights"):
                iterations += f" (shares {shares_text(training['weights'])})"
        reach = result.get("emitter_reach")  # absent from metrics written before it existed
        if reach and reach[0] > 0:
            iterations = f"{iterations}; emitters gated off beyond {reach[0] + reach[1] / 2:g} units of the sphere"
            lift = result.get("emitter_reach_lift")  # absent from metrics written before it existed
            if lift and lift[0] > 0:
                iterations += f", on while a sphere is over {lift[0] + lift[1] / 2:g} units from its goal"
        pursuit = result.get("pursuit") or {}  # absent from metrics written before it existed
        for key, label in PURSUIT_LABELS:
            if pursuit.get(key, 0) > 0:
                iterations = f"{iterations}; {label.format(pursuit[key])}"
        if result.get("symmetrised_over", 1) > 1:
            iterations = f"{iterations}; averaged over {result['symmetrised_over']} symmetries"
        cells = [describe(s) if s else "-" for s in (short, long)]
        if task == "energy" and short and move_summary:
            cut, ratio = against_move(short, move_summary)
            cells[0] += f"; against move: volume cut {100 * cut:.1f}%, mean distance {ratio:.2f}x"
        met = target_met(task, short, move_summary) if short else "-"
        lines.append(
            f"| {task} | {PAPER[task]} | {TARGET[task]} | {result['policy']} ({iterations}) | "
            f"{cells[0]} | {cells[1]} | {met} |"
        )
    return "\n".join(lines)


def main(results_dir: pathlib.Path = RESULTS_DIR) -> None:
    """Print the results table (markdown) from results/<task>/metrics.json.

    Args:
        results_dir: the folder holding one sub-folder per evaluated task.
    """
    print(table(results_dir))


if __name__ == "__main__":
    import tyro

    tyro.cli(main)
