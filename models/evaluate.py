"""Evaluate a policy on one task: seeded, batched episodes without gradients, metrics and the paper's figures.

    fluid-streams eval --task move            # 100 episodes, metrics at 600 and 1200 steps, at 32^3

The 600-step metrics are taken from the first 600 steps of the 1200-step episodes: the policy (eval mode, no
dropout) and the simulator are deterministic, so these are exactly the 600-step episodes.
Writes results/<task>/metrics.json and PNG figures (trajectories in the xy plane with the goals as "+",
deviation over time, histograms of the final distance and of the path excess).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
import tyro  # noqa: E402
from tqdm import tqdm  # noqa: E402

import sim  # noqa: E402
from models import metrics, summary  # noqa: E402
from models.flow_oracle import flow_inputs  # noqa: E402
from models.pretrained import load_pretrained, sim_mismatch  # noqa: E402
from models.pursuit import SETTINGS as PURSUIT_SETTINGS  # noqa: E402
from models.pursuit import with_pursuit  # noqa: E402
from models.reach import with_emitter_reach  # noqa: E402
from models.symmetry import SymmetrisedPolicy, task_symmetries  # noqa: E402
from models.tasks import get_task, pushed, random_pushes, sample_episodes  # noqa: E402

RESULTS_DIR = pathlib.Path(__file__).resolve().parent.parent / "results"
EVAL_SEED = 7_777_777  # seeds the evaluation episodes' initial conditions


def start_state(world: sim.World, episodes) -> sim.SimState:
    """The world reset to the episodes' initial positions, velocities and wind (in its dtype and device)."""
    dtype, device = world.dtype, world.device
    return world.reset(
        positions=episodes.positions.to(device, dtype),
        velocities=episodes.velocities.to(device, dtype),
        wind=episodes.wind.to(device, dtype),
    )


def calmed(world: sim.World, state: sim.SimState) -> sim.SimState:
    """The state with its fluid as at a reset (at rest, or moving with the wind), its spheres as they are."""
    fresh = world.reset(positions=state.positions, velocities=state.velocities, wind=state.wind)
    return dataclasses.replace(fresh, step=state.step)


@torch.no_grad()
def rollout(
    policy,
    world: sim.World,
    episodes,
    steps: int,
    progress: bool = False,
    push=None,
    push_step: int = 0,
    calm_step: int | None = None,
    forget_step: int | None = None,
    freeze_step: int | None = None,
    pause_step: int | None = None,
    pause_steps: int = 60,
):
    """Run B episodes for `steps` steps. Returns positions [B, T+1, K, 3] and outputs [B, T, G, G].

    push: None, or velocity kicks [B, K, 3] (models.tasks.random_pushes) added to the spheres before step
    `push_step`. calm_step: before this step the fluid is set at rest (`calmed`); forget_step: before this step
    the policy's hidden state is reset to its initial value. Both are diagnostics: does a failure lie in the
    fluid the policy cannot see, or in what the policy remembers? freeze_step: from this step on the emitters
    keep the outputs of the step before, the policy no longer consulted (a diagnostic: does a held sphere stay
    where it is in a flow that no longer answers it?). pause_step: from this step on, for pause_steps steps, every
    emitter is off, the policy still consulted (a diagnostic: can outputs alone let the fluid come to rest, as
    calm_step sets it?).
    """
    goals = episodes.goals.to(world.device, world.dtype)
    state = start_state(world, episodes)
    h = policy.initial_hidden(world.batch_size)
    positions, outputs = [state.positions], []
    for step in tqdm(range(steps), disable=not progress, mininterval=5.0, leave=False):
        if push is not None and step == push_step:
            state = pushed(state, push)
        if step == calm_step:
            state = calmed(world, state)
        if step == forget_step:
            h = policy.initial_hidden(world.batch_size)
        if freeze_step is None or step < freeze_step:
            u, h = policy(state.positions, state.velocities, goals, h, **flow_inputs(policy, world, state))
            if pause_step is not None and pause_step <= step < pause_step + pause_steps:
                u = torch.zeros_like(u)
        state = world.step(state, u)
        positions.append(state.positions)
        outputs.append(u)
    return torch.stack(positions, dim=1).cpu(), torch.stack(outputs, dim=1).cpu()


