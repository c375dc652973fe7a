"""Output ensembles: the members' outputs averaged step by step, saving and loading, unlike members refused."""

import json

import pytest
import torch

from models import ensemble, pretrained
from models.controller import ControllerConfig, RecurrentConvController
from models.ensemble import EnsemblePolicy
from models.reach import with_emitter_reach
from models.symmetry import SymmetrisedPolicy, task_symmetries


def _controller(seed, **config):
    torch.manual_seed(seed)
    return RecurrentConvController(ControllerConfig(**config)).eval()


def _steps(policy, steps=3, batch=2):
    """The outputs of `steps` control steps from a fixed start, each with the hidden state the last left."""
    torch.manual_seed(11)
    positions, velocities = 15 + 70 * torch.rand(batch, 1, 3), 0.3 * torch.randn(batch, 1, 3)
    goals = 15 + 35 * torch.rand(batch, 1, 3)
    h, outputs = policy.initial_hidden(batch), []
    for _ in range(steps):
        u, h = policy(positions, velocities, goals, h)
        outputs.append(u)
        positions = positions + velocities
    return torch.stack(outputs)  # [steps, B, G, G]


def test_outputs_are_the_mean_of_the_members_each_with_its_own_memory():
    # A plain controller, one averaged over 8 symmetries (8 hidden rows per episode), one with error maps and a
    # smaller hidden state, one that carries output traces in its hidden state, and one its error averages,
    # averaged over the symmetries as well.
    members = [
        _controller(0),
        SymmetrisedPolicy(_controller(1), task_symmetries(1)),
        _controller(2, error_maps=True, hidden_channels=8),
        _controller(3, output_traces=(4.0,)),
        SymmetrisedPolicy(_controller(4, error_averages=(4.0,)), task_symmetries(1)),
    ]
    torch.nn.init.normal_(members[2].error_stem.weight, std=0.1)
    torch.nn.init.normal_(members[3].trace_stem.weight, std=0.1)
    torch.nn.init.normal_(members[4].policy.average_stem.weight, std=0.1)
    pair = EnsemblePolicy(members)
    # per episode, every member's state
    assert pair.initial_hidden(2).shape == (2, 16 + 8 * 16 + 8 + 17 + 8 * 19, 8, 8)
    expected = torch.stack([_steps(m) for m in members]).mean(dim=0)
    torch.testing.assert_close(_steps(pair), expected)
    assert not torch.allclose(_steps(members[0]), expected)


def test_shared_traces_follow_the_outputs_the_emitters_get():
    # A member with output traces beside one without: with shared traces its traces are the exponential average
    # of the ensemble's outputs; without, of its own. The member without traces is untouched either way.
    traced, plain = _controller(3, output_traces=(4.0, 2.0)), _controller(0)
    torch.nn.init.normal_(traced.trace_stem.weight, std=0.1)
    rates = torch.tensor([1 / 4.0, 1 / 2.0])[:, None, None, None]  # [traces, 1, 1, 1]
    final_traces = []
    for shared in (False, True):
        pair = EnsemblePolicy([traced, plain], shared_traces=shared)
        torch.manual_seed(11)
        positions, velocities = 15 + 70 * torch.rand(2, 1, 3), 0.3 * torch.randn(2, 1, 3)
        goals = 15 + 35 * torch.rand(2, 1, 3)
        h, h_traced, h_plain = pair.initial_hidden(2), traced.initial_hidden(2), plain.initial_hidden(2)
        expected = torch.zeros(2, 2, 8, 8)  # [traces, B, G, G]
        for _ in range(3):
            u, h = pair(positions, velocities, goals, h)
            own, h_traced = traced(positions, velocities, goals, h_traced)
            _, h_plain = plain(positions, velocities, goals, h_plain)
            expected = expected + rates * ((u if shared else own) - expected)
            positions = positions + velocities
        traces = h[:, 16:18].transpose(0, 1)  # after the traced member's 16 hidden channels
        torch.testing.assert_close(traces, expected)
        torch.testing.assert_close(h[:, 18:], h_plain)
        final_traces.append(traces)
    assert not torch.allclose(*final_traces)


