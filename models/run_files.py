"""A training run's files: its checkpoint (saved atomically, loaded with weights_only=True and checked), the
config a resumed run continues with, its JSONL metrics log and, if installed, TensorBoard."""

from __future__ import annotations

import dataclasses
import json
import pathlib

import torch

import sim
from models.controller import ControllerConfig
from models.pretrained import sim_mismatch
from models.train_config import RESUME_OVERRIDES, TrainConfig


def save_checkpoint(
    path: pathlib.Path, policy, optimizer, iteration: int, cfg: TrainConfig, task: str, sim_cfg: sim.SimConfig
):
    """Write the run's state after `iteration` iterations to `path`, through a temporary file so that an
    interrupted write leaves the last checkpoint whole."""
    data = {
        "policy": policy.state_dict(),
        "optimizer": optimizer.state_dict(),
        "iteration": iteration,
        "task": task,
        "train_config": json.dumps(dataclasses.asdict(cfg)),
        "sim_config": json.dumps(dataclasses.asdict(sim_cfg)),
    }
    tmp = path.with_suffix(".tmp")
    torch.save(data, tmp)
    tmp.replace(path)


def load_checkpoint(path: pathlib.Path) -> dict:
    """The checkpoint at `path` (weights_only), its configs parsed; ValueError saying what is wrong otherwise."""
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
        for key in ("policy", "optimizer", "iteration", "task", "train_config", "sim_config"):
            if key not in data:
                raise KeyError(key)
        data["train_config"] = json.loads(data["train_config"])
        data["sim_config"] = json.loads(data["sim_config"])
    except FileNotFoundError as err:
        raise ValueError(f"--resume: no checkpoint at {path}") from err
    except Exception as err:  # torch.load raises many kinds for a corrupt file
        raise ValueError(f"checkpoint {path} is corrupt or not a training checkpoint: {err!r}") from err
    return data


def resumed_config(checkpoint: dict, given: TrainConfig, task: str, path: pathlib.Path) -> TrainConfig:
    """The checkpoint's TrainConfig, with the command line's RESUME_OVERRIDES."""
    if checkpoint["task"] != task:
        raise ValueError(f"checkpoint {path} is for task '{checkpoint['task']}', not '{task}'")
    mismatch = sim_mismatch(
        checkpoint["sim_config"], sim.SimConfig(resolution=checkpoint["sim_config"]["resolution"], smoke=False)
    )
    if mismatch:
        raise ValueError(f"checkpoint {path} was trained with another simulator calibration: {mismatch}")
    saved = dict(checkpoint["train_config"])
    try:
        saved["controller"] = ControllerConfig.from_dict(saved["controller"])
        cfg = TrainConfig(**saved)
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"checkpoint {path} holds an invalid training config: {err!r}") from err
    return dataclasses.replace(cfg, **{name: getattr(given, name) for name in RESUME_OVERRIDES})


def open_training_log(run_dir: pathlib.Path, start_iteration: int):
    """The JSONL metrics log, dropping any lines past the checkpoint we resume from."""
    log_path = run_dir / "metrics.jsonl"
    kept = []
    if start_iteration > 0 and log_path.exists():
        kept = [
            line
            for line in log_path.read_text().splitlines()
            if line.strip() and json.loads(line)["iteration"] < start_iteration
        ]
    log_path.write_text("".join(line + "\n" for line in kept))
    return log_path.open("a")


def tensorboard_writer(run_dir: pathlib.Path):
    """A TensorBoard writer into run_dir/tensorboard, or None when tensorboard is not installed."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional
        return None
    return SummaryWriter(str(run_dir / "tensorboard"))
