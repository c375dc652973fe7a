"""Saving and loading policies: models/pretrained/<name>/{model.safetensors, config.json}.

The weights are safetensors (no code runs on load); config.json holds the ControllerConfig under "controller",
free-form facts about the training run under "training" and, for a policy averaged over its task's symmetries
(models.symmetry), those symmetries under "symmetries". An output ensemble (models.ensemble) is a directory of
its members, each saved so, and a config.json that names them under "ensemble" (and their shares of the outputs
under "weights" when unequal). Anything wrong with a file is a ValueError that names the file and says what is
wrong.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import pathlib

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from models.controller import ControllerConfig, RecurrentConvController
from models.ensemble import EnsemblePolicy
from models.symmetry import SymmetrisedPolicy, Symmetry

PRETRAINED_DIR = pathlib.Path(__file__).resolve().parent / "pretrained"
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"


def save_policy(
    policy: RecurrentConvController | SymmetrisedPolicy | EnsemblePolicy,
    directory: str | pathlib.Path,
    training: dict | None = None,
):
    """Write the policy's weights and config into `directory` (created if missing), atomically per file."""
    directory = pathlib.Path(directory)
    if isinstance(policy, EnsemblePolicy):
        names = [f"member_{i}" for i in range(len(policy.members))]
        for name, member in zip(names, policy.members):
            save_policy(member, directory / name, getattr(member, "training_info", {}))
        config = {"ensemble": names, "training": training or {}}
        if policy.shared_traces:
            config["shared_traces"] = True
        if policy.weights is not None:
            config["weights"] = list(policy.weights)
        _write_config(directory, config)
        return
    symmetries = None
    if isinstance(policy, SymmetrisedPolicy):
        symmetries = [dataclasses.asdict(s) for s in policy.symmetries]
        policy = policy.policy
    directory.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().to("cpu", torch.float32).contiguous() for k, v in policy.state_dict().items()}
    tmp = directory / (WEIGHTS_FILE + ".tmp")
    save_file(tensors, str(tmp))
    tmp.replace(directory / WEIGHTS_FILE)
    config = {"controller": policy.config.to_dict(), "training": training or {}}
    if symmetries is not None:
        config["symmetries"] = symmetries
    _write_config(directory, config)


def _write_config(directory: pathlib.Path, config: dict) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    tmp = directory / (CONFIG_FILE + ".tmp")
    tmp.write_text(json.dumps(config, indent=2) + "\n")
    tmp.replace(directory / CONFIG_FILE)


def _load_ensemble(directory: pathlib.Path, data: dict, device) -> EnsemblePolicy:
    config_path = directory / CONFIG_FILE
    names = data["ensemble"]
    inside = directory.resolve()
    if not isinstance(names, list) or not all(
        isinstance(n, str) and (directory / n).resolve().parent == inside for n in names
    ):
        raise ValueError(f"{config_path}: 'ensemble' must list the members' sub-directory names, got {names!r}")
    members = [load_policy(directory / name, device=device) for name in names]
    for name, member in zip(names, members):
        if isinstance(member, EnsemblePolicy):
            raise ValueError(f"{config_path}: member '{name}' is an ensemble itself")
    shared_traces = data.get("shared_traces", False)
    if not isinstance(shared_traces, bool):
        raise ValueError(f"{config_path}: 'shared_traces' must be true or false, got {shared_traces!r}")
    try:
        ensemble = EnsemblePolicy(members, shared_traces, data.get("weights"))
    except ValueError as err:
        raise ValueError(f"{config_path}: {err}") from err
    ensemble.training_info = {**data.get("training", {}), "sim": members[0].training_info.get("sim")}
    if ensemble.weights is not None:  # for the record an evaluation keeps (metrics.json, "policy_training")
        ensemble.training_info["weights"] = list(ensemble.weights)
    return ensemble.eval()


