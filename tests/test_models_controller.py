import math

import pytest
import torch

from models import ControllerConfig, RecurrentConvController
from models.features import footprint_mask, reach_gate


def make(spheres=1, **kw):
    torch.manual_seed(0)
    return RecurrentConvController(ControllerConfig(num_spheres=spheres, **kw))


def inputs(batch, spheres):
    x = torch.rand(batch, spheres, 3) * 70 + 15
    return x, torch.randn(batch, spheres, 3) * 0.5, torch.rand(batch, spheres, 3) * 70 + 15


def test_initial_hidden_is_one_over_sqrt_hidden_channels():
    policy = make(hidden_channels=12)
    h = policy.initial_hidden(3)
    assert h.shape == (3, 12, 8, 8)
    assert torch.allclose(h, torch.full_like(h, 1 / math.sqrt(12)))


@pytest.mark.parametrize("spheres", [1, 2, 3])
def test_shapes_and_output_range(spheres):
    policy = make(spheres).eval()
    h = policy.initial_hidden(5)
    assert policy.stem.in_channels == 7 * spheres + policy.config.hidden_channels
    for _ in range(3):
        outputs, h = policy(*inputs(5, spheres), h)
        assert outputs.shape == (5, 8, 8) and h.shape == h.shape
        assert outputs.min() >= 0 and outputs.max() <= 1
        assert h.abs().max() <= 1  # the scaled residual update keeps the state bounded


def test_outputs_depend_on_the_sphere_and_goal():
    policy = make().eval()
    x, v, g = inputs(2, 1)
    h = policy.initial_hidden(2)
    base, _ = policy(x, v, g, h)
    moved, _ = policy(x + torch.tensor([20.0, 0.0, 0.0]), v, g, h)
    regoaled, _ = policy(x, v, g - torch.tensor([0.0, 10.0, 0.0]), h)
    assert not torch.allclose(base, moved) and not torch.allclose(base, regoaled)


def test_dropout_only_in_training():
    policy = make(dropout=0.5)
    x, v, g = inputs(2, 1)
    h = policy.initial_hidden(2)
    policy.eval()
    assert torch.equal(policy(x, v, g, h)[0], policy(x, v, g, h)[0])
    policy.train()
    assert not torch.equal(policy(x, v, g, h)[0], policy(x, v, g, h)[0])


def test_gradients_reach_the_inputs_and_every_parameter():
    policy = make()
    x, v, g = inputs(2, 1)
    x.requires_grad_(True)
    outputs, h = policy(x, v, g, policy.initial_hidden(2))
    (outputs.sum() + h.sum()).backward()
    assert x.grad.abs().sum() > 0
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.parameters())


def test_emitter_reach_switches_off_the_tiles_far_from_every_sphere():
    x, v, g = inputs(3, 2)
    free, gated = make(2).eval(), make(2, emitter_reach=20.0, emitter_reach_ramp=10.0).eval()
    h = free.initial_hidden(3)
    u_free, h_free = free(x, v, g, h)
    u_gated, h_gated = gated(x, v, g, h)
    gate = reach_gate(x, gated.config.scales, 20.0, 10.0)
    assert torch.allclose(u_gated, u_free * gate) and torch.equal(h_gated, h_free)
    assert (u_gated[gate == 0] == 0).all() and (gate == 0).any() and (gate == 1).any()
    with pytest.raises(ValueError, match="emitter_reach must be >= 0"):
        ControllerConfig(emitter_reach=-1.0)
    with pytest.raises(ValueError, match="emitter_reach_ramp must be > 0"):
        ControllerConfig(emitter_reach_ramp=0.0)