def test_shared_traces_move_every_symmetric_copys_traces_in_its_own_frame():
    # Copies of one symmetrised policy alone emit their mean already, so a pair of two identical such policies
    # emits what either does alone, with shared traces too; a shift on the table moves each copy's traces by the
    # shift as that copy sees the emitters.
    symmetrised = SymmetrisedPolicy(_controller(3, output_traces=(4.0,)), task_symmetries(1))
    torch.nn.init.normal_(symmetrised.policy.trace_stem.weight, std=0.1)
    alone = _steps(symmetrised)
    torch.testing.assert_close(_steps(EnsemblePolicy([symmetrised, symmetrised], shared_traces=True)), alone)
    h = symmetrised.initial_hidden(1)
    shift = torch.zeros(1, 8, 8)
    shift[0, 1, 6] = 1.0  # one emitter, at x index 1, y index 6
    moved = symmetrised.shifted_traces(h, shift)[:, 16]  # [8 copies, G, G]
    corners = {(i, j) for copy in moved for i, j in copy.nonzero().tolist()}
    assert corners == {(1, 6), (6, 1), (1, 1), (6, 6)}  # the emitter's images under the 8 symmetries
    torch.testing.assert_close(moved.sum(), torch.tensor(8 / 4.0))  # rate 1 / tau at one emitter per copy
    torch.testing.assert_close(moved[0, 1, 6], torch.tensor(1 / 4.0))  # the identity copy sees it where it is


def test_an_emitter_reach_gates_every_member():
    pair = with_emitter_reach(
        EnsemblePolicy([_controller(0), SymmetrisedPolicy(_controller(1), task_symmetries(1))]), 20.0, lift=30.0
    )
    assert [m.config.emitter_reach for m in pair.members] == [20.0, 20.0]
    assert [m.config.emitter_reach_lift for m in pair.members] == [30.0, 30.0]


def test_a_saved_ensemble_loads_with_the_same_outputs(tmp_path):
    pair = EnsemblePolicy([_controller(0), SymmetrisedPolicy(_controller(1), task_symmetries(1))])
    for member in pair.members:
        member.training_info = {"sim": {"resolution": 32}}
    pretrained.save_policy(pair, tmp_path / "pair", {"ensemble_of": ["a", "b"]})
    loaded = pretrained.load_policy(tmp_path / "pair")
    assert isinstance(loaded, EnsemblePolicy) and isinstance(loaded.members[1], SymmetrisedPolicy)
    assert loaded.training_info == {"ensemble_of": ["a", "b"], "sim": {"resolution": 32}}
    torch.testing.assert_close(_steps(loaded), _steps(pair))


def test_shared_traces_are_saved_loaded_and_checked(tmp_path, monkeypatch):
    monkeypatch.setattr(pretrained, "PRETRAINED_DIR", tmp_path)
    traced = _controller(3, output_traces=(4.0,))
    torch.nn.init.normal_(traced.trace_stem.weight, std=0.1)
    pretrained.save_policy(traced, tmp_path / "traced")
    pretrained.save_policy(_controller(0), tmp_path / "plain")
    ensemble.main(["traced", "plain"], "shared", shared_traces=True)
    ensemble.main(["traced", "plain"], "own")
    shared, own = pretrained.load_pretrained("shared"), pretrained.load_pretrained("own")
    assert shared.shared_traces and not own.shared_traces
    torch.testing.assert_close(_steps(shared), _steps(EnsemblePolicy([traced, _controller(0)], shared_traces=True)))
    assert not torch.allclose(_steps(shared), _steps(own))
    config = tmp_path / "shared" / "config.json"
    config.write_text(json.dumps({**json.loads(config.read_text()), "shared_traces": "yes"}))
    with pytest.raises(ValueError, match="'shared_traces' must be true or false"):
        pretrained.load_policy(tmp_path / "shared")


def test_unlike_members_and_nested_or_broken_ensembles_are_refused(tmp_path):
    with pytest.raises(ValueError, match="at least two"):
        EnsemblePolicy([_controller(0)])
    sphere = torch.full((1, 1, 3), 30.0)
    with pytest.raises(ValueError, match=r"hidden state must be \[B, 32, G, G\]"):
        EnsemblePolicy([_controller(0), _controller(1)])(sphere, torch.zeros(1, 1, 3), sphere, torch.zeros(1, 16, 8, 8))
    with pytest.raises(ValueError, match="must agree"):
        EnsemblePolicy([_controller(0), _controller(1, num_spheres=2)])

    pair = EnsemblePolicy([_controller(0), _controller(1)])
    pretrained.save_policy(pair, tmp_path / "pair")
    with pytest.raises(ValueError, match="is an ensemble of several controllers"):
        pretrained.load_controller(str(tmp_path / "pair"))
    config = tmp_path / "pair" / "config.json"
    for outside in ("../elsewhere", ".", "member_0/.."):  # "." would load the ensemble as its own member
        config.write_text(json.dumps({"ensemble": ["member_0", outside]}))
        with pytest.raises(ValueError, match="sub-directory names"):
            pretrained.load_policy(tmp_path / "pair")
    config.write_text(json.dumps({"ensemble": ["member_0", "member_2"]}))
    with pytest.raises(ValueError, match="member_2.*does not exist"):
        pretrained.load_policy(tmp_path / "pair")
    (tmp_path / "pair" / "member_1" / "model.safetensors").write_bytes(b"not weights")
    config.write_text(json.dumps({"ensemble": ["member_0", "member_1"]}))
    with pytest.raises(ValueError, match="member_1.*not a readable safetensors"):
        pretrained.load_policy(tmp_path / "pair")


