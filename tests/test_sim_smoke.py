import torch
from helpers import at, pattern, run, world


def test_smoke_rises_above_active_emitters_only_and_stays_bounded():
    w = world(resolution=16, smoke=True)
    state, _ = run(w, w.reset(at(-50, 50, 10)), pattern([(1, 1)]), 60)
    smoke = state.smoke[0]
    assert smoke.min() >= 0 and smoke.max() <= 1
    column = smoke[2:4, 2:4, :4].mean()  # above emitter (1, 1): x, y in [12.5, 25] = cells 2..3
    far = smoke[10:, 10:].mean()
    assert column > 0.1 and far < 1e-3
    assert not state.smoke.requires_grad


def test_smoke_off_stays_zero():
    w = world(resolution=8, smoke=False)
    state, _ = run(w, w.reset(at(50, 50, 10)), torch.ones(1, 8, 8), 5)
    assert state.smoke.abs().max() == 0