def test_a_lifted_gate_frees_every_emitter_while_a_sphere_is_far_from_its_goal():
    x, v, g = inputs(2, 1)
    g = x.clone()
    g[1, 0, 0] += 60.0  # episode 1's sphere is 60 units from its goal, episode 0's at it
    kw = dict(emitter_reach=20.0, emitter_reach_ramp=10.0)
    free, gated, lifted = make().eval(), make(**kw).eval(), make(**kw, emitter_reach_lift=30.0).eval()
    h = free.initial_hidden(2)
    u_free, u_gated, u_lifted = (p(x, v, g, h)[0] for p in (free, gated, lifted))
    assert torch.equal(u_lifted[0], u_gated[0]) and torch.allclose(u_lifted[1], u_free[1])
    assert not torch.allclose(u_gated[1], u_free[1])
    with pytest.raises(ValueError, match="emitter_reach_lift must be >= 0"):
        ControllerConfig(emitter_reach_lift=-1.0)
    with pytest.raises(ValueError, match="emitter_reach_lift_ramp must be > 0"):
        ControllerConfig(emitter_reach_lift_ramp=0.0)
    with pytest.raises(ValueError, match="it needs emitter_reach > 0"):
        ControllerConfig(emitter_reach_lift=30.0)


def test_wrong_shapes_are_value_errors():
    policy = make(2)
    with pytest.raises(ValueError, match="2 sphere"):
        policy(*inputs(1, 1), policy.initial_hidden(1))
    with pytest.raises(ValueError, match="hidden state"):
        policy(*inputs(1, 2), policy.initial_hidden(3))
    with pytest.raises(ValueError, match="norm_groups"):
        ControllerConfig(feature_channels=30, norm_groups=4)


def test_output_traces_are_exponential_averages_of_the_outputs_carried_after_the_hidden_state():
    policy = make(output_traces=(1.0, 4.0)).eval()
    h = policy.initial_hidden(2)
    assert h.shape == (2, 16 + 2, 8, 8) and (h[:, 16:] == 0).all()
    x, v, g = inputs(2, 1)
    expected = torch.zeros(2, 2, 8, 8)
    for _ in range(4):
        outputs, h = policy(x, v, g, h)
        expected = expected + torch.tensor([1.0, 0.25])[:, None, None] * (outputs.unsqueeze(1) - expected)
        torch.testing.assert_close(h[:, 16:], expected)
    torch.testing.assert_close(h[:, 16], outputs)  # a time constant of one step: the last outputs


@pytest.mark.parametrize(
    "memory, layer",
    [
        ({"output_traces": (10.0,)}, "trace_stem"),
        ({"error_averages": (10.0,)}, "average_stem"),
        ({"velocity_changes": True}, "change_stem"),
    ],
)
def test_a_memory_taken_on_starts_unseen(memory, layer):
    # Its convolution starts at zero: the policy steps as the same weights without it do, until it learns.
    blind = make().eval()
    blind_h = blind.initial_hidden(2)
    seeing = make(**memory).eval()
    seeing.take_over(blind)
    seeing_h = seeing.initial_hidden(2)
    x, v, g = inputs(2, 1)
    for _ in range(3):
        (u_blind, blind_h), (u_seeing, seeing_h) = blind(x, v, g, blind_h), seeing(x, v, g, seeing_h)
        torch.testing.assert_close(u_seeing, u_blind)
        torch.testing.assert_close(seeing_h[:, :16], blind_h)
    torch.nn.init.normal_(getattr(seeing, layer).weight, std=0.1)
    v = v * 1.5  # a change of velocity, for the policy that sees those
    assert not torch.allclose(seeing(x, v, g, seeing_h)[0], blind(x, v, g, blind_h)[0])


def test_error_averages_follow_each_spheres_goal_error_after_the_traces():
    policy = make(2, output_traces=(2.0,), error_averages=(1.0, 4.0)).eval()
    assert policy.config.state_channels == 16 + 1 + 2 * 6
    h = policy.initial_hidden(3)
    assert (h[:, 17:] == 0).all()  # no error seen yet
    x, v, g = inputs(3, 2)
    error = (g - x).flatten(1)  # [B, 6]: (sphere, axis)
    expected = torch.zeros(3, 6)
    for _ in range(3):
        _, h = policy(x, v, g, h)
        expected = expected + 0.25 * (error - expected)
        averages = h[:, 17:].view(3, 2, 6, 8, 8)  # (tau, sphere and axis) maps of one value each
        assert (averages == averages[..., :1, :1]).all()
        torch.testing.assert_close(averages[:, 0, :, 0, 0], error)  # a time constant of one step: the present
        torch.testing.assert_close(averages[:, 1, :, 0, 0], expected)