def plot_figures(out_dir: pathlib.Path, positions, goals, kind: str, title: str, samples: int = 20):
    """The paper's figures for one task; positions [B, T+1, K, 3], goals [B, K, 3]."""
    colours = plt.cm.tab20(torch.linspace(0, 1, samples).numpy())
    fig, ax = plt.subplots(figsize=(5, 5))
    for b in range(min(samples, positions.shape[0])):
        for k in range(positions.shape[2]):
            style = "-" if k == 0 else "--"
            ax.plot(positions[b, :, k, 0], positions[b, :, k, 1], style, color=colours[b], lw=1)
            ax.plot(positions[b, 0, k, 0], positions[b, 0, k, 1], "o", color=colours[b], ms=3)
            ax.plot(
                goals[b, k, 0],
                goals[b, k, 1],
                "+",
                color=colours[b] if kind != "two_objects" else "k",
                ms=12,
                mew=2,
            )
    low = min(0.0, float(goals[..., :2].min()) - 5)
    high = max(100.0, float(goals[..., :2].max()) + 5)
    ax.set(
        xlim=(low, high),
        ylim=(low, high),
        xlabel="x",
        ylabel="y",
        title=f"{title}: trajectories (xy)",
        aspect="equal",
    )
    ax.axhline(0, color="0.7", lw=0.5), ax.axhline(100, color="0.7", lw=0.5)
    ax.axvline(0, color="0.7", lw=0.5), ax.axvline(100, color="0.7", lw=0.5)
    fig.tight_layout()
    fig.savefig(out_dir / "trajectories.png", dpi=110)
    plt.close(fig)

    dist = metrics.distances(positions, goals)  # [B, T+1, K]
    fig, ax = plt.subplots(figsize=(6, 4))
    for b in range(min(samples, positions.shape[0])):
        for k in range(positions.shape[2]):
            ax.plot(dist[b, :, k], color=colours[b], lw=1)
    per_sphere = dist.permute(0, 2, 1).reshape(-1, dist.shape[1]).double()  # [B * K, T+1]
    median = torch.quantile(per_sphere, 0.5, dim=0)
    ax.plot(median, color="k", lw=2.5, label=f"median of all {dist.shape[0]} episodes")
    ax.legend()
    if kind == "keep":
        ax.axhline(metrics.WITHIN, color="k", ls=":", lw=1)
    ax.set(xlabel="step", ylabel="distance to goal", title=f"{title}: deviation over time")
    fig.tight_layout()
    fig.savefig(out_dir / "deviation.png", dpi=110)
    plt.close(fig)

    histograms = [("final_distance.png", metrics.final_distance(positions, goals).flatten(), "final distance")]
    if kind != "keep":
        excess = metrics.path_excess_percent(positions).flatten()
        histograms.append(("path_excess.png", excess[torch.isfinite(excess)], "path excess [%]"))
    for name, values, label in histograms:
        fig, ax = plt.subplots(figsize=(5, 3.5))
        ax.hist(values.numpy(), bins=20, color="tab:blue", edgecolor="white")
        if values.numel():
            median = float(torch.quantile(values.double(), 0.5))
            ax.axvline(median, color="k", ls="--", lw=1, label=f"median {median:.2f}")
            ax.legend()
        ax.set(xlabel=label, ylabel="episodes", title=f"{title}: {label}")
        fig.tight_layout()
        fig.savefig(out_dir / name, dpi=110)
        plt.close(fig)


