"""The controller benchmark command runs, reports what it measured, and rejects malformed sizes and policies."""

import dataclasses
import json

import pytest

from models import bench
from models.controller import ControllerConfig, RecurrentConvController
from models.ensemble import EnsemblePolicy
from models.pretrained import save_policy


def test_measure_reports_positive_timings_and_the_parameter_count():
    config = ControllerConfig(feature_channels=8, hidden_channels=4, depth=1, norm_groups=2)
    row = bench.measure(config, steps=3, window=4, repeats=1)
    assert row["parameters"] == sum(p.numel() for p in RecurrentConvController(config).parameters())
    for key in ("forward_ms_b1", "forward_ms_b16", "forward_backward_ms_b1"):
        assert row[key] > 0
    assert "| 8 | 4 | 1 |" in bench.format_table([row])


def test_main_writes_json(tmp_path):
    out = tmp_path / "bench.json"
    bench.main(sizes=("8x4x1",), steps=2, window=2, repeats=1, out=out)
    rows = json.loads(out.read_text())["rows"]
    assert [r["depth"] for r in rows] == [1]


def test_malformed_size_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="not M_THETAxM_HxDEPTH"):
        bench.main(sizes=("32x16",), out=tmp_path / "b.json")


def test_pretrained_policies_are_timed_as_the_playground_runs_them(tmp_path):
    config = ControllerConfig(feature_channels=8, hidden_channels=4, depth=1, norm_groups=2)
    members = [RecurrentConvController(config), RecurrentConvController(config)]
    save_policy(members[0], tmp_path / "one")
    save_policy(EnsemblePolicy(members), tmp_path / "pair")
    out = tmp_path / "bench.json"
    bench.main(policies=(str(tmp_path / "one"), str(tmp_path / "pair")), steps=2, repeats=1, out=out)
    rows = json.loads(out.read_text())["rows"]
    assert [r["controllers"] for r in rows] == [1, 2] and all(r["forward_ms_b1"] > 0 for r in rows)

    save_policy(RecurrentConvController(dataclasses.replace(config, flow_oracle=True)), tmp_path / "oracle")
    with pytest.raises(SystemExit, match="sees the fluid"):
        bench.main(policies=(str(tmp_path / "oracle"),), out=out)
    with pytest.raises(SystemExit, match="no pretrained policy 'no_such_policy'"):
        bench.main(policies=("no_such_policy",), out=out)
