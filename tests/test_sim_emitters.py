import pytest
import torch

import sim
from sim import emitters


@pytest.mark.parametrize("resolution", [8, 13, 32])
def test_inlet_coverage_gives_exact_inlet_area(resolution):
    cfg = sim.SimConfig(resolution=resolution)
    coverage = emitters.inlet_coverage(cfg, "cpu", torch.float64)
    assert torch.allclose(coverage.sum(0) * cfg.cell_size, torch.full((8,), 0.6 * 12.5, dtype=torch.float64))
    outputs = torch.rand(2, 8, 8, dtype=torch.float64)
    floor = emitters.floor_velocity(coverage, outputs, cfg.max_emitter_speed)
    assert torch.allclose(floor.sum((1, 2)) * cfg.cell_size**2, emitters.emitted_volume_rate(cfg, outputs))


def test_one_emitter_blows_only_over_its_inlet():
    cfg = sim.SimConfig(resolution=32)
    coverage = emitters.inlet_coverage(cfg, "cpu", torch.float32)
    outputs = torch.zeros(1, 8, 8)
    outputs[0, 2, 5] = 1.0
    floor = emitters.floor_velocity(coverage, outputs, cfg.max_emitter_speed)[0]
    x = (torch.arange(32) + 0.5) * cfg.cell_size
    blowing = floor > 0
    assert blowing.any()
    xs, ys = x[blowing.nonzero()[:, 0]], x[blowing.nonzero()[:, 1]]
    assert xs.min() > 25 and xs.max() < 37.5 and ys.min() > 62.5 and ys.max() < 75
    assert floor.max() <= cfg.max_emitter_speed + 1e-6
