"""S4DM: the Decision Transformer with its GPT-2 stack replaced by S4 layers (`ssm/`)."""

from .configuration_s4dm import S4DecisionConfig
from .modeling_s4dm import S4DecisionCache, S4DecisionModel, S4DecisionOutput

__all__ = ["S4DecisionCache", "S4DecisionConfig", "S4DecisionModel", "S4DecisionOutput"]
