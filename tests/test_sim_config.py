import pytest

import sim


def test_defaults_are_the_papers_scene():
    cfg = sim.SimConfig()
    assert cfg.resolution == 32 and cfg.domain_size == 100 and cfg.dt == 0.5 and cfg.sphere_radius == 10
    assert cfg.emitter_grid == 8 and cfg.tile_size == 12.5
    assert cfg.max_wind_speed == pytest.approx(0.2 * cfg.max_emitter_speed)


@pytest.mark.parametrize(
    "field, value",
    [
        ("resolution", 2),
        ("dt", 0.0),
        ("viscosity", -1.0),
        ("advection", "upwind"),
        ("inlet_fraction", 1.5),
        ("sphere_radius", 60.0),
        ("max_emitter_speed", 0.0),
        ("viscosity", 100.0),
    ],
)
def test_bad_config_is_a_clear_error(field, value):
    with pytest.raises(ValueError, match="SimConfig"):
        sim.SimConfig(**{field: value})
