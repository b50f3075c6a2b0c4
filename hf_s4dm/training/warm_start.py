"""Warm start: a model from a saved checkpoint's config and weights, grown to a longer horizon where needed (a
length curriculum: train at T, go on at 10 T), for `hf-s4dm train --init_from`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import torch
from transformers import AutoConfig, AutoModel, PretrainedConfig

from ..models.dt import DROPOUT_FIELDS, n_positions

# `hf-s4dm train --model_type` against the `model_type` a checkpoint's config.json records.
CONFIG_MODEL_TYPES = {"s4dm": "s4_decision", "dt": "decision_transformer", "bc": "behavior_cloning"}


def check_time_scale(time_scale: float, model_type: str, init_from: str | Path | None) -> None:
    """`--init_time_scale`: a positive number, and other than 1 only for S4DM warm-started with --init_from."""
    if not (isinstance(time_scale, (int, float)) and math.isfinite(time_scale) and time_scale > 0):
        raise ValueError(f"--init_time_scale must be a positive number, got {time_scale!r}")
    if time_scale != 1.0 and model_type != "s4dm":
        raise ValueError("--init_time_scale rescales S4 step sizes; it is for --model_type s4dm only")
    if time_scale != 1.0 and init_from is None:
        raise ValueError("--init_time_scale rescales a checkpoint's step sizes; it needs --init_from")


def load_warm_start_config(path: str | Path, model_type: str) -> PretrainedConfig:
    """The config of the checkpoint in `path` (a folder written by `save_pretrained`), checked to be a
    `model_type` ("s4dm" | "dt" | "bc") model with weights in model.safetensors.

    Raises FileNotFoundError naming what is missing and ValueError on a corrupt config or another model type,
    before any data is read.
    """
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"--init_from {path}: no such folder; pass the output_dir of a finished run")
    for name in ("config.json", "model.safetensors"):
        if not (path / name).is_file():
            raise FileNotFoundError(
                f"--init_from {path}: no {name}; pass a folder written by save_pretrained (a finished run's "
                "output_dir or one of its checkpoint-* folders)"
            )
    try:
        config = AutoConfig.from_pretrained(path)
    except (OSError, ValueError, KeyError) as exc:
        raise ValueError(f"--init_from {path}: config.json could not be read ({exc})") from exc
    want = CONFIG_MODEL_TYPES[model_type]
    if config.model_type != want:
        have = {v: k for k, v in CONFIG_MODEL_TYPES.items()}.get(config.model_type, config.model_type)
        raise ValueError(
            f"--init_from {path}: the checkpoint is a {have} model but --model_type is {model_type}; "
            f"pass --model_type {have}"
        )
    return config


def warm_start_model(
    path: str | Path,
    model_type: str,
    *,
    max_ep_len: int,
    max_length: int,
    dropout: float | None = None,
    architecture: dict[str, Any] | None = None,
    time_scale: float = 1.0,
):
    """A `model_type` model with the architecture and weights of the checkpoint in `path`, sized for data with
    episodes up to `max_ep_len` steps and contexts up to `max_length` steps.

    The architecture (widths, depths, state size, layout) is the checkpoint's; `architecture` holds the values
    the command line asked for explicitly, and any that differ from the checkpoint's raise ValueError. `dropout`
    (when given) replaces the checkpoint's. Where the new data needs a longer timestep or position embedding,
    the embedding grows: the checkpoint's rows are copied and each new row is their mean (as transformers'
    `resize_token_embeddings` initialises new tokens), so a model trained at horizon T starts at 10 T from what
    it learned. Every other weight must match in name and shape, or ValueError names those that do not.

    `time_scale` (S4DM only) divides every S4 layer's step size Δ by that factor: each kernel then spans
    `time_scale` times as many steps, as S4 adapts to a signal sampled that much more finely. Going from T to
    10 T, `time_scale=10` keeps a memory that reached across T steps reaching across 10 T (on
    DelayedCredit, the T = 1000 model's cue is decodable from its T = 10000 answer-step states only so).
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    check_time_scale(time_scale, model_type, init_from=path)
    config = load_warm_start_config(path, model_type)
    for name, value in (architecture or {}).items():
        have = getattr(config, name, None)
        if have is not None and have != value:
            raise ValueError(
                f"--{name} {value} but the checkpoint in {path} has {name}={have}; --init_from takes the "
                f"architecture from the checkpoint: drop --{name} or pass --{name} {have}"
            )
    if getattr(config, "max_ep_len", None) is not None:
        config.max_ep_len = max(config.max_ep_len, max_ep_len)
    if model_type == "s4dm":
        config.max_length = max(config.max_length, max_length)
    elif model_type == "dt":
        config.n_positions = max(config.n_positions, n_positions(max_length))
    if time_scale != 1.0:  # the record of Δ's initial range follows the rescaled Δ
        config.dt_min, config.dt_max = config.dt_min / time_scale, config.dt_max / time_scale
    if dropout is not None:
        names = DROPOUT_FIELDS if model_type == "dt" else ("dropout",)
        for name in names:
            setattr(config, name, dropout)
    try:
        weights = load_file(path / "model.safetensors")
    except (SafetensorError, OSError) as exc:
        raise ValueError(f"--init_from {path}: model.safetensors could not be read ({exc})") from exc
    model = AutoModel.from_config(config)
    own = model.state_dict()
    embeddings = {f"{n}.weight" for n, m in model.named_modules() if isinstance(m, torch.nn.Embedding)}
    missing = sorted(set(own) - set(weights))
    unexpected = sorted(set(weights) - set(own))
    if missing or unexpected:
        raise ValueError(
            f"--init_from {path}: the checkpoint's weights do not fit a {type(model).__name__} built from its "
            f"config (missing: {missing[:5]}, unexpected: {unexpected[:5]}); the checkpoint is corrupt or "
            "from another version"
        )
    bad = []
    for name, w in weights.items():
        target = own[name]
        if w.shape == target.shape:
            continue
        grows = (
            name in embeddings and w.dim() == 2 and w.shape[1] == target.shape[1] and w.shape[0] < target.shape[0]
        )
        if not grows:
            bad.append(f"{name} {tuple(w.shape)} vs {tuple(target.shape)}")
            continue
        grown = w.mean(dim=0, keepdim=True).expand(target.shape[0], -1).clone()
        grown[: w.shape[0]] = w
        weights[name] = grown
    if bad:
        raise ValueError(f"--init_from {path}: weights whose shape does not fit: {', '.join(bad)}")
    for name, w in weights.items():
        if not torch.isfinite(w).all():
            raise ValueError(f"--init_from {path}: weight {name} holds NaN or inf; the checkpoint is corrupt")
    if time_scale != 1.0:
        for name in weights:
            if name.endswith(".log_dt"):
                weights[name] = weights[name] - math.log(time_scale)
    model.load_state_dict(weights, strict=True)
    return model
