"""The hub layer: the model card of a checkpoint folder (`card.py`) and pushing the folder (`push.py`)."""

from .card import evaluation_rows, load_training_arguments, model_tags, render_model_card, write_model_card
from .push import PUSH_IGNORE_PATTERNS, check_push_access, push_checkpoint

__all__ = [
    "PUSH_IGNORE_PATTERNS",
    "check_push_access",
    "evaluation_rows",
    "load_training_arguments",
    "model_tags",
    "push_checkpoint",
    "render_model_card",
    "write_model_card",
]