def test_error_averages_are_seen_on_the_footprint_only():
    averaging = make(error_averages=(10.0,)).eval()
    x, v, g = inputs(2, 1)
    averaging_h = averaging.initial_hidden(2)
    for _ in range(3):
        _, averaging_h = averaging(x, v, g, averaging_h)
    mask = footprint_mask(x[..., :2], averaging.config.scales)  # [B, 1, G, G]
    scale = averaging.config.scales.error_average_scale
    seen = averaging._on_footprints(averaging_h[:, 16:, 0, 0], mask, scale)  # [B, 3, G, G]
    assert ((seen != 0) == (mask != 0)).all()  # nowhere off the sphere's footprint
    squashed = torch.tanh(averaging_h[:, 16:, 0, 0] / averaging.config.scales.error_average_scale)  # [B, 3]
    torch.testing.assert_close(seen, squashed[..., None, None] * mask)


def test_error_averages_in_the_config():
    config = ControllerConfig(num_spheres=2, error_averages=(50.0, 200.0))
    assert ControllerConfig.from_dict(config.to_dict()) == config  # JSON's list back to a tuple
    assert config.state_channels == config.hidden_channels + 2 * 2 * 3
    with pytest.raises(ValueError, match="error average's time constant must be >= 1 step"):
        ControllerConfig(error_averages=(0.5,))
    with pytest.raises(ValueError, match="sees error averages"):
        make().take_over(make(error_averages=(25.0,)))
    with pytest.raises(ValueError, match=r"hidden state must be \[1, 19, 8, 8\]"):
        make(error_averages=(25.0,))(*inputs(1, 1), make().initial_hidden(1))


def test_velocity_changes_are_the_change_since_the_step_before_seen_on_the_footprint():
    policy = make(2, error_averages=(4.0,), velocity_changes=True).eval()
    assert policy.config.state_channels == 16 + 6 + 2 * 3 + 1
    h = policy.initial_hidden(3)
    x, v, g = inputs(3, 2)
    changes, state = policy._velocity_changes(h[:, 22:], v)
    assert (changes == 0).all()  # no velocity before the first step: no change seen
    _, h = policy(x, v, g, h)
    torch.testing.assert_close(h[:, 22:], state)
    assert (h[:, 22:] == h[:, 22:, :1, :1]).all() and (h[:, -1] == 1).all()
    torch.testing.assert_close(h[:, 22:28, 0, 0], v.flatten(1))  # the velocity at this step, held for the next
    faster = v + torch.tensor([0.01, -0.02, 0.03])
    changes, _ = policy._velocity_changes(h[:, 22:], faster)
    torch.testing.assert_close(changes, (faster - v).flatten(1))
    torch.nn.init.normal_(policy.change_stem.weight, std=1.0)  # once its convolution has weights, it acts
    assert not torch.allclose(policy(x, faster, g, h)[0], policy(x, v, g, h)[0])
    config = ControllerConfig(velocity_changes=True)
    assert ControllerConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match="sees the velocity changes"):
        make().take_over(make(velocity_changes=True))


def test_output_traces_in_the_config():
    config = ControllerConfig(output_traces=(25.0, 100.0))
    assert ControllerConfig.from_dict(config.to_dict()) == config  # JSON's list back to a tuple
    assert config.state_channels == config.hidden_channels + 2
    with pytest.raises(ValueError, match="time constant must be >= 1 step"):
        ControllerConfig(output_traces=(0.5,))
    with pytest.raises(ValueError, match="sees output traces"):
        make().take_over(make(output_traces=(25.0,)))
    policy = make(output_traces=(25.0,))
    with pytest.raises(ValueError, match=r"hidden state must be \[1, 17, 8, 8\]"):
        policy(*inputs(1, 1), make().initial_hidden(1))


@pytest.mark.parametrize(
    "options",
    [{}, {"error_maps": True, "output_traces": (25.0, 100.0), "error_averages": (50.0,), "velocity_changes": True}],
)
def test_policy_is_one_graph_for_torch_compile(options):
    # train / eval --compile-policy compile the policy whole: a graph break would cost it most of its speed-up
    policy = make(2, **options).train()
    positions, velocities, goals = inputs(3, 2)
    explanation = torch._dynamo.explain(policy)(positions, velocities, goals, policy.initial_hidden(3))
    assert explanation.graph_break_count == 0 and explanation.graph_count == 1