def test_the_command_saves_an_ensemble_and_refuses_to_nest_one(tmp_path, monkeypatch):
    monkeypatch.setattr(pretrained, "PRETRAINED_DIR", tmp_path)
    for seed in (0, 1):
        pretrained.save_policy(_controller(seed), tmp_path / f"p{seed}")
    ensemble.main(["p0", "p1"], "pair")
    assert pretrained.load_pretrained("pair").training_info["ensemble_of"] == ["p0", "p1"]
    assert "pair" in pretrained.available()
    with pytest.raises(ValueError, match="is an ensemble already"):
        ensemble.main(["pair", "p0"], "nested")
    with pytest.raises(ValueError, match="exists already"):
        ensemble.main(["p0", "p1"], "pair")


def test_weights_share_the_outputs_as_listing_a_member_several_times_does():
    # As two_objects_bag3 and two_objects_bag3w (models/EXPERIMENTS.md): one member listed three times beside
    # three others is the ensemble weighted 3:1:1:1, at four members' cost instead of six.
    members = [_controller(seed) for seed in range(4)]
    weighted = EnsemblePolicy(members, weights=[3, 1, 1, 1])
    assert weighted.weights == (0.5, 1 / 6, 1 / 6, 1 / 6)
    listed = EnsemblePolicy([members[0], members[0], *members])
    torch.testing.assert_close(_steps(weighted), _steps(listed))
    assert not torch.allclose(_steps(weighted), _steps(EnsemblePolicy(members)))
    assert EnsemblePolicy(members, weights=[2.0] * 4).weights is None  # equal shares: the plain mean
    for bad, message in (
        ([1, 1], "needs 4 weights, got 2"),
        ([1, 0, 1, 1], "finite numbers > 0"),
        ([1, float("nan"), 1, 1], "finite numbers > 0"),
        ([1, "2", 1, 1], "finite numbers > 0"),
        (3, "a list of numbers"),
    ):
        with pytest.raises(ValueError, match=message):
            EnsemblePolicy(members, weights=bad)


def test_weights_are_saved_loaded_and_checked(tmp_path, monkeypatch):
    monkeypatch.setattr(pretrained, "PRETRAINED_DIR", tmp_path)
    for seed in (0, 1, 2):
        pretrained.save_policy(_controller(seed), tmp_path / f"p{seed}")
    ensemble.main(["p0", "p1", "p2"], "weighted", weights=[2.0, 1.0, 1.0])
    ensemble.main(["p0", "p1", "p2"], "equal", weights=[1.0, 1.0, 1.0])
    weighted = pretrained.load_pretrained("weighted")
    assert weighted.weights == (0.5, 0.25, 0.25) and weighted.training_info["weights"] == [0.5, 0.25, 0.25]
    members = [pretrained.load_pretrained(f"p{seed}") for seed in (0, 1, 2)]
    torch.testing.assert_close(_steps(weighted), _steps(EnsemblePolicy(members, weights=[2, 1, 1])))
    equal = tmp_path / "equal" / "config.json"
    assert "weights" not in json.loads(equal.read_text()) and pretrained.load_pretrained("equal").weights is None
    config = tmp_path / "weighted" / "config.json"
    saved = json.loads(config.read_text())
    for bad, message in (([0.5, 0.5], "needs 3 weights"), ([0.5, -0.25, 0.75], "> 0"), ("heavy", "list of numbers")):
        config.write_text(json.dumps({**saved, "weights": bad}))
        with pytest.raises(ValueError, match=f"{config}.*{message}"):
            pretrained.load_policy(tmp_path / "weighted")
    with pytest.raises(ValueError, match="needs 3 weights"):
        ensemble.main(["p0", "p1", "p2"], "short", weights=[1.0, 2.0])
    assert not (tmp_path / "short").exists()
