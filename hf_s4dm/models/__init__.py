"""The three policies: S4DM (`s4dm/`: config, model, the S4 layer in `s4dm/ssm/`), behaviour cloning (`bc/`),
and the facts of transformers' stock Decision Transformer that this package relies on (`dt.py`).

`normalization.py`: how the models' inputs are scaled (saved in their configs). `remote_code.py` makes S4DM
and BC checkpoints loadable with `trust_remote_code=True`.
"""

from .bc import BehaviorCloningConfig, BehaviorCloningModel, BehaviorCloningOutput
from .normalization import Normalization
from .s4dm import S4DecisionCache, S4DecisionConfig, S4DecisionModel, S4DecisionOutput

__all__ = [
    "BehaviorCloningConfig",
    "BehaviorCloningModel",
    "BehaviorCloningOutput",
    "Normalization",
    "S4DecisionCache",
    "S4DecisionConfig",
    "S4DecisionModel",
    "S4DecisionOutput",
]
