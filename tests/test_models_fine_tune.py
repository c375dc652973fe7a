"""Fine-tunes: `--init-from` carries a policy over a changed controller, `--alongside` trains one member of an
ensemble with the others frozen (models/fine_tune.py)."""

import dataclasses

import pytest
import torch
from helpers import TINY, read_log

import sim
from models import pretrained, train
from models.controller import ControllerConfig, RecurrentConvController
from models.ensemble import EnsemblePolicy
from models.features import FeatureScales
from models.tasks import get_task


def test_alongside_trains_a_member_of_an_ensemble_with_the_others_frozen(tmp_path, monkeypatch):
    monkeypatch.setattr(pretrained, "PRETRAINED_DIR", tmp_path / "pretrained")
    torch.manual_seed(9)
    partners = [RecurrentConvController(ControllerConfig()).eval() for _ in range(2)]
    pretrained.save_policy(EnsemblePolicy(partners), tmp_path / "pair", {"ensemble_of": ["a", "b"]})
    config = train.TrainConfig(
        iterations=1, alongside=str(tmp_path / "pair"), export="third", run_dir=str(tmp_path / "run"), **TINY
    )
    train.main("keep", config)
    exported = pretrained.load_policy(tmp_path / "pretrained" / "third")
    assert isinstance(exported, EnsemblePolicy) and len(exported.members) == 3
    assert exported.training_info["ensemble_of"][:2] == ["a", "b"]
    assert exported.members[2].training_info["alongside"] == str(tmp_path / "pair")
    for partner, saved in zip(partners, exported.members):  # frozen
        assert all(torch.equal(v, saved.state_dict()[k]) for k, v in partner.state_dict().items())
    torch.manual_seed(config.seed)
    trained = RecurrentConvController(ControllerConfig()).train()
    learnt = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)["policy"]
    assert not torch.equal(learnt["stem.weight"], trained.state_dict()["stem.weight"])

    # The logged loss is that of the three policies' averaged outputs.
    scenario = get_task("keep").train
    world = sim.World(sim.SimConfig(resolution=8, smoke=False), batch_size=2, num_spheres=1)
    generator = torch.Generator()
    losses = []
    for candidate in (EnsemblePolicy([*partners, trained]), trained):
        train._seed_iteration(config.seed, 0, 0, generator)
        loss, *_ = train._episode_loss(candidate, world, scenario, config, 0.001, generator, "cpu")
        losses.append(loss.item())
    assert read_log(tmp_path / "run")[0]["loss"] == pytest.approx(losses[0], rel=1e-5)
    assert losses[1] != pytest.approx(losses[0], rel=1e-4)
    # Beside a weighted ensemble the trained member takes an equal share, the others theirs of the rest.
    pretrained.save_policy(EnsemblePolicy(partners, weights=[3, 1]), tmp_path / "weighted_pair")
    weighted_config = dataclasses.replace(
        config, alongside=str(tmp_path / "weighted_pair"), export="weighted_third", run_dir=str(tmp_path / "w")
    )
    train.main("keep", weighted_config)
    weighted_third = pretrained.load_policy(tmp_path / "pretrained" / "weighted_third")
    assert weighted_third.weights == pytest.approx((0.5, 1 / 6, 1 / 3))
    assert weighted_third.training_info["weights"] == pytest.approx([0.5, 1 / 6, 1 / 3])

    with pytest.raises(ValueError, match="--alongside .*must agree"):
        train.main("two_objects", dataclasses.replace(config, run_dir=str(tmp_path / "x"), export=None))
    with pytest.raises(ValueError, match="would overwrite --alongside third"):
        train.main("keep", dataclasses.replace(config, run_dir=str(tmp_path / "x"), alongside="third"))


