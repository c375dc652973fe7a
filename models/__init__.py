"""The controller, its training through the simulator, the paper's tasks and their evaluation."""

from models.controller import ControllerConfig, RecurrentConvController
from models.pretrained import load_policy, load_pretrained, save_policy

__all__ = ["ControllerConfig", "RecurrentConvController", "load_policy", "load_pretrained", "save_policy"]
