"""hf_s4dm: S4DM, the stock Decision Transformer and BC for offline RL with transformers.

Importing the package registers "s4_decision" with `AutoConfig` and `AutoModel`.
"""

from transformers import AutoConfig, AutoModel

from .configuration_s4dm import S4DecisionConfig
from .modeling_s4dm import S4DecisionCache, S4DecisionModel, S4DecisionOutput

AutoConfig.register(S4DecisionConfig.model_type, S4DecisionConfig, exist_ok=True)
AutoModel.register(S4DecisionConfig, S4DecisionModel, exist_ok=True)

__version__ = "0.1.0"
__all__ = ["S4DecisionCache", "S4DecisionConfig", "S4DecisionModel", "S4DecisionOutput"]