def test_init_from_carries_the_weights_over_a_changed_observation_gain_dropout_and_reach(tmp_path):
    torch.manual_seed(5)
    source = RecurrentConvController(ControllerConfig())
    pretrained.save_policy(source, tmp_path / "source")
    tiny = {**TINY, "init_from": str(tmp_path / "source"), "lr": 0.0, "iterations": 1}
    rescaled = ControllerConfig(scales=FeatureScales(velocity_horizon=15.0), dropout=0.0, emitter_reach=20.0)
    train.main("move", train.TrainConfig(run_dir=str(tmp_path / "rescaled"), controller=rescaled, **tiny))
    weights = torch.load(tmp_path / "rescaled" / "checkpoint.pt", weights_only=True)["policy"]
    assert all(torch.equal(weights[k], v) for k, v in source.state_dict().items())
    with pytest.raises(ValueError, match="differs from this run's"):
        train.main("move", train.TrainConfig(run_dir=str(tmp_path / "x"), controller=ControllerConfig(depth=2), **tiny))


def assert_same_steps(source, policy, goals):
    """Three control steps of both policies from the same sphere state and hidden state give the same outputs."""
    source.eval()
    policy.eval()
    positions = torch.tensor([[[30.0, 60.0, 25.0]]])
    velocities = torch.tensor([[[0.3, -0.2, 0.1]]])
    h = source.initial_hidden(1)
    for _ in range(3):
        expected, h_expected = source(positions, velocities, goals, h)
        outputs, h = policy(positions, velocities, goals, h)
        torch.testing.assert_close(outputs, expected)
        torch.testing.assert_close(h, h_expected)
        positions = positions + velocities


def test_init_from_a_shallower_policy_starts_from_its_outputs(tmp_path):
    torch.manual_seed(6)
    source = RecurrentConvController(ControllerConfig(depth=2))
    pretrained.save_policy(source, tmp_path / "source")
    tiny = {**TINY, "init_from": str(tmp_path / "source"), "lr": 0.0, "iterations": 1}
    train.main("move", train.TrainConfig(run_dir=str(tmp_path / "deep"), controller=ControllerConfig(depth=4), **tiny))
    deeper = RecurrentConvController(ControllerConfig(depth=4))
    deeper.load_state_dict(torch.load(tmp_path / "deep" / "checkpoint.pt", weights_only=True)["policy"])
    assert deeper.blocks[3].conv.weight.abs().sum() == 0
    assert_same_steps(source, deeper, goals=torch.tensor([[[55.0, 40.0, 30.0]]]))
    with pytest.raises(ValueError, match="depth and feature_channels may grow"):
        train.main("move", train.TrainConfig(run_dir=str(tmp_path / "x"), controller=ControllerConfig(depth=1), **tiny))


def test_init_from_a_narrower_policy_starts_from_its_outputs_and_trains_the_new_channels(tmp_path):
    torch.manual_seed(11)
    source = RecurrentConvController(ControllerConfig(error_maps=True))  # 32 channels in 4 groups of 8
    pretrained.save_policy(source, tmp_path / "source")
    wide = ControllerConfig(feature_channels=64, norm_groups=8, depth=4, error_maps=True)
    tiny = {**TINY, "init_from": str(tmp_path / "source"), "iterations": 1}
    train.main("move", train.TrainConfig(run_dir=str(tmp_path / "wide"), controller=wide, lr=0.0, **tiny))
    wider = RecurrentConvController(wide)
    wider.load_state_dict(torch.load(tmp_path / "wide" / "checkpoint.pt", weights_only=True)["policy"])
    assert wider.stem.weight[32:].abs().min() > 0  # the new channels compute from the inputs
    assert wider.blocks[0].conv.weight[32:].abs().sum() > 0
    for read_by_source in (wider.blocks[0].conv.weight[:32, 32:], wider.emitter_head.weight[:, 32:]):
        assert read_by_source.abs().sum() == 0
    assert_same_steps(source, wider, goals=torch.tensor([[[55.0, 40.0, 30.0]]]))

    # One step of training moves the weights that read the new channels: the network can come to use them.
    train.main("move", train.TrainConfig(run_dir=str(tmp_path / "trained"), controller=wide, lr=1e-4, **tiny))
    learnt = torch.load(tmp_path / "trained" / "checkpoint.pt", weights_only=True)["policy"]
    assert learnt["emitter_head.weight"][:, 32:].abs().min() > 0
    assert learnt["blocks.0.conv.weight"][:32, 32:].abs().max() > 0

    regrouped = dataclasses.replace(wide, norm_groups=4)  # groups of 16 would mix the source's channels with new
    with pytest.raises(ValueError, match="groups of the same size"):
        train.main("move", train.TrainConfig(run_dir=str(tmp_path / "x"), controller=regrouped, **tiny))
    narrower = ControllerConfig(feature_channels=16, error_maps=True)
    with pytest.raises(ValueError, match="feature_channels may grow"):
        train.main("move", train.TrainConfig(run_dir=str(tmp_path / "x"), controller=narrower, **tiny))


