import os
import sys

import pytest
import torch

# Tests run single-threaded: small grids are dominated by per-op overhead, and on 2 cores intra-op threads
# fight the other test processes.
torch.set_num_threads(1)
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture
def saved_source(tmp_path, monkeypatch):
    """(a small controller, the folder it is saved in): the controller averaged over the 8 symmetries of move,
    saved as the pretrained policy "source" in a PRETRAINED_DIR of its own (tmp_path)."""
    import models
    from models import pretrained
    from models.symmetry import SymmetrisedPolicy, task_symmetries

    monkeypatch.setattr(pretrained, "PRETRAINED_DIR", tmp_path)
    torch.manual_seed(0)
    policy = models.RecurrentConvController(models.ControllerConfig(hidden_channels=8)).eval()
    models.save_policy(SymmetrisedPolicy(policy, task_symmetries(1)), tmp_path / "source", {"task": "move"})
    return policy, tmp_path
