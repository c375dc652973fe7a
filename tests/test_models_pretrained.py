import dataclasses
import json
import os

import pytest
import torch

import models
import sim
from models.ensemble import EnsemblePolicy
from models.flow_oracle import FLOW_MAP_CHANNELS
from models.pretrained import (
    CONFIG_FILE,
    PRETRAINED_DIR,
    WEIGHTS_FILE,
    PolicyFacts,
    available,
    policy_facts,
    sim_mismatch,
)


@pytest.fixture
def saved(tmp_path):
    torch.manual_seed(0)
    policy = models.RecurrentConvController(models.ControllerConfig(hidden_channels=8)).eval()
    models.save_policy(policy, tmp_path / "p", {"task": "move"})
    return policy, tmp_path / "p"


def test_round_trip_gives_the_same_policy(saved):
    policy, path = saved
    loaded = models.load_pretrained(str(path))
    assert loaded.config == policy.config and not loaded.training
    x = torch.rand(2, 1, 3) * 70 + 15
    h = policy.initial_hidden(2)
    assert torch.equal(policy(x, x * 0, x, h)[0], loaded(x, x * 0, x, h)[0])
    assert json.loads((path / CONFIG_FILE).read_text())["training"] == {"task": "move"}


def test_corrupt_weights_name_the_file(saved):
    _, path = saved
    (path / WEIGHTS_FILE).write_bytes(b"\x00garbage" * 10)
    with pytest.raises(ValueError, match=f"{WEIGHTS_FILE}.*safetensors"):
        models.load_pretrained(str(path))


def test_corrupt_config_names_the_file(saved):
    _, path = saved
    (path / CONFIG_FILE).write_text("{not json")
    with pytest.raises(ValueError, match=f"{CONFIG_FILE}.*not valid JSON"):
        models.load_pretrained(str(path))
    (path / CONFIG_FILE).write_text(json.dumps({"controller": {"hidden_channels": -3}}))
    with pytest.raises(ValueError, match="valid controller config"):
        models.load_pretrained(str(path))


def test_policy_facts_come_from_the_config_files_and_follow_their_changes(saved, tmp_path):
    _, path = saved
    assert policy_facts(path) == PolicyFacts(num_spheres=1, sees_flow=False)
    pair = [models.RecurrentConvController(models.ControllerConfig(num_spheres=2, hidden_channels=8))]
    pair.append(models.RecurrentConvController(dataclasses.replace(pair[0].config, flow_oracle=True)))
    models.save_policy(EnsemblePolicy(pair), tmp_path / "pair")
    assert policy_facts(tmp_path / "pair") == PolicyFacts(num_spheres=2, sees_flow=True)  # from its members'

    config = path / CONFIG_FILE
    written = config.stat().st_mtime_ns

    def rewrite(text: str) -> None:  # each rewrite a second after the last: file times may be coarser than a test
        nonlocal written
        config.write_text(text)
        written += 10**9
        os.utime(config, ns=(written, written))

    data = json.loads(config.read_text())
    data["controller"]["num_spheres"] = 3
    rewrite(json.dumps(data))
    assert policy_facts(path).num_spheres == 3
    rewrite("{not json")
    with pytest.raises(ValueError, match=f"{CONFIG_FILE} is not readable JSON"):
        policy_facts(path)
    rewrite(json.dumps({"training": {}}))
    with pytest.raises(ValueError, match="does not say how many spheres"):
        policy_facts(path)
    with pytest.raises(ValueError, match="does not exist"):
        policy_facts(tmp_path / "nothing")


def test_mismatched_config_names_the_tensor(saved):
    _, path = saved
    data = json.loads((path / CONFIG_FILE).read_text())
    data["controller"]["hidden_channels"] = 16  # the weights were saved with 8
    (path / CONFIG_FILE).write_text(json.dumps(data))
    with pytest.raises(
        ValueError,
        match=r"does not match.*tensor 'input_norm.weight' has shape \[15\], the config needs \[23\]",
    ):
        models.load_pretrained(str(path))
    data["controller"]["hidden_channels"], data["controller"]["depth"] = 8, 5
    (path / CONFIG_FILE).write_text(json.dumps(data))
    with pytest.raises(ValueError, match="missing tensors"):
        models.load_pretrained(str(path))


def test_missing_policy():
    with pytest.raises(ValueError, match="no pretrained policy 'nope'"):
        models.load_pretrained("nope")


def test_shipped_policies_load_and_are_small():
    for name in available():
        policy = models.load_pretrained(name)
        weights = list((PRETRAINED_DIR / name).rglob(WEIGHTS_FILE))  # an ensemble's: one per member
        assert weights and all(path.stat().st_size < 1_000_000 for path in weights)
        seen = {"flow": torch.zeros(1, FLOW_MAP_CHANNELS, 8, 8)} if policy.sees_flow else {}  # a diagnostic's
        state = (torch.full((1, policy.config.num_spheres, 3), 40.0),) * 3
        outputs, _ = policy(*state, policy.initial_hidden(1), **seen)
        assert outputs.shape == (1, 8, 8)


def test_sim_mismatch_ignores_resolution_only():
    trained = dataclasses.asdict(sim.SimConfig(resolution=16))
    assert sim_mismatch(trained, sim.SimConfig(resolution=32, smoke=False)) == {}
    assert sim_mismatch({**trained, "gravity": 0.05}, sim.SimConfig()) == {"gravity": (0.05, 0.03)}
    assert sim_mismatch(None, sim.SimConfig()) == {}
