import math

import pytest
import torch

from models import ControllerConfig, RecurrentConvController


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


def test_wrong_shapes_are_value_errors():
    policy = make(2)
    with pytest.raises(ValueError, match="2 sphere"):
        policy(*inputs(1, 1), policy.initial_hidden(1))
    with pytest.raises(ValueError, match="hidden state"):
        policy(*inputs(1, 2), policy.initial_hidden(3))
    with pytest.raises(ValueError, match="norm_groups"):
        ControllerConfig(feature_channels=30, norm_groups=4)
