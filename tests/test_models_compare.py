"""Paired comparison of two evaluations: the interval and the test by known values, the pooling and its refusals."""

import json

import pytest

from models import compare


def _write(folder, failed, seed=2, task="keep", policy="keep", episodes=100, steps=600):
    folder.mkdir(parents=True)
    result = {"task": task, "policy": policy, "seed": seed, "resolution": 32, "min_goal_height": None}
    result[f"steps_{steps}"] = {"episodes": episodes, "failed_episodes": failed}
    (folder / "metrics.json").write_text(json.dumps(result))
    return folder


def test_wilson_interval_known_values():
    assert compare.wilson_interval(0, 10) == pytest.approx((0.0, 0.27754), abs=1e-5)
    assert compare.wilson_interval(99, 100) == pytest.approx((0.94551, 0.99823), abs=1e-5)
    low, high = compare.wilson_interval(100, 100)  # every episode held: still not a certainty
    assert high == pytest.approx(1.0) and low == pytest.approx(0.96301, abs=1e-5)
    with pytest.raises(ValueError, match="successes"):
        compare.wilson_interval(11, 10)
    with pytest.raises(ValueError, match="trials"):
        compare.wilson_interval(0, 0)


def test_mcnemar_exact_p_is_the_two_sided_binomial_tail():
    assert compare.mcnemar_exact_p(0, 0) == 1.0
    assert compare.mcnemar_exact_p(0, 6) == pytest.approx(2 / 64)
    assert compare.mcnemar_exact_p(1, 3) == compare.mcnemar_exact_p(3, 1) == pytest.approx(2 * 5 / 16)
    assert compare.mcnemar_exact_p(5, 5) == 1.0
    with pytest.raises(ValueError, match=">= 0"):
        compare.mcnemar_exact_p(-1, 2)


def test_pooled_comparison_pairs_the_episodes_of_each_set(tmp_path):
    first = [_write(tmp_path / "a1", [3, 8, 9], seed=1), _write(tmp_path / "a2", [8], seed=2)]
    second = [_write(tmp_path / "b1", [3], seed=1, policy="other"), _write(tmp_path / "b2", [5, 8], seed=2)]
    result = compare.compare([compare.read_evaluation(f) for f in first], [compare.read_evaluation(f) for f in second])
    assert result.episodes == 200 and result.held == (196, 197)
    # Episode 8 of seed 1 and of seed 2 are different episodes: only seed 2's is failed by both.
    assert result.only == ({("seed 1", 8), ("seed 1", 9)}, {("seed 2", 5)})
    assert result.p_value == pytest.approx(1.0)
    text = compare.report(result)
    assert "failed by both (2): seed 1: 3; seed 2: 8" in text
    assert "failed by keep only (2): seed 1: 8, 9" in text and "(2 : 1): p = 1" in text


def test_evaluations_of_other_episodes_are_refused(tmp_path):
    first = compare.read_evaluation(_write(tmp_path / "a", [1], seed=1))
    with pytest.raises(ValueError, match="seed 1 and 2"):
        compare.compare([first], [compare.read_evaluation(_write(tmp_path / "b", [1], seed=2))])
    with pytest.raises(ValueError, match="episodes 100 and 50"):
        compare.compare([first], [compare.read_evaluation(_write(tmp_path / "c", [1], seed=1, episodes=50))])
    with pytest.raises(ValueError, match="given twice"):
        compare.compare([first, first], [first, first])
    with pytest.raises(ValueError, match="as many evaluations"):
        compare.compare([first], [])


def test_one_policy_run_two_ways_names_its_sides(tmp_path):
    first = compare.read_evaluation(_write(tmp_path / "a", [1, 2]))
    second = compare.read_evaluation(_write(tmp_path / "b", [2]))
    result = compare.compare([first], [second])
    assert result.policies == ("keep (first)", "keep (second)")
    assert "failed by keep (first) only (1): seed 2: 1" in compare.report(result)


def test_unreadable_evaluations_say_what_is_wrong(tmp_path, capsys):
    with pytest.raises(ValueError, match="does not exist"):
        compare.read_evaluation(tmp_path / "missing")
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "metrics.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        compare.read_evaluation(tmp_path / "broken")
    move = tmp_path / "move"
    move.mkdir()
    (move / "metrics.json").write_text(json.dumps({"task": "move", "steps_600": {"episodes": 100}}))
    with pytest.raises(ValueError, match="lists no failed episodes"):
        compare.read_evaluation(move)
    with pytest.raises(SystemExit, match="compare: .*does not exist"):
        compare.main([tmp_path / "missing"], [move])
    compare.main([_write(tmp_path / "a", [4])], [_write(tmp_path / "b", [])])
    assert "keep (first): 99 succeed, 99.0% (95% interval 94.6-99.8%)" in capsys.readouterr().out


def test_one_policy_alone_is_pooled_into_one_share(tmp_path, capsys):
    sets = [_write(tmp_path / "s1", [4, 9], seed=1), _write(tmp_path / "s2", [4], seed=2)]
    policy, episodes, failed = compare.pool([compare.read_evaluation(folder) for folder in sets])
    assert (policy, episodes, failed) == ("keep", 200, {("seed 1", 4), ("seed 1", 9), ("seed 2", 4)})
    compare.main(tuple(sets))
    out = capsys.readouterr().out
    assert "keep: 197 succeed, 98.5% (95% interval" in out and "failed: seed 1: 4, 9; seed 2: 4" in out