def main(
    task: str = "move",
    episodes: int = 100,
    steps: int = 600,
    long_steps: int = 1200,
    policy: str = "",
    resolution: int = 32,
    batch_size: int = 25,
    seed: int = EVAL_SEED,
    device: str = "cpu",
    threads: int = 1,
    out_dir: str = "",
    progress: bool = True,
    symmetrise: bool = False,
    min_goal_height: float | None = None,
    emitter_reach: float | None = None,
    emitter_reach_ramp: float | None = None,
    emitter_reach_lift: float | None = None,
    emitter_reach_lift_ramp: float | None = None,
    pursuit_lead: float | None = None,
    output_smoothing: float | None = None,
    goal_damping: float | None = None,
    goal_integral: float | None = None,
    goal_integral_radius: float | None = None,
    goal_integral_limit: float | None = None,
    push_speed: float = 0.0,
    push_step: int = 300,
    calm_step: int | None = None,
    forget_step: int | None = None,
    freeze_step: int | None = None,
    pause_step: int | None = None,
    pause_steps: int = 60,
    compile_step: bool = False,
    compile_policy: bool = False,
) -> dict:
    """Evaluate a policy on a task and write results/<task>/metrics.json and figures.

    Args:
        task: keep, keep_wind, move, move_wind, two_objects or energy.
        episodes: number of seeded episodes.
        steps: episode length of the main metrics (the paper's 600).
        long_steps: also report metrics after this many steps (generalisation); 0 or <= steps: skip.
        policy: pretrained policy name or directory; "" uses the task's (see models.tasks).
        resolution: simulation grid (the paper's 32).
        batch_size: episodes simulated together.
        seed: seeds the episodes' initial conditions.
        device: "cpu", "cuda", "cuda:N".
        threads: torch CPU threads.
        out_dir: output folder; "" -> results/<task>.
        progress: show progress bars.
        symmetrise: average the policy over the task's symmetries (models.symmetry).
        min_goal_height: keep only the seeded episodes whose every goal is at least this high (a quick screen
            of the goals where keep fails, with the same episodes as the full evaluation); None: all.
        emitter_reach: evaluate the policy with its outputs gated at this distance from the nearest sphere
            (models.features.reach_gate: on nearer, off farther; 0: no gate); None: the policy's own setting.
        emitter_reach_ramp: the gate's ramp width; None: the policy's own.
        emitter_reach_lift: lift the gate (every emitter free) while a sphere is farther than this from its goal
            (models.features.reach_lift; 0: never); None: the policy's own setting.
        emitter_reach_lift_ramp: the lift's ramp width; None: the policy's own.
        pursuit_lead: evaluate the policy following the straight line to its goal, the goal it sees this far
            ahead of the sphere (models.pursuit; 0: the goal itself); None: the policy's own setting.
        output_smoothing: the share of each emitter's last output in its next (models.pursuit; 0: none); None:
            the policy's own setting.
        goal_damping: evaluate the policy shown its goal moved back by the sphere's velocity times this (time
            units; models.pursuit; 0: none); None: the policy's own setting.
        goal_integral: evaluate the policy shown its goal moved as well by this share of the sphere's error,
            integrated while near the goal (models.pursuit; 0: none); None: the policy's own setting.
        goal_integral_radius: the integral grows within this distance of the goal; None: the policy's own.
        goal_integral_limit: the integral's longest length; None: the policy's own.
        push_speed: > 0: before step `push_step` add to every sphere's velocity a push of this speed (units per
            time) in a seeded random direction (models.tasks.random_pushes): does the policy recover?
        push_step: the step of the push.
        calm_step: before this step set every episode's fluid at rest, the spheres as they are (a diagnostic:
            does the policy fail because of a flow it cannot see?); None: never.
        forget_step: before this step reset the policy's hidden state to its initial value (a diagnostic:
            does it fail because of what it remembers?); None: never.
        freeze_step: from this step on every emitter keeps its output of the step before (a diagnostic: does
            a held sphere hover on without feedback?); None: never.
        pause_step: from this step on, for `pause_steps` steps, every emitter is off while the policy runs on (a
            diagnostic: does a pause let the flow die down as calm_step sets it at rest?); None: never.
        pause_steps: the pause's length in steps.
        compile_step: run the simulator step through torch.compile (sim.World(compile_step=True)): faster
            after a compile of a minute or two; the same physics up to float rounding, so an episode can end
            differently from the eager evaluation's.
        compile_policy: run the policy through torch.compile too (its compile takes about as long as it saves
            in a 600-step evaluation: README, Benchmark).
    """
    spec = get_task(task)
    if not push_speed >= 0:
        raise ValueError(f"push_speed must be >= 0, got {push_speed}")
    if push_speed > 0 and not 0 <= push_step < max(steps, long_steps):
        raise ValueError(f"push_step must be in [0, {max(steps, long_steps)}), got {push_step}")
    for name, value in (("calm_step", calm_step), ("forget_step", forget_step), ("pause_step", pause_step)):
        if value is not None and not 0 <= value < max(steps, long_steps):
            raise ValueError(f"{name} must be in [0, {max(steps, long_steps)}) or None, got {value}")
    if pause_step is not None and not pause_steps >= 1:
        raise ValueError(f"pause_steps must be >= 1, got {pause_steps}")
    if freeze_step is not None and not 1 <= freeze_step < max(steps, long_steps):
        # the emitters keep the outputs of the step before, so the policy must have chosen some
        raise ValueError(f"freeze_step must be in [1, {max(steps, long_steps)}) or None, got {freeze_step}")
    torch.set_num_threads(threads)
    net = load_pretrained(policy or spec.policy, device=device)
    if net.config.num_spheres != spec.eval.num_spheres:
        raise ValueError(
            f"policy '{policy or spec.policy}' controls {net.config.num_spheres} sphere(s), task "
            f"'{task}' has {spec.eval.num_spheres}"
        )
    net = with_emitter_reach(net, emitter_reach, emitter_reach_ramp, emitter_reach_lift, emitter_reach_lift_ramp)
    net = with_pursuit(
        net,
        pursuit_lead=pursuit_lead,
        output_smoothing=output_smoothing,
        goal_damping=goal_damping,
        goal_integral=goal_integral,
        goal_integral_radius=goal_integral_radius,
        goal_integral_limit=goal_integral_limit,
    )
    if symmetrise:
        if isinstance(net, SymmetrisedPolicy):
            raise ValueError(f"policy '{policy or spec.policy}' is averaged over its symmetries already")
        symmetries = task_symmetries(spec.eval.num_spheres, spec.eval.fixed_goals, net.config.scales.domain_size)
        net = SymmetrisedPolicy(net, symmetries)
    if compile_policy:
        net.compile(dynamic=False)
    total = max(steps, long_steps)
    generator = torch.Generator().manual_seed(seed)
    cfg = sim.SimConfig(resolution=resolution, smoke=False)
    drawn = sample_episodes(spec.eval, episodes, generator, cfg)
    # drawn after the episodes, so that those are the same with and without pushes
    pushes = random_pushes(drawn.positions.shape[:2], push_speed, push_speed, generator)  # [B, K, 3]
    episode_ids = list(range(episodes))
    if min_goal_height is not None:
        chosen = (drawn.goals[..., 2] >= min_goal_height).all(dim=1).nonzero()[:, 0]  # [B'] episode indices
        if len(chosen) == 0:
            raise ValueError(f"no {task} episode of the {episodes} has every goal at z >= {min_goal_height}")
        drawn, pushes, episode_ids = drawn.select(chosen), pushes[chosen], chosen.tolist()
    episodes = drawn.positions.shape[0]
    mismatch = sim_mismatch(getattr(net, "training_info", {}).get("sim"), cfg)
    if mismatch:
        print(f"warning: policy was trained with a different simulator: {mismatch}")
    began = time.monotonic()
    positions, outputs = [], []
    for start in tqdm(range(0, episodes, batch_size), disable=not progress, desc=f"eval {task}"):
        chunk = drawn.select(slice(start, start + batch_size))
        world = sim.World(
            cfg,
            batch_size=chunk.positions.shape[0],
            num_spheres=spec.eval.num_spheres,
            device=device,
            compile_step=compile_step,
        )
        chunk_pushes = pushes[start : start + batch_size] if push_speed > 0 else None
        p, u = rollout(
            net,
            world,
            chunk,
            total,
            progress=progress,
            push=chunk_pushes,
            push_step=push_step,
            calm_step=calm_step,
            forget_step=forget_step,
            freeze_step=freeze_step,
            pause_step=pause_step,
            pause_steps=pause_steps,
        )
        positions.append(p)
        outputs.append(u)
    positions, outputs = torch.cat(positions).double(), torch.cat(outputs).double()
    goals = drawn.goals

    result = {
        "task": task,
        "policy": policy or spec.policy,
        "symmetrised_over": len(net.symmetries) if isinstance(net, SymmetrisedPolicy) else 1,
        "policy_training": {k: v for k, v in getattr(net, "training_info", {}).items() if k != "sim"},
        "resolution": resolution,
        "seed": seed,
        "min_goal_height": min_goal_height,
        "push": {"speed": push_speed, "step": push_step} if push_speed > 0 else None,
        "calm_step": calm_step,
        "forget_step": forget_step,
        "freeze_step": freeze_step,
        "pause": {"step": pause_step, "steps": pause_steps} if pause_step is not None else None,
        "emitter_reach": [net.config.emitter_reach, net.config.emitter_reach_ramp],
        "emitter_reach_lift": [net.config.emitter_reach_lift, net.config.emitter_reach_lift_ramp],
        # the lead under the key that metrics written before the other settings have
        "pursuit": {"lead": net.config.pursuit_lead}
        | {name: getattr(net.config, name) for name in PURSUIT_SETTINGS if name != "pursuit_lead"},
        "wall_seconds": round(time.monotonic() - began, 1),
        "compiled": {"step": compile_step, "policy": compile_policy},
        "sim_mismatch": mismatch,
        f"steps_{steps}": summary.summarise(
            positions[:, : steps + 1], goals, outputs[:, :steps], spec.kind, episode_ids
        ),
    }
    if long_steps > steps:
        result[f"steps_{long_steps}"] = summary.summarise(positions, goals, outputs, spec.kind, episode_ids)
    out = pathlib.Path(out_dir) if out_dir else RESULTS_DIR / task
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(result, indent=2) + "\n")
    plot_figures(out, positions[:, : steps + 1], goals, spec.kind, task)
    return result


if __name__ == "__main__":
    tyro.cli(main)
