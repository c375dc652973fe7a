"""Weight averaging: the mean of the weights, symmetries kept, unlike policies refused, the command's output."""

import json

import pytest
import torch

from models import average, pretrained
from models.controller import ControllerConfig, RecurrentConvController
from models.symmetry import SymmetrisedPolicy, task_symmetries


def _controller(seed, hidden_channels=8):
    torch.manual_seed(seed)
    return RecurrentConvController(ControllerConfig(hidden_channels=hidden_channels)).eval()


def test_every_weight_is_the_mean_of_the_policies_weights():
    first, second = _controller(0), _controller(1)
    averaged = average.average_policies([first, second])
    assert isinstance(averaged, RecurrentConvController) and not averaged.training
    for key, value in averaged.state_dict().items():
        expected = (first.state_dict()[key] + second.state_dict()[key]) / 2
        torch.testing.assert_close(value, expected)


def test_averaging_a_policy_with_itself_changes_no_output():
    policy = _controller(0)
    averaged = average.average_policies([policy, policy])
    positions = 15 + 70 * torch.rand(3, 1, 3)
    inputs = (positions, positions * 0, positions, policy.initial_hidden(3))
    torch.testing.assert_close(averaged(*inputs), policy(*inputs))


def test_symmetrised_policies_average_into_a_symmetrised_one():
    symmetries = task_symmetries(1)
    averaged = average.average_policies([SymmetrisedPolicy(_controller(s), symmetries) for s in (0, 1)])
    assert isinstance(averaged, SymmetrisedPolicy) and averaged.symmetries == symmetries


@pytest.mark.parametrize(
    "policies, message",
    [
        ([_controller(0)], "at least two"),
        ([_controller(0), _controller(1, hidden_channels=16)], "another controller config"),
        ([_controller(0), SymmetrisedPolicy(_controller(1), task_symmetries(1))], "other symmetries"),
    ],
)
def test_unlike_policies_are_refused(policies, message):
    with pytest.raises(ValueError, match=message):
        average.average_policies(policies)


def test_the_command_saves_the_average_with_where_it_came_from(tmp_path, monkeypatch):
    monkeypatch.setattr(pretrained, "PRETRAINED_DIR", tmp_path)
    for seed in (0, 1):
        pretrained.save_policy(_controller(seed), tmp_path / f"p{seed}", {"task": "keep", "sim": {"dt": 0.5}})
    average.main(["p0", "p1"], export="soup")
    saved = json.loads((tmp_path / "soup" / pretrained.CONFIG_FILE).read_text())["training"]
    assert saved["averaged_from"] == ["p0", "p1"] and saved["sim"] == {"dt": 0.5}
    assert saved["trainings"] == [{"task": "keep"}, {"task": "keep"}]
    loaded = pretrained.load_pretrained("soup")
    expected = average.average_policies([_controller(0), _controller(1)])
    torch.testing.assert_close(loaded.state_dict(), expected.state_dict())
    with pytest.raises(ValueError, match="exists already"):
        average.main(["p0", "p1"], export="soup")


def test_policies_from_different_simulators_are_refused(tmp_path, monkeypatch):
    monkeypatch.setattr(pretrained, "PRETRAINED_DIR", tmp_path)
    for seed, dt in ((0, 0.5), (1, 1.0)):
        pretrained.save_policy(_controller(seed), tmp_path / f"p{seed}", {"sim": {"dt": dt}})
    with pytest.raises(ValueError, match="different simulators"):
        average.main(["p0", "p1"], export="soup")
    assert not (tmp_path / "soup").exists()
