"""Behaviour cloning: an MLP from the last `context_steps` states to the action, the baseline."""

from .configuration_bc import BehaviorCloningConfig
from .modeling_bc import BehaviorCloningModel, BehaviorCloningOutput

__all__ = ["BehaviorCloningConfig", "BehaviorCloningModel", "BehaviorCloningOutput"]
