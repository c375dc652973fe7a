import dataclasses
import json

import pytest
import torch

import models
from models import pretrained, reach
from models.symmetry import SymmetrisedPolicy


def test_with_emitter_reach_keeps_the_weights_and_sets_only_the_gate(saved_source):
    policy, root = saved_source
    gated = reach.with_emitter_reach(models.load_pretrained("source"), reach=20.0)
    assert gated.config == dataclasses.replace(policy.config, emitter_reach=20.0)
    assert gated.policy.config is gated.config  # the averaged copies share the one gated controller
    assert all(torch.equal(v, policy.state_dict()[k]) for k, v in gated.policy.state_dict().items())
    ramped = reach.with_emitter_reach(gated, ramp=5.0)
    assert ramped.config.emitter_reach == 20.0 and ramped.config.emitter_reach_ramp == 5.0
    assert reach.with_emitter_reach(gated, reach=0.0, ramp=10.0).config == policy.config  # no gate again
    with pytest.raises(ValueError, match="emitter_reach must be >= 0"):
        reach.with_emitter_reach(gated, reach=-1.0)


def test_the_command_exports_the_gated_policy(saved_source):
    policy, root = saved_source
    reach.main("source", emitter_reach=25.0, emitter_reach_ramp=50.0, export="gated")
    loaded = models.load_pretrained("gated")
    assert isinstance(loaded, SymmetrisedPolicy) and len(loaded.symmetries) == 8
    assert loaded.config == dataclasses.replace(policy.config, emitter_reach=25.0, emitter_reach_ramp=50.0)
    training = json.loads((root / "gated" / pretrained.CONFIG_FILE).read_text())["training"]
    assert training == {"task": "move", "emitter_reach_set_on": "source"}
    x = torch.tensor([[[10.0, 10.0, 20.0]]])
    outputs, _ = loaded(x, x * 0, x, loaded.initial_hidden(1))
    assert outputs[0, 7, 7] == 0 and outputs[0, 0, 0] > 0  # 106 units from the sphere: off; under it: on
    with pytest.raises(ValueError, match="exists already"):
        reach.main("source", emitter_reach=25.0, export="gated")
    reach.main("gated", emitter_reach=25.0, emitter_reach_lift=40.0, export="lifted")
    lifted = models.load_pretrained("lifted")
    assert lifted.config == dataclasses.replace(loaded.config, emitter_reach_lift=40.0)
    far_goal = x + torch.tensor([60.0, 60.0, 0.0])  # 85 units away: the gate is lifted
    outputs, _ = lifted(x, x * 0, far_goal, lifted.initial_hidden(1))
    assert outputs[0, 7, 7] > 0
