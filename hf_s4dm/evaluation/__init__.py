"""Evaluation: a checkpoint as a policy (`policy.py`), rollouts in the real simulators (`rollout.py`), the run's record files (`records.py`), saved
checkpoints and the evaluate protocol (`checkpoints.py`), the report and its plots (`report.py`, `plots.py`),
per-start return targets for goal tasks (`start_targets.py`),
and the `hf-s4dm evaluate | report | demo` commands (`cli.py`, `demo.py`).
"""

from .checkpoints import evaluate_checkpoints, find_checkpoints, load_checkpoint, resolve_targets
from .policy import DecisionPolicy, auto_context, model_kind
from .rollout import (
    SUCCESS_HORIZONS,
    EpisodeRecord,
    EvaluationFaulted,
    EvaluationResult,
    FaultTolerantEnv,
    check_finite_parameters,
    evaluate,
    first_non_finite,
)
from .start_targets import StartTargets

__all__ = [
    "SUCCESS_HORIZONS",
    "DecisionPolicy",
    "StartTargets",
    "EpisodeRecord",
    "EvaluationFaulted",
    "EvaluationResult",
    "FaultTolerantEnv",
    "auto_context",
    "check_finite_parameters",
    "evaluate",
    "evaluate_checkpoints",
    "find_checkpoints",
    "first_non_finite",
    "load_checkpoint",
    "model_kind",
    "resolve_targets",
]
