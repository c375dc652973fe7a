"""The ``fluid-streams`` command: one entry point, a sub-command per tool.

fluid-streams COMMAND [options]   (`fluid-streams --help` lists the commands, `COMMAND --help` their options)
"""

from __future__ import annotations

import importlib
import sys

import tyro

# Imported on demand so that `fluid-streams bench` need not load viser, nor `play` the training code.
COMMANDS = {
    "bench": ("sim.bench", "benchmark the simulator (ms/step, memory, throughput)"),
    "train": ("models.train", "train a controller through the simulator"),
    "eval": ("models.evaluate", "evaluate a policy on a task: metrics.json and figures"),
    "play": ("app.play", "start the browser playground (viser + JSON API)"),
    "record": ("app.record", "record an episode to MP4 without a browser"),
    "bench-play": ("app.bench", "benchmark the playground's step and scene rates"),
    "results": ("models.results_table", "the results table (paper, targets, ours) from results/*/metrics.json"),
    "compare": ("models.compare", "two policies' evaluations on the same episodes, episode by episode"),
    "energy-frontier": ("models.energy_frontier", "every energy evaluation's volume cut and distance against move"),
    "train-log": ("models.training_log", "summarise a training run: cost and learning curve"),
    "bench-policy": ("models.bench", "benchmark the controller's cost at several sizes"),
    "symmetrise": ("models.symmetry", "save a policy averaged over its task's symmetries as a new pretrained one"),
    "reach": ("models.reach", "save a policy with its emitters gated off far from the spheres as a new one"),
    "pursuit": ("models.pursuit", "save a policy steered to its goal (pursuit, damping, integral) as a new one"),
    "average": ("models.average", "save the weight average of fine-tunes of one policy as a new pretrained one"),
    "ensemble": ("models.ensemble", "save several policies with their outputs averaged as a new pretrained one"),
    "start-pool": ("models.start_pool", "save states of a policy's own unfinished episodes to train from"),
    "open-loop": ("models.open_loop", "optimise emitter outputs of evaluation episodes directly (a bound)"),
}


def usage() -> str:
    lines = ["usage: fluid-streams COMMAND [options]", "", "commands:"]
    lines += [f"  {name:<13} {summary}" for name, (_, summary) in COMMANDS.items()]
    lines += ["", "Run `fluid-streams COMMAND --help` for a command's options."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"fluid-streams: unknown command {name!r}\n\n{usage()}", file=sys.stderr)
        raise SystemExit(2)
    module = importlib.import_module(COMMANDS[name][0])
    tyro.cli(module.main, args=rest, prog=f"fluid-streams {name}")


if __name__ == "__main__":
    main()
