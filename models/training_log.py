"""Summarise a training run from its metrics log: ``fluid-streams train-log --run-dir runs/move``.

Reads runs/<task>/metrics.jsonl (one line per iteration, written by models.train) and reports the training
cost (seconds per iteration, total wall time of the iterations) and the learning curve: the median and mean
final distance per block of iterations. Also draws the curve to results/<run name>/learning_curve.png.
With `--against runs/OTHER`, a run of the same seed and recipe, so of the same episodes, the two runs' losses are
paired iteration by iteration: one iteration's loss swings with its episodes far more than with a change of the
policy, and only on the same episodes does the difference say which policy fits them better.
"""

from __future__ import annotations

import json
import pathlib
import statistics

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from models.evaluate import RESULTS_DIR  # noqa: E402


def read_log(path: pathlib.Path) -> list[dict]:
    """The log's records in iteration order; a later line for an iteration replaces an earlier one."""
    if not path.exists():
        raise ValueError(f"no training log at {path}")
    records: dict[int, dict] = {}
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
            records[int(record["iteration"])] = record
        except (ValueError, KeyError, TypeError) as err:
            raise ValueError(f"{path}:{number} is not a training record: {err!r}") from err
    return [records[i] for i in sorted(records)]


# Logged by later versions of models.train only: a block's mean is reported where every record has the key.
OPTIONAL_COLUMNS = ("emitted_volume", "emitter_change")


def _mean_if_logged(records: list[dict], key: str) -> float | None:
    values = [r[key] for r in records if key in r]
    return statistics.fmean(values) if len(values) == len(records) else None


def summarise(records: list[dict], block: int = 100) -> dict:
    """Cost and learning curve of a run; `block` iterations per point of the curve."""
    if not records:
        raise ValueError("the training log is empty")
    seconds = [r["seconds"] for r in records]
    curve = []
    for first in range(0, len(records), block):
        chunk = records[first : first + block]
        distances = [r["final_distance"] for r in chunk]
        curve.append(
            {
                "first_iteration": records[first]["iteration"],
                "iterations": len(distances),
                "final_distance_median": statistics.median(distances),
                "final_distance_mean": statistics.fmean(distances),
                **{f"{key}_mean": _mean_if_logged(chunk, key) for key in OPTIONAL_COLUMNS},
            }
        )
    return {
        "iterations": len(records),
        "last_iteration": records[-1]["iteration"],
        "seconds_per_iteration_median": statistics.median(seconds),
        "seconds_per_iteration_mean": statistics.fmean(seconds),
        "total_hours": sum(seconds) / 3600,
        # models.train logs where each of rank 0's iterations started ("pool" or "drawn"); None for a run of
        # which none started from a start pool, as every run without one (and those from before the field)
        "pool_starts": sum(r.get("start") == "pool" for r in records) or None,
        "curve": curve,
    }


def paired_losses(records: list[dict], other: list[dict]) -> dict:
    """The training loss of two runs at the iterations both logged: how many this run's is lower at, and the
    means of both over those iterations."""
    other_loss = {r["iteration"]: r["loss"] for r in other}
    pairs = [(r["loss"], other_loss[r["iteration"]]) for r in records if r["iteration"] in other_loss]
    if not pairs:
        raise ValueError("the two runs logged no iteration in common")
    return {
        "iterations": len(pairs),
        "lower": sum(own < theirs for own, theirs in pairs),
        "loss_mean": statistics.fmean(own for own, _ in pairs),
        "other_loss_mean": statistics.fmean(theirs for _, theirs in pairs),
    }


def plot_curve(summary: dict, path: pathlib.Path, title: str) -> None:
    centres = [c["first_iteration"] + c["iterations"] / 2 for c in summary["curve"]]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(centres, [c["final_distance_median"] for c in summary["curve"]], "o-", label="median")
    ax.plot(centres, [c["final_distance_mean"] for c in summary["curve"]], "s--", label="mean")
    ax.set(xlabel="iteration", ylabel="final distance to goal", title=f"{title}: training episodes")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(
    run_dir: pathlib.Path = pathlib.Path("runs/move"),
    block: int = 100,
    out: pathlib.Path | None = None,
    against: pathlib.Path | None = None,
) -> dict:
    """Print a run's training cost and learning curve, and draw the curve.

    Args:
        run_dir: the run's folder, holding metrics.jsonl.
        block: iterations per point of the learning curve.
        out: the curve's PNG; default results/<run name>/learning_curve.png.
        against: another run's folder, of the same seed and recipe: the two runs' losses paired by iteration.
    """
    records = read_log(run_dir / "metrics.jsonl")
    summary = summarise(records, block)
    print(
        f"{run_dir}: {summary['iterations']} iterations, "
        f"{summary['seconds_per_iteration_median']:.2f} s/iteration (median; mean "
        f"{summary['seconds_per_iteration_mean']:.2f}), {summary['total_hours']:.2f} h in all"
    )
    if summary["pool_starts"] is not None:
        print(f"{summary['pool_starts']} of rank 0's {summary['iterations']} iterations started from the start pool")
    print("\n| iterations | final distance, median | mean | emitted volume | emitter change |\n|---|---|---|---|---|")
    for c in summary["curve"]:
        last = c["first_iteration"] + c["iterations"] - 1
        optional = ["-" if c[f"{key}_mean"] is None else f"{c[f'{key}_mean']:.3f}" for key in OPTIONAL_COLUMNS]
        print(
            f"| {c['first_iteration']}-{last} | {c['final_distance_median']:.1f} | "
            f"{c['final_distance_mean']:.1f} | {' | '.join(optional)} |"
        )
    if against is not None:
        summary["paired"] = paired = paired_losses(records, read_log(against / "metrics.jsonl"))
        print(
            f"\nagainst {against}: loss lower at {paired['lower']} of the {paired['iterations']} iterations both "
            f"logged; mean {paired['loss_mean']:.4g} against {paired['other_loss_mean']:.4g}"
        )
    out = out or RESULTS_DIR / run_dir.name / "learning_curve.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    plot_curve(summary, out, run_dir.name)
    return summary


if __name__ == "__main__":
    import tyro

    tyro.cli(main)
