"""The results table reads the evaluations' metrics files and judges each target from the numbers."""

import json

import pytest

from models import results_table


def _summary(median, mean=None, excess=None, volume=0.3, **extra):
    summary = {
        "final_distance": {"median": median, "mean": mean or median, "p90": 2 * median, "count": 100},
        "within_5_final": 0.5,
        "emitted_volume_mean": volume,
        **extra,
    }
    if excess is not None:
        summary["path_excess_percent"] = {"median": excess, "mean": excess, "p90": excess, "count": 100}
    return summary


def _write(root, task, summary, iterations=2000, init_from=None, averaged_from=None):
    (root / task).mkdir(parents=True)
    training = {"iterations": iterations, "init_from": init_from, "averaged_from": averaged_from}
    result = {"policy": "move", "policy_training": training, "steps_600": summary}
    (root / task / "metrics.json").write_text(json.dumps(result))


def test_targets_are_judged_from_the_measured_numbers(tmp_path):
    _write(tmp_path, "move", _summary(2.5, mean=3.0, excess=1.0, volume=0.30))
    _write(tmp_path, "move_wind", _summary(4.0, excess=12.0))  # excess above 10%: not met
    _write(tmp_path, "keep", _summary(1.0, within_5_every_step=0.99))
    energy = _summary(3.5, mean=4.4, excess=2.0, volume=0.08)  # volume cut 73%, 1.47x move's mean distance
    _write(tmp_path, "energy", energy, iterations=2000, init_from="move")
    rows = {line.split(" | ")[0].strip("| "): line for line in results_table.table(tmp_path).splitlines()[2:]}
    assert rows["move"].endswith("| yes |")
    assert rows["move_wind"].endswith("| no |")
    assert rows["keep"].endswith("| no |") and "within 5 at every step 99%" in rows["keep"]
    assert rows["energy"].endswith("| yes |") and "(2000 after move)" in rows["energy"]
    assert "against move: volume cut 73.3%, mean distance 1.47x" in rows["energy"]
    assert "not evaluated" in rows["two_objects"]


def test_two_objects_share(tmp_path):
    _write(tmp_path, "two_objects", _summary(30.0, excess=5.0, on_their_sides=0.96, on_its_side_by_sphere=[0.97, 0.99]))
    assert "both on their side 96%; sphere 1 / 2 on its side 97% / 99%" in results_table.table(tmp_path)
    assert results_table.target_met("two_objects", _summary(30.0, on_their_sides=0.9), None) == "no"


def test_a_weight_average_is_named_by_its_sources(tmp_path):
    _write(tmp_path, "keep", _summary(1.0, within_5_every_step=0.9), averaged_from=["keep_a", "keep_b"])
    assert "| move (weight average of keep_a, keep_b) |" in results_table.table(tmp_path)


def test_an_ensemble_is_named_by_its_members(tmp_path):
    (tmp_path / "keep").mkdir()
    summary = _summary(1.0, within_5_every_step=0.9)
    result = {"policy": "keep", "policy_training": {"ensemble_of": ["keep_a", "keep_b"]}, "steps_600": summary}
    (tmp_path / "keep" / "metrics.json").write_text(json.dumps(result))
    assert "| keep (outputs of keep_a and keep_b averaged) |" in results_table.table(tmp_path)
    weighted = {**result, "policy_training": {"ensemble_of": ["keep_a", "keep_b"], "weights": [0.75, 0.25]}}
    (tmp_path / "keep" / "metrics.json").write_text(json.dumps(weighted))
    assert "| keep (outputs of keep_a and keep_b averaged (shares 0.75, 0.25)) |" in results_table.table(tmp_path)


def test_corrupt_metrics_file_is_a_clear_error(tmp_path):
    (tmp_path / "move").mkdir()
    (tmp_path / "move" / "metrics.json").write_text("{not json")
    with pytest.raises(ValueError, match="move/metrics.json is not valid JSON"):
        results_table.table(tmp_path)


def test_a_gated_policy_says_where_its_emitters_are_off(tmp_path):
    _write(tmp_path, "energy", _summary(3.0), iterations=45, init_from="move_bptt240")
    path = tmp_path / "energy" / "metrics.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "emitter_reach": [25.0, 50.0]}))
    assert "(45 after move_bptt240; emitters gated off beyond 50 units of the sphere)" in results_table.table(tmp_path)
    lifted = {**json.loads(path.read_text()), "emitter_reach_lift": [35.0, 10.0]}
    path.write_text(json.dumps(lifted))
    lifted_text = "gated off beyond 50 units of the sphere, on while a sphere is over 40 units from its goal)"
    assert lifted_text in results_table.table(tmp_path)


def test_a_pursuing_policy_says_how_far_ahead_it_looks(tmp_path):
    _write(tmp_path, "move", _summary(3.0), iterations=60, init_from="move_still1000d")
    path = tmp_path / "move" / "metrics.json"
    setting = {"lead": 6.0, "output_smoothing": 0.5, "goal_damping": 30.0, "goal_integral": 0.003}
    pursuing = {**json.loads(path.read_text()), "pursuit": setting}
    path.write_text(json.dumps(pursuing))
    text = (
        "(60 after move_still1000d; pursuing the line to its goal 6 units ahead; outputs smoothed at 0.5; "
        "goal moved back by 30 time units of velocity; goal moved by 0.003 x its integrated error)"
    )
    assert text in results_table.table(tmp_path)
    plain = {**pursuing, "pursuit": dict.fromkeys(setting, 0.0)}
    path.write_text(json.dumps(plain))
    assert "(60 after move_still1000d)" in results_table.table(tmp_path)


def test_judged_shares_come_with_their_interval(tmp_path):
    _write(tmp_path, "keep", _summary(1.0, within_5_every_step=0.99, episodes=100))
    _write(tmp_path, "two_objects", _summary(30.0, excess=5.0, on_their_sides=0.84, episodes=100))
    text = results_table.table(tmp_path)
    assert "within 5 at every step 99% (95% interval 94.6-99.8%)" in text
    assert "both on their side 84% (95% interval 75.6-89.9%)" in text