def load_policy(
    directory: str | pathlib.Path, device="cpu"
) -> RecurrentConvController | SymmetrisedPolicy | EnsemblePolicy:
    """Load a policy saved by save_policy, in eval mode. Raises ValueError naming the bad file."""
    directory = pathlib.Path(directory)
    config_path, weights_path = directory / CONFIG_FILE, directory / WEIGHTS_FILE
    if not config_path.is_file():
        raise ValueError(f"policy file {config_path} does not exist")
    try:
        data = json.loads(config_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{config_path} is not valid JSON: {err}") from err
    if isinstance(data, dict) and "ensemble" in data:
        return _load_ensemble(directory, data, device)
    try:
        config = ControllerConfig.from_dict(data["controller"])
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{config_path} does not hold a valid controller config: {err!r}") from err
    if not weights_path.is_file():
        raise ValueError(f"policy file {weights_path} does not exist")
    try:
        symmetries = [Symmetry(**{**s, "spheres": tuple(s["spheres"])}) for s in data.get("symmetries", [])]
    except (KeyError, TypeError) as err:
        raise ValueError(f"{config_path}: 'symmetries' must be a list of symmetries: {err!r}") from err
    try:
        tensors = load_file(str(weights_path))
    except (SafetensorError, OSError, ValueError) as err:
        raise ValueError(f"{weights_path} is not a readable safetensors file: {err}") from err

    policy = RecurrentConvController(config)
    expected = policy.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    if missing or unexpected:
        raise ValueError(
            f"{weights_path} does not match the config in {config_path}: "
            f"missing tensors {missing}, unexpected tensors {unexpected}"
        )
    for key, value in expected.items():
        if tensors[key].shape != value.shape:
            raise ValueError(
                f"{weights_path} does not match the config in {config_path}: tensor '{key}' has "
                f"shape {list(tensors[key].shape)}, the config needs {list(value.shape)}"
            )
        if not torch.isfinite(tensors[key]).all():
            raise ValueError(f"{weights_path}: tensor '{key}' contains NaN or infinite values")
    policy.load_state_dict(tensors)
    policy.training_info = data.get("training", {})  # how it was trained, incl. the SimConfig ("sim")
    policy = policy.to(device).eval()
    if "symmetries" in data:
        try:
            return SymmetrisedPolicy(policy, symmetries)
        except ValueError as err:
            raise ValueError(f"{config_path}: {err}") from err
    return policy


# Fields that may differ between the simulator a policy was trained in and one it drives.
SIM_FIELDS_FREE = ("resolution", "smoke", "smoke_gradients")


def sim_mismatch(trained: dict | None, current) -> dict:
    """{field: (trained, current)} for the SimConfig fields (apart from resolution and smoke) that differ.

    trained: the "sim" dict stored with a policy or checkpoint (None: unknown, no mismatch reported);
    current: a sim.SimConfig.
    """
    if not trained:
        return {}
    now = dataclasses.asdict(current)
    return {
        key: (trained.get(key), value)
        for key, value in now.items()
        if key not in SIM_FIELDS_FREE and trained.get(key) != value
    }


def available() -> list[str]:
    """Names of the policies shipped in models/pretrained/."""
    if not PRETRAINED_DIR.is_dir():
        return []
    return sorted(p.name for p in PRETRAINED_DIR.iterdir() if (p / CONFIG_FILE).is_file())


@dataclasses.dataclass(frozen=True)
class PolicyFacts:
    """What a policy's config.json says about it, read without its weights."""

    num_spheres: int  # the spheres it controls
    sees_flow: bool  # a diagnostic that also needs the fluid's velocity (models.flow_oracle)


def policy_facts(directory: str | pathlib.Path) -> PolicyFacts:
    """The PolicyFacts of a saved policy from its config files alone (an ensemble's from its members').

    Cheap enough to call for every shipped policy on each refresh of a list: a config is read again only when its
    file changed. Raises ValueError naming the file when a config does not say.
    """
    config_path = pathlib.Path(directory) / CONFIG_FILE
    try:
        changed = config_path.stat().st_mtime_ns
    except OSError as err:
        raise ValueError(f"policy file {config_path} does not exist") from err
    return _facts_of_config(config_path, changed)


@functools.lru_cache(maxsize=1024)
def _facts_of_config(config_path: pathlib.Path, _changed: int) -> PolicyFacts:
    try:
        data = json.loads(config_path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{config_path} is not readable JSON: {err}") from err
    if isinstance(data, dict) and isinstance(data.get("ensemble"), list) and data["ensemble"]:
        members = [policy_facts(config_path.parent / str(name)) for name in data["ensemble"]]
        return PolicyFacts(members[0].num_spheres, any(member.sees_flow for member in members))
    controller = data.get("controller") if isinstance(data, dict) else None
    spheres = controller.get("num_spheres", ControllerConfig.num_spheres) if isinstance(controller, dict) else None
    if not isinstance(spheres, int) or isinstance(spheres, bool):
        raise ValueError(f"{config_path} does not say how many spheres the policy controls")
    return PolicyFacts(spheres, controller.get("flow_oracle") is True)


def policy_directory(name: str) -> pathlib.Path:
    """The directory of a shipped policy by name ("keep", "move", "two_objects", "energy"), or one by path."""
    if name in available():
        return PRETRAINED_DIR / name
    if "/" in name and pathlib.Path(name).is_dir():
        return pathlib.Path(name)
    raise ValueError(f"no pretrained policy '{name}'; available: {available()} (or give a directory path)")


def load_pretrained(name: str, device="cpu") -> RecurrentConvController | SymmetrisedPolicy | EnsemblePolicy:
    """A shipped policy by name ("keep", "move", "two_objects", "energy"), or a policy directory by path."""
    return load_policy(policy_directory(name), device=device)


def load_controller(name: str, device="cpu") -> RecurrentConvController | SymmetrisedPolicy:
    """load_pretrained for the commands that work on one controller's weights; an ensemble is refused."""
    policy = load_pretrained(name, device=device)
    if isinstance(policy, EnsemblePolicy):
        raise ValueError(f"policy '{name}' is an ensemble of several controllers; name one of its members instead")
    return policy
