"""The training-log summary: cost and learning curve from a hand-made metrics.jsonl."""

import json

import pytest

from models import training_log


def _write_log(path, rows):
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_summary_of_a_hand_made_log(tmp_path):
    rows = [{"iteration": i, "final_distance": float(40 - i), "seconds": 2.0} for i in range(4)]
    rows.append({"iteration": 3, "final_distance": 30.0, "seconds": 4.0})  # a resumed run replays iteration 3
    _write_log(tmp_path / "metrics.jsonl", rows)
    summary = training_log.main(run_dir=tmp_path, block=2, out=tmp_path / "curve.png")
    assert summary["iterations"] == 4
    assert summary["total_hours"] == pytest.approx((2 + 2 + 2 + 4) / 3600)
    assert [c["final_distance_median"] for c in summary["curve"]] == [39.5, 34.0]
    assert (tmp_path / "curve.png").stat().st_size > 1000


def test_optional_columns_only_where_every_record_logged_them(tmp_path):
    rows = [{"iteration": i, "final_distance": 10.0, "seconds": 1.0} for i in range(4)]
    for row, volume in zip(rows[1:], (0.2, 0.3, 0.5)):  # iteration 0 from a run before volumes were logged
        row["emitted_volume"] = volume
    for row in rows[2:]:  # the emitters' change was logged later still
        row["emitter_change"] = 0.1
    _write_log(tmp_path / "metrics.jsonl", rows)
    summary = training_log.summarise(training_log.read_log(tmp_path / "metrics.jsonl"), block=2)
    assert [c["emitted_volume_mean"] for c in summary["curve"]] == [None, pytest.approx(0.4)]
    assert [c["emitter_change_mean"] for c in summary["curve"]] == [None, pytest.approx(0.1)]


def test_pool_starts_are_counted_only_for_runs_that_started_from_a_pool(tmp_path):
    starts = ["pool", "pool", "drawn", "pool"]
    rows = [{"iteration": i, "final_distance": 10.0, "seconds": 1.0, "start": s} for i, s in enumerate(starts)]
    _write_log(tmp_path / "metrics.jsonl", rows)
    assert training_log.summarise(training_log.read_log(tmp_path / "metrics.jsonl"))["pool_starts"] == 3
    _write_log(tmp_path / "metrics.jsonl", [{**r, "start": "drawn"} for r in rows])
    assert training_log.summarise(training_log.read_log(tmp_path / "metrics.jsonl"))["pool_starts"] is None
    _write_log(tmp_path / "metrics.jsonl", [{k: v for k, v in r.items() if k != "start"} for r in rows])
    assert training_log.summarise(training_log.read_log(tmp_path / "metrics.jsonl"))["pool_starts"] is None


def test_two_runs_losses_paired_by_iteration(tmp_path):
    own, other = tmp_path / "own", tmp_path / "other"
    for run, losses in ((own, [5.0, 2.0, 7.0, 1.0]), (other, [6.0, 3.0, 4.0])):
        run.mkdir()
        _write_log(
            run / "metrics.jsonl",
            [{"iteration": i, "loss": v, "final_distance": 1.0, "seconds": 1.0} for i, v in enumerate(losses)],
        )
    summary = training_log.main(run_dir=own, out=tmp_path / "curve.png", against=other)
    assert summary["paired"] == {"iterations": 3, "lower": 2, "loss_mean": 14 / 3, "other_loss_mean": 13 / 3}
    _write_log(other / "metrics.jsonl", [{"iteration": 9, "loss": 1.0, "final_distance": 1.0, "seconds": 1.0}])
    with pytest.raises(ValueError, match="no iteration in common"):
        training_log.main(run_dir=own, out=tmp_path / "curve.png", against=other)


def test_bad_logs_are_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="no training log"):
        training_log.read_log(tmp_path / "missing.jsonl")
    (tmp_path / "metrics.jsonl").write_text('{"iteration": 0, "final_distance": 1, "seconds": 1}\nnot json\n')
    with pytest.raises(ValueError, match="metrics.jsonl:2 is not a training record"):
        training_log.read_log(tmp_path / "metrics.jsonl")
    (tmp_path / "metrics.jsonl").write_text("\n")
    with pytest.raises(ValueError, match="empty"):
        training_log.summarise(training_log.read_log(tmp_path / "metrics.jsonl"))
