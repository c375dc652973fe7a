import torch
from helpers import UNDER_CENTRE, at, pattern, world

from sim.rollout import rollout


def test_recomputed_rollout_gives_the_same_gradient():
    w = world(resolution=8, dtype=torch.float64)
    level = torch.tensor(0.7, dtype=torch.float64, requires_grad=True)
    gradients = []
    for recompute in (False, True):
        start = w.reset(at(50, 50, 20, dtype=torch.float64))
        final, trajectory = rollout(
            w, start, lambda state: pattern(UNDER_CENTRE, dtype=torch.float64) * level, 12, recompute
        )
        assert trajectory.shape == (1, 12, 1, 3)
        gradients.append(torch.autograd.grad(final.positions[0, 0, 2], level)[0])
    assert torch.allclose(gradients[0], gradients[1], rtol=1e-10)
    assert gradients[0] != 0
