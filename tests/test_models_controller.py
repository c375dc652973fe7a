import math

import pytest
import torch

from models import ControllerConfig, RecurrentConvController
from models.features import reach_gate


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


def test_wrong_shapes_are_value_errors():
    policy = make(2)
    with pytest.raises(ValueError, match="2 sphere"):
        policy(*inputs(1, 1), policy.initial_hidden(1))
    with pytest.raises(ValueError, match="hidden state"):
        policy(*inputs(1, 2), policy.initial_hidden(3))
    with pytest.raises(ValueError, match="norm_groups"):
        ControllerConfig(feature_channels=30, norm_groups=4)
