"""Two policies on the same episodes, episode by episode: ``fluid-streams compare``.

On 100 episodes a share such as keep's "within 5 at every step" is known to a few points only (99% has a 95%
interval of about 94.6-99.8%), so two policies at 97% and 95% cannot be told apart by their shares alone. Run on
the same seeded episodes, though, they can be paired: most episodes are held (or lost) by both, and only those
where they differ say which is better. This reads the evaluations' metrics.json (``fluid-streams eval
--out-dir ...``), lists the episodes each policy fails, and gives the exact McNemar test on the episodes where
they differ: the chance of a split at least that uneven if both policies failed as often.

Several evaluations per policy (other ``--seed`` sets) pool into one comparison, paired in the order given;
given one policy's only, the command pools them into one share with its interval. Judged are the tasks whose
metrics list their failed episodes: keep (within 5 units at every step) and two_objects (both spheres on their
side).
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib

# What must agree for two evaluations to have run the same episodes (metrics.json keys).
SAME_EPISODES_KEYS = (
    "task",
    "seed",
    "resolution",
    "min_goal_height",
    "push",
    "calm_step",
    "forget_step",
    "freeze_step",
)


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """(low, high): the Wilson score interval of a binomial share (95% for z = 1.96).

    Unlike the normal approximation it stays inside [0, 1] and is not empty at 0 or `trials` successes.
    """
    if trials <= 0:
        raise ValueError(f"trials must be positive, got {trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must be in [0, {trials}], got {successes}")
    share = successes / trials
    denominator = 1 + z * z / trials
    centre = (share + z * z / (2 * trials)) / denominator
    half = z * math.sqrt(share * (1 - share) / trials + z * z / (4 * trials * trials)) / denominator
    return max(0.0, centre - half), min(1.0, centre + half)


def mcnemar_exact_p(only_first: int, only_second: int) -> float:
    """Two-sided exact McNemar p-value: the discordant episodes split `only_first` : `only_second`.

    Under the hypothesis that both policies fail equally often, each discordant episode is a fair coin; the
    p-value is the chance of a split at least this uneven. 1.0 when there is no discordant episode.
    """
    if only_first < 0 or only_second < 0:
        raise ValueError(f"counts must be >= 0, got {only_first} and {only_second}")
    trials = only_first + only_second
    tail = sum(math.comb(trials, k) for k in range(min(only_first, only_second) + 1)) / 2**trials
    return min(1.0, 2 * tail)


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """One evaluation's outcome per episode, from its metrics.json.

    folder: where it was read. policy: the policy's name. label: the episodes' set ("seed 2"). failed: the numbers
    of the episodes it failed (keep: left 5 units; two_objects: a sphere off its side). same_episodes: the
    metrics.json fields that fix which episodes were run (SAME_EPISODES_KEYS), and how many ("episodes").
    """

    folder: pathlib.Path
    policy: str
    label: str
    failed: frozenset[int]
    same_episodes: dict

    @property
    def episodes(self) -> int:
        return self.same_episodes["episodes"]


def read_evaluation(folder: pathlib.Path, steps: int = 600) -> Evaluation:
    """Read `folder`/metrics.json; ValueError naming the file if it is missing, malformed or judges no episode."""
    path = pathlib.Path(folder) / "metrics.json"
    if not path.is_file():
        raise ValueError(f"no evaluation in {folder}: {path} does not exist (run `fluid-streams eval --out-dir ...`)")
    try:
        result = json.loads(path.read_text())
        summary = result[f"steps_{steps}"]
        failed = summary["failed_episodes"]
        episodes = int(summary["episodes"])
    except ValueError as err:
        raise ValueError(f"{path} is not valid JSON: {err}") from err
    except (KeyError, TypeError) as err:
        raise ValueError(
            f"{path} lists no failed episodes at {steps} steps ({err}): only keep and two_objects evaluations "
            "do, and those written before they did need running again"
        ) from err
    same = {key: result.get(key) for key in SAME_EPISODES_KEYS} | {"episodes": episodes}
    label = f"seed {result.get('seed')}"
    return Evaluation(pathlib.Path(folder), str(result.get("policy")), label, frozenset(failed), same)


@dataclasses.dataclass(frozen=True)
class Comparison:
    """Two policies over the same pooled episodes; the episodes are (set label, episode number) pairs."""

    policies: tuple[str, str]
    episodes: int
    failed: tuple[frozenset, frozenset]  # each policy's failed episodes

    @property
    def held(self) -> tuple[int, int]:
        return self.episodes - len(self.failed[0]), self.episodes - len(self.failed[1])

    @property
    def only(self) -> tuple[frozenset, frozenset]:
        """The episodes failed by the first policy only, and by the second only."""
        return self.failed[0] - self.failed[1], self.failed[1] - self.failed[0]

    @property
    def p_value(self) -> float:
        return mcnemar_exact_p(*(len(only) for only in self.only))


def pool(evaluations: list[Evaluation]) -> tuple[str, int, frozenset]:
    """(policy names, episodes, failed (set label, episode number) pairs) of evaluations on different sets."""
    if not evaluations:
        raise ValueError("give at least one evaluation")
    labels = [evaluation.label for evaluation in evaluations]
    if len(set(labels)) != len(labels):
        raise ValueError(f"the same episodes are given twice ({', '.join(labels)}): pool different seeds")
    failed = frozenset((e.label, number) for e in evaluations for number in e.failed)
    policies = ", ".join(sorted({evaluation.policy for evaluation in evaluations}))
    return policies, sum(evaluation.episodes for evaluation in evaluations), failed


def compare(first: list[Evaluation], second: list[Evaluation]) -> Comparison:
    """Pool the evaluations pairwise (first[i] with second[i]); ValueError unless each pair ran the same episodes."""
    if len(first) != len(second):
        raise ValueError(f"give as many evaluations of each policy (got {len(first)} and {len(second)})")
    for a, b in zip(first, second):
        differ = [
            f"{key} {a.same_episodes[key]} and {b.same_episodes[key]}"
            for key in a.same_episodes
            if a.same_episodes[key] != b.same_episodes[key]
        ]
        if differ:
            raise ValueError(f"{a.folder} and {b.folder} did not run the same episodes: {'; '.join(differ)}")
    (first_policy, episodes, first_failed), (second_policy, _, second_failed) = pool(first), pool(second)
    if first_policy == second_policy:  # one policy run two ways (e.g. --emitter-reach): name the sides
        first_policy, second_policy = f"{first_policy} (first)", f"{second_policy} (second)"
    return Comparison((first_policy, second_policy), episodes, (first_failed, second_failed))


def _share(name: str, held: int, episodes: int) -> str:
    low, high = wilson_interval(held, episodes)
    return f"  {name}: {held} succeed, {100 * held / episodes:.1f}% (95% interval {100 * low:.1f}-{100 * high:.1f}%)"


def _listed(episodes: frozenset) -> str:
    if not episodes:
        return "none"
    by_set: dict[str, list[int]] = {}
    for label, number in sorted(episodes):
        by_set.setdefault(label, []).append(number)
    return "; ".join(f"{label}: {', '.join(map(str, numbers))}" for label, numbers in by_set.items())


def report(comparison: Comparison) -> str:
    """The comparison as text: each policy's share with its 95% interval, the differing episodes, the p-value."""
    lines = [f"{comparison.episodes} episodes, paired"]
    lines += [_share(name, held, comparison.episodes) for name, held in zip(comparison.policies, comparison.held)]
    both = comparison.failed[0] & comparison.failed[1]
    lines.append(f"failed by both ({len(both)}): {_listed(both)}")
    for name, only in zip(comparison.policies, comparison.only):
        lines.append(f"failed by {name} only ({len(only)}): {_listed(only)}")
    split = " : ".join(str(len(only)) for only in comparison.only)
    lines.append(f"exact McNemar test on the episodes where they differ ({split}): p = {comparison.p_value:.3g}")
    return "\n".join(lines)


def report_pooled(evaluations: list[Evaluation]) -> str:
    """One policy's evaluations pooled: its share with its 95% interval and the episodes it fails."""
    policy, episodes, failed = pool(evaluations)
    return "\n".join(
        [f"{episodes} episodes", _share(policy, episodes - len(failed), episodes), f"failed: {_listed(failed)}"]
    )


def main(first: tuple[pathlib.Path, ...], second: tuple[pathlib.Path, ...] = (), steps: int = 600) -> None:
    """Compare two policies' evaluations on the same episodes, episode by episode.

    Args:
        first: evaluation folders (holding metrics.json) of the first policy, one per episode set.
        second: the second policy's, on the same episode sets in the same order; none: the first's evaluations
            pooled, its share with its interval.
        steps: the episode length judged (an evaluation's main length, or its --long-steps).
    """
    try:
        first_evaluations = [read_evaluation(folder, steps) for folder in first]
        second_evaluations = [read_evaluation(folder, steps) for folder in second]
        if second_evaluations:
            print(report(compare(first_evaluations, second_evaluations)))
        else:
            print(report_pooled(first_evaluations))
    except ValueError as err:
        raise SystemExit(f"compare: {err}") from err


if __name__ == "__main__":
    import tyro

    tyro.cli(main)
