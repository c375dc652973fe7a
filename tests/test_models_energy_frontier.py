"""The energy frontier gathers every energy evaluation and judges each against the move reference."""

import json

import pytest

from models import energy_frontier


def _write(folder, task, volume, mean, policy="p", **extra):
    folder.mkdir(parents=True)
    summary = {"emitted_volume_mean": volume, "final_distance": {"mean": mean}, "off_table_final": 0.1}
    result = {"task": task, "policy": policy, "seed": 1, "steps_600": summary, **extra}
    (folder / "metrics.json").write_text(json.dumps(result))


def test_frontier_gathers_energy_evaluations_and_judges_the_target(tmp_path):
    with pytest.raises(ValueError, match="no 600-step move evaluation"):
        energy_frontier.frontier(tmp_path)
    _write(tmp_path / "move", "move", volume=0.40, mean=4.0)
    _write(tmp_path / "energy", "energy", volume=0.10, mean=5.6, policy="shipped")  # cut 75%, 1.4x: met
    _write(tmp_path / "close" / "energy", "energy", volume=0.30, mean=4.4, policy="close")  # cut 25%: not
    _write(tmp_path / "close" / "keep", "keep", volume=0.05, mean=1.0)  # another task: left out
    _write(tmp_path / "high" / "energy", "energy", volume=0.1, mean=9.0, min_goal_height=40.0)  # a subset: left out
    _write(tmp_path / "other" / "energy", "energy", volume=0.1, mean=4.0, seed=2)  # other episodes: left out
    _write(tmp_path / "gated" / "energy", "energy", volume=0.35, mean=4.0, policy="move", emitter_reach=[25.0, 50.0])

    rows = energy_frontier.frontier(tmp_path)
    assert [(row["folder"], row["met"]) for row in rows] == [
        ("gated/energy", False),
        ("close/energy", False),
        ("energy", True),
    ]
    assert rows[0]["policy"] == "move (reach 25, ramp 50)"
    assert rows[2]["cut"] == pytest.approx(0.75) and rows[2]["ratio"] == pytest.approx(1.4)
    assert "| shipped | energy | 0.100 | 75.0% | 5.6 | 1.40x | 10% | met |" in energy_frontier.markdown(rows)

    energy_frontier.main(tmp_path)
    assert (tmp_path / "energy_frontier.png").stat().st_size > 0

    # against a stiller candidate move, nearer on the mean, the shipped energy misses the distance bar
    _write(tmp_path / "candidate" / "move", "move", volume=0.40, mean=2.0)
    against_candidate = energy_frontier.frontier(tmp_path, move_dir=tmp_path / "candidate" / "move")
    assert [row["met"] for row in against_candidate] == [False, False, False]
    assert against_candidate[2]["ratio"] == pytest.approx(2.8)
    with pytest.raises(ValueError, match="no 600-step move evaluation in .*nowhere"):
        energy_frontier.frontier(tmp_path, move_dir=tmp_path / "nowhere")
