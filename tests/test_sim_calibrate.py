import pytest

from sim.calibrate import _off_centre_offsets, calibrate
from sim.config import SimConfig
from sim.world import World


@pytest.fixture(scope="module")
def row():
    return calibrate(8)


def test_calibration_command_reports_a_landing_and_a_lift(row):
    assert 73 <= row["free_fall_landing_step"] <= 150
    assert row["full_output_max_z"] > 10 and set(row["hover_z_after_300"]) == {0.5, 0.6}


def test_calibration_follows_an_off_centre_sphere_every_50_steps(row):
    offsets = row["off_centre_x_every_50"]
    assert set(offsets) == {1.0, 4.0}
    for start, series in offsets.items():
        assert len(series) == 7 and series[0] == start
        assert all(abs(x) < 50 for x in series)
        assert any(abs(x - start) > 0.1 for x in series[1:]), f"the sphere started at +{start} never moved"


def test_off_centre_sphere_mirrored_across_the_jets_moves_as_the_mirror_image(row):
    world = World(SimConfig(resolution=8, smoke=False))
    mirrored = _off_centre_offsets(world, -1.0)
    assert mirrored == [-x for x in row["off_centre_x_every_50"][1.0]]
    assert any(abs(x + 1.0) > 0.1 for x in mirrored[1:])  # it moved away from its start


def test_a_plume_at_the_centre_keeps_its_sphere_and_one_by_the_open_side_moves_it(row):
    drifts = row["patch_drift_x_every_50"]
    assert set(drifts) == {50.0, 75.0, 87.5}
    assert all(abs(x) < 1e-6 for x in drifts[50.0])  # the centred patch is mirror-symmetric in x
    for x in (75.0, 87.5):  # next to the open +x side the symmetry is gone
        assert len(drifts[x]) == 7 and any(abs(v) > 0.1 for v in drifts[x][1:])
