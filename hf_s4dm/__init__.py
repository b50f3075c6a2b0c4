"""hf_s4dm: S4DM, the stock Decision Transformer and BC for offline RL with transformers.

Importing the package registers "s4_decision" (S4DM) and "behavior_cloning" (BC) with `AutoConfig` and
`AutoModel`, next to transformers' own "decision_transformer", and the package's long-horizon environments
(GraphShortestPath-v0, DelayedCredit-T{100,1000,10000}-v0) with gymnasium.

`DecisionPolicy.from_pretrained(path_or_id)` turns a trained checkpoint of any of the three into a policy:
`reset()`, then `act(observation, reward)` -> action, with the checkpoint's `Normalization`.
"""

from transformers import AutoConfig, AutoModel

from .envs.make import register_long_horizon_envs
from .evaluation.policy import DecisionPolicy
from .models import (
    BehaviorCloningConfig,
    BehaviorCloningModel,
    BehaviorCloningOutput,
    Normalization,
    S4DecisionCache,
    S4DecisionConfig,
    S4DecisionModel,
    S4DecisionOutput,
)

for _config, _model in ((S4DecisionConfig, S4DecisionModel), (BehaviorCloningConfig, BehaviorCloningModel)):
    AutoConfig.register(_config.model_type, _config, exist_ok=True)
    AutoModel.register(_config, _model, exist_ok=True)

register_long_horizon_envs()

__version__ = "0.1.0"
__all__ = [
    "BehaviorCloningConfig",
    "DecisionPolicy",
    "Normalization",
    "BehaviorCloningModel",
    "BehaviorCloningOutput",
    "S4DecisionCache",
    "S4DecisionConfig",
    "S4DecisionModel",
    "S4DecisionOutput",
]
