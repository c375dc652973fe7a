from sim.calibrate import calibrate


def test_calibration_command_reports_a_landing_and_a_lift():
    row = calibrate(8)
    assert 73 <= row["free_fall_landing_step"] <= 150
    assert row["full_output_max_z"] > 10 and set(row["hover_z_after_300"]) == {0.5, 0.6}
