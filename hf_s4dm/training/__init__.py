"""Training: the Trainer the three models share (`trainer.py`), warm starts from a checkpoint (`warm_start.py`),
the run folder's lock, identity and checkpoints (`run_folder.py`), the grid search (`hp_search.py`), and the
`hf-s4dm train` entry point (`train.py`, its command line in `arguments.py`).
"""

from .trainer import DecisionTrainer, FiniteParametersCallback, JsonLogCallback, TrainingDiverged, action_loss
from .warm_start import CONFIG_MODEL_TYPES, load_warm_start_config, warm_start_model

__all__ = [
    "CONFIG_MODEL_TYPES",
    "DecisionTrainer",
    "FiniteParametersCallback",
    "JsonLogCallback",
    "TrainingDiverged",
    "action_loss",
    "load_warm_start_config",
    "warm_start_model",
]