def test_init_from_with_error_maps_keeps_the_outputs_and_learns_them_faster(tmp_path):
    torch.manual_seed(7)
    source = RecurrentConvController(ControllerConfig())
    pretrained.save_policy(source, tmp_path / "source")
    seeing = ControllerConfig(error_maps=True)
    tiny = {**TINY, "init_from": str(tmp_path / "source"), "iterations": 1, "controller": seeing}
    train.main("keep", train.TrainConfig(run_dir=str(tmp_path / "still"), lr=0.0, **tiny))
    policy = RecurrentConvController(seeing)
    policy.load_state_dict(torch.load(tmp_path / "still" / "checkpoint.pt", weights_only=True)["policy"])
    assert policy.error_stem.weight.abs().sum() == 0
    assert_same_steps(source, policy, goals=torch.tensor([[[32.0, 57.0, 26.0]]]))  # the error maps are not zero

    # One Adam step moves every weight by about the learning rate, the error maps' by error_maps_lr_scale times it.
    train.main("keep", train.TrainConfig(run_dir=str(tmp_path / "learnt"), lr=1e-4, error_maps_lr_scale=10.0, **tiny))
    learnt = torch.load(tmp_path / "learnt" / "checkpoint.pt", weights_only=True)["policy"]
    stem_step = (learnt["stem.weight"] - source.state_dict()["stem.weight"]).abs().max()
    assert stem_step == pytest.approx(1e-4, rel=0.01)
    assert learnt["error_stem.weight"].abs().max() == pytest.approx(1e-3, rel=0.01)
    with pytest.raises(ValueError, match="error_maps_lr_scale must be > 0"):
        train.main("keep", train.TrainConfig(run_dir=str(tmp_path / "x"), error_maps_lr_scale=0.0, **tiny))


@pytest.mark.parametrize(
    "field, lr_scale, layer",
    [
        ("output_traces", "output_traces_lr_scale", "trace_stem"),
        ("error_averages", "error_averages_lr_scale", "average_stem"),
    ],
)
def test_init_from_with_a_memory_trains_its_convolution_at_its_own_scale(tmp_path, field, lr_scale, layer):
    torch.manual_seed(8)
    pretrained.save_policy(RecurrentConvController(ControllerConfig()), tmp_path / "source")
    remembering = ControllerConfig(**{field: (20.0, 80.0)})
    tiny = {**TINY, "init_from": str(tmp_path / "source"), "iterations": 1, "controller": remembering}
    train.main("keep", train.TrainConfig(run_dir=str(tmp_path / "run"), lr=1e-4, **{lr_scale: 10.0}, **tiny))
    learnt = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)["policy"]
    assert learnt[f"{layer}.weight"].abs().max() == pytest.approx(1e-3, rel=0.01)  # from zero, 10x the lr
    with pytest.raises(ValueError, match=f"{lr_scale} must be > 0"):
        train.main("keep", train.TrainConfig(run_dir=str(tmp_path / "x"), **{lr_scale: 0.0}, **tiny))


def test_take_over_refuses_a_source_that_sees_more_than_the_policy():
    with pytest.raises(ValueError, match="sees the error maps"):
        RecurrentConvController(ControllerConfig()).take_over(
            RecurrentConvController(ControllerConfig(error_maps=True))
        )
