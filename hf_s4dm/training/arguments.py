"""The `hf-s4dm train` command line: its argument classes, every check on them, and the models they ask for.

Everything that can be wrong with a command line is found here, before any data is read or model built.
`build_model` is the one place that turns the model arguments into a config.
"""

from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass, field

import torch
from transformers import DecisionTransformerModel, HfArgumentParser, TrainingArguments

from ..envs.specs import get_spec
from ..models import BehaviorCloningConfig, BehaviorCloningModel, S4DecisionConfig, S4DecisionModel
from ..models.dt import dt_config
from .warm_start import check_time_scale

MODEL_TYPES = ("s4dm", "dt", "bc")
DEFAULT_ENV = "Hopper-v5"


@dataclass
class ModelArguments:
    """Which model, and its size. Fields left at None take the model's own default (seed 000 / DT reference)."""

    model_type: str = field(
        default="s4dm", metadata={"help": "s4dm | dt (transformers.DecisionTransformerModel) | bc"}
    )
    # None = the model's own default: S4DecisionConfig's (or --seed_preset's) for S4DM, the DT reference's
    # (hidden 128, 3 layers) for DT and BC. A value given here overrides the preset.
    hidden_size: int | None = field(default=None, metadata={"help": "embedding width (default 128)"})
    n_layer: int | None = field(
        default=None, metadata={"help": "S4 blocks / GPT-2 blocks / MLP hidden layers (default 3; preset 16)"}
    )
    d_state: int | None = field(
        default=None, metadata={"help": "S4DM: SSM state size N (default 64; seed 000 grid 128, 256; preset 256)"}
    )
    mode: str | None = field(
        default=None, metadata={"help": "S4DM: dplr (S4, HiPPO-LegS; the default) | diag (S4D)"}
    )
    init: str | None = field(default=None, metadata={"help": "S4DM: A init; legs, or lin | inv for diag"})
    token_layout: str = field(default="interleaved", metadata={"help": "S4DM: interleaved (R, s, a) | fused"})
    dt_min: float | None = field(
        default=None, metadata={"help": "S4DM: smallest initial step size Δ (default 1e-3; ~1/horizon for long ones)"}
    )
    prenorm: bool = field(default=True, metadata={"help": "S4DM: layer norm before (true) or after each block"})
    embed_layer_norm: bool = field(
        default=True, metadata={"help": "S4DM: layer norm on the token embeddings (DT's embed_ln)"}
    )
    n_head: int = field(default=1, metadata={"help": "DT: attention heads (DT reference: 1)"})
    context_steps: int = field(default=1, metadata={"help": "BC: number of past states the MLP sees"})
    dropout: float | None = field(
        default=None, metadata={"help": "default: 0.2 for S4DM (seed 000), 0.1 else"}
    )
    action_tanh: bool = field(
        default=True,
        metadata={
            "help": "tanh on the action head (DT reference); false: a linear head, its actions clipped to "
            "[-1, 1] when acting (no vanishing gradient at saturated ±1 targets)"
        },
    )
    seed_preset: bool = field(
        default=False, metadata={"help": "S4DM: seed 000's best grid point (N=256, 16 layers)"}
    )
    init_from: str | None = field(
        default=None,
        metadata={
            "help": "start from this checkpoint's architecture, weights and state normalisation (a finished "
            "run's output_dir), e.g. one trained on shorter episodes; embeddings grow to the new horizon"
        },
    )
    init_time_scale: float = field(
        default=1.0,
        metadata={
            "help": "S4DM with --init_from: divide the checkpoint's S4 step sizes Δ by this factor so its "
            "memory spans that many times more steps (e.g. 10 going from T to 10 T)"
        },
    )


# The main job's S4DM is S4 proper (dplr, HiPPO-LegS), the seed's: on 200 hopper-medium episodes, 2000 steps
# at lr 1e-3, seed 42, acting over its 20-step training window, it returned 1888 (S4D diag: 1214; data mean
# 1198); results/quality/context.md. At seed 0 the order was the other way at lr 1e-4 / 3e-4 (results/quality):
# the choice is open until the lr suite's seeds settle it. --mode diag gives S4D.
DEFAULT_S4DM_MODE = "dplr"

# ModelArguments fields that are config attributes of the same name: with --init_from they come from the
# checkpoint, and a command-line value that differs from it is an error. The initialisation settings (--init,
# --dt_min) do not count: the checkpoint's weights replace what they would initialise.
ARCHITECTURE_FIELDS = (
    "hidden_size", "n_layer", "d_state", "mode", "token_layout", "prenorm", "embed_layer_norm", "n_head",
    "context_steps", "action_tanh",
)  # fmt: skip


@dataclass
class DataArguments:
    dataset: str | None = field(
        default=None,
        metadata={"help": "dataset path or id (default: a small Hopper-v5 set collected on first use)"},
    )
    dataset_config: str | None = field(default=None, metadata={"help": "hub config, e.g. hopper-medium-v2"})
    env_id: str | None = field(
        default=None, metadata={"help": "environment (default: from the dataset metadata)"}
    )
    allow_env_mismatch: bool = field(
        default=False,
        metadata={"help": "accept an --env_id other than the environment the dataset was recorded in"},
    )
    reward_type: str | None = field(default=None, metadata={"help": "Fetch: relabel rewards dense | sparse"})
    hindsight: str | None = field(
        default=None,
        metadata={"help": "Fetch: add a copy of each episode relabelled to the goal it reached (final; HER's)"},
    )
    context_length: int = field(
        default=20, metadata={"help": "K steps per segment; 0 = whole episodes (S4DM)"}
    )
    padding_side: str = field(default="left", metadata={"help": "left (DT reference) | right"})
    sampling: str = field(default="length", metadata={"help": "episodes drawn ∝ length | uniform"})
    return_scale: float | None = field(
        default=None, metadata={"help": "returns-to-go divisor (default: env spec)"}
    )
    gamma: float = field(default=1.0, metadata={"help": "discount of the returns-to-go (1 = undiscounted)"})
    validation_episodes: float = field(
        default=0.05, metadata={"help": "fraction of episodes held out for eval loss"}
    )
    default_dataset_episodes: int = field(
        default=200, metadata={"help": "size of the embedded default dataset (hopper-medium episodes)"}
    )
    trace_segments: str | None = field(
        default=None, metadata={"help": "append each rank's (episode, start) here"}
    )


@dataclass
class EvalArguments:
    eval_episodes: int = field(
        default=10, metadata={"help": "episodes per target and evaluation (seed 000: 10)"}
    )
    eval_target_returns: str | None = field(
        default=None, metadata={"help": "comma-separated; default: high,low"}
    )
    eval_context: str = field(default="auto", metadata={"help": "auto | recurrent | K (window of K steps)"})
    eval_max_episode_steps: int | None = field(default=None, metadata={"help": "default: the env's horizon"})
    eval_seed: int = field(default=10_000, metadata={"help": "episode i of an evaluation uses eval_seed + i"})


@dataclass
class OfflineRLTrainingArguments(TrainingArguments):
    """`TrainingArguments` with the Decision Transformer reference defaults (DESIGN.md, "Training")."""

    output_dir: str | None = field(default="runs/s4dm-hopper")
    per_device_train_batch_size: int = field(default=64)
    per_device_eval_batch_size: int = field(default=64)
    # 3e-3: the best last-iteration return of S4DM and of BC in the lr search on hopper-medium (1e-4 .. 1e-2,
    # 2000 steps; results/quality/README.md, suite "lr"); DT's reference 1e-4 leaves every model below its data.
    learning_rate: float = field(default=3e-3)
    weight_decay: float = field(default=1e-4)
    max_grad_norm: float = field(default=0.25)
    warmup_steps: float = field(default=0.1)  # a fraction of max_steps; DT reference: 10k of 100k steps
    lr_scheduler_type: str = field(default="linear")
    max_steps: int = field(default=2000)
    logging_steps: float = field(default=50)
    eval_strategy: str = field(default="steps")
    eval_steps: float = field(default=1000)
    save_strategy: str = field(default="steps")
    save_steps: float = field(default=1000)
    save_total_limit: int | None = field(default=2)
    remove_unused_columns: bool = field(default=False)  # the collator reads {"episode", "start"} rows
    overwrite_output_dir: bool = field(
        default=False,
        metadata={"help": "start over instead of resuming from the last checkpoint in output_dir"},
    )
    dataloader_num_workers: int = field(default=0)
    # The Trainer's filter logs the running average in place of a NaN or inf loss (a diverged run then read
    # "loss 0.0"); DecisionTrainer stops at a non-finite loss instead, and nothing may hide one.
    logging_nan_inf_filter: bool = field(default=False)
    # Without an accelerator, CPU data parallel (gloo, `accelerate launch --multi_gpu --num_processes 2`) only
    # forms a process group when the Trainer is told it runs on the CPU.
    use_cpu: bool = field(default=not (torch.cuda.is_available() or torch.backends.mps.is_available()))


@dataclass
class SearchArguments:
    """Seed 000's Table 3 grid through `Trainer.hyperparameter_search` (hp_search.py)."""

    hp_search: bool = field(
        default=False,
        metadata={"help": "grid search with optuna over --hp_space; objective: the last evaluation's score"},
    )
    hp_space: str | None = field(
        default=None,
        metadata={"help": 'JSON {"name": [values]}; default: seed 000\'s lr x d_state x n_layer grid'},
    )
    hp_storage: str | None = field(
        default=None, metadata={"help": "optuna storage URL (default: sqlite in output_dir; reruns resume)"}
    )
    hp_trials: int = field(
        default=0,
        metadata={"help": "run at most this many grid points now (0: all that are left); a rerun resumes the rest"},
    )


def parse_args(argv: list[str] | None = None):
    parser = HfArgumentParser(
        (ModelArguments, DataArguments, EvalArguments, OfflineRLTrainingArguments, SearchArguments)
    )
    args = sys.argv[1:] if argv is None else list(argv)
    if len(args) == 1 and args[0].endswith(".json"):  # every argument in one JSON file
        return parser.parse_json_file(json_file=os.path.abspath(args[0]))
    return parser.parse_args_into_dataclasses(args=args)


def check_arguments(model_args: ModelArguments, data_args: DataArguments, eval_args: EvalArguments) -> None:
    """Everything that can be wrong with the command line, before any data is read or model built."""
    if model_args.model_type not in MODEL_TYPES:
        raise ValueError(
            f"--model_type {model_args.model_type!r} is unknown; choose one of {', '.join(MODEL_TYPES)}"
        )
    if data_args.context_length < 0:
        raise ValueError(
            f"--context_length must be >= 0 (0 = whole episodes), got {data_args.context_length}"
        )
    if data_args.context_length == 0 and model_args.model_type != "s4dm":
        raise ValueError(
            "--context_length 0 (whole episodes) is for S4DM; DT and BC train on K-step segments"
        )
    if not 0.0 <= data_args.validation_episodes < 1.0:
        raise ValueError(
            f"--validation_episodes is a fraction in [0, 1), got {data_args.validation_episodes}"
        )
    if data_args.env_id is not None:
        get_spec(data_args.env_id)  # unknown env -> ValueError listing the known ones
    if eval_args.eval_context not in ("auto", "recurrent") and not eval_args.eval_context.isdigit():
        raise ValueError(
            f"--eval_context must be auto, recurrent or an integer K, got {eval_args.eval_context!r}"
        )
    check_time_scale(model_args.init_time_scale, model_args.model_type, model_args.init_from)
    if model_args.init_from is not None and model_args.seed_preset:
        raise ValueError("--init_from takes the architecture from the checkpoint; drop --seed_preset")
    if eval_args.eval_context == "recurrent" and model_args.model_type == "dt":
        raise ValueError(
            "--eval_context recurrent: the Decision Transformer has no recurrent mode; use K (e.g. 20)"
        )
    check_model_flags(model_args)
    check_data_flags(data_args)
    check_eval_flags(eval_args)


# Flags that only one model type reads, and the value that means "not given" (see ModelArguments).
MODEL_ONLY_FLAGS = {
    "s4dm": {"d_state": None, "mode": None, "init": None, "dt_min": None, "token_layout": "interleaved",
             "prenorm": True, "embed_layer_norm": True, "seed_preset": False},
    "dt": {"n_head": 1},
    "bc": {"context_steps": 1},
}  # fmt: skip


def check_model_flags(model_args: ModelArguments) -> None:
    """Sizes in range, and no flag of another model type (it would be silently ignored)."""
    model_type = model_args.model_type
    foreign = [
        f"--{name} ({owner} only)"
        for owner, flags in MODEL_ONLY_FLAGS.items()
        if owner != model_type
        for name, unset in flags.items()
        if getattr(model_args, name) != unset
    ]
    if foreign:
        raise ValueError(
            f"--model_type {model_type} does not use {', '.join(foreign)}; drop them, or pick the model they "
            "belong to"
        )
    for name in ("hidden_size", "n_layer"):
        value = getattr(model_args, name)
        if value is not None and value < 1:
            raise ValueError(f"--{name} must be a positive integer, got {value}")
    if model_args.dropout is not None and not 0.0 <= model_args.dropout < 1.0:
        raise ValueError(f"--dropout must be in [0, 1), got {model_args.dropout}")
    if model_type == "s4dm":
        try:  # the config validates its own fields (mode, init, d_state, dt_min, token_layout): once, there
            s4dm_config(model_args, state_dim=1, act_dim=1)
        except ValueError as exc:
            raise ValueError(str(exc).replace("S4DecisionConfig.", "--", 1)) from None
    elif model_type == "dt":
        hidden = model_args.hidden_size or 128
        if model_args.n_head < 1 or hidden % model_args.n_head:
            raise ValueError(
                f"--n_head {model_args.n_head}: must be a positive divisor of --hidden_size ({hidden})"
            )
    elif model_args.context_steps < 1:
        raise ValueError(f"--context_steps must be a positive integer, got {model_args.context_steps}")


def check_data_flags(data_args: DataArguments) -> None:
    from ..data.collator import PADDING_SIDES, SAMPLINGS

    if data_args.reward_type not in (None, "dense", "sparse"):
        raise ValueError(f"--reward_type must be dense or sparse, got {data_args.reward_type!r}")
    if data_args.hindsight not in (None, "final"):
        raise ValueError(f"--hindsight must be final (HER's final-goal relabelling), got {data_args.hindsight!r}")
    if data_args.padding_side not in PADDING_SIDES:
        raise ValueError(f"--padding_side must be one of {', '.join(PADDING_SIDES)}, got {data_args.padding_side!r}")
    if data_args.sampling not in SAMPLINGS:
        raise ValueError(f"--sampling must be one of {', '.join(SAMPLINGS)}, got {data_args.sampling!r}")
    if not 0.0 < data_args.gamma <= 1.0:
        raise ValueError(f"--gamma must be in (0, 1], got {data_args.gamma}")
    if data_args.return_scale is not None and not (
        math.isfinite(data_args.return_scale) and data_args.return_scale > 0
    ):
        raise ValueError(f"--return_scale must be a positive number, got {data_args.return_scale}")
    if data_args.dataset is None and data_args.default_dataset_episodes < 1:
        raise ValueError(
            f"--default_dataset_episodes must be a positive integer, got {data_args.default_dataset_episodes}"
        )


def parse_target_returns(text: str) -> list[float]:
    """--eval_target_returns "3600,1800" -> [3600.0, 1800.0]; ValueError naming the entry that is not a number."""
    targets = []
    for part in text.split(","):
        try:
            value = float(part)
        except ValueError:
            raise ValueError(
                f"--eval_target_returns {text!r}: {part.strip()!r} is not a number; give comma-separated returns, "
                "e.g. 3600,1800"
            ) from None
        if not math.isfinite(value):
            raise ValueError(f"--eval_target_returns {text!r}: {part.strip()!r} is not a finite return")
        targets.append(value)
    return targets


def check_eval_flags(eval_args: EvalArguments) -> None:
    """The evaluation flags, now: otherwise they would first fail at step eval_steps, before its checkpoint."""
    if eval_args.eval_episodes < 0:
        raise ValueError(f"--eval_episodes must be >= 0 (0 = no rollouts), got {eval_args.eval_episodes}")
    if eval_args.eval_context.isdigit() and int(eval_args.eval_context) < 1:
        raise ValueError(f"--eval_context K must be a positive number of steps, got {eval_args.eval_context}")
    if eval_args.eval_max_episode_steps is not None and eval_args.eval_max_episode_steps < 1:
        raise ValueError(
            f"--eval_max_episode_steps must be a positive integer (default: the env's horizon), got "
            f"{eval_args.eval_max_episode_steps}"
        )
    if eval_args.eval_seed < 0:
        raise ValueError(f"--eval_seed must be >= 0 (episode i is reset with eval_seed + i), got {eval_args.eval_seed}")
    if eval_args.eval_target_returns is not None:
        parse_target_returns(eval_args.eval_target_returns)


def check_env_matches(data_args: DataArguments, recorded: str | None, dataset_id: str) -> None:
    """--env_id must name the environment the dataset was recorded in, unless --allow_env_mismatch."""
    if data_args.env_id is None or recorded is None or data_args.allow_env_mismatch:
        return

    def canonical(env_id: str) -> str:
        try:
            return get_spec(env_id).env_id
        except ValueError:
            return env_id

    if canonical(data_args.env_id) != canonical(recorded):
        raise ValueError(
            f"--env_id {data_args.env_id} but {dataset_id} was recorded in {recorded}: the policy would learn from "
            f"one environment and be evaluated in another. Drop --env_id (the dataset's is used), or pass "
            "--allow_env_mismatch if that is what you want"
        )


def s4dm_config(model_args: ModelArguments, **sizes) -> S4DecisionConfig:
    """The S4DM config the flags ask for (`sizes`: state_dim, act_dim, max_ep_len, max_length)."""
    kwargs = dict(
        sizes,
        token_layout=model_args.token_layout,
        prenorm=model_args.prenorm,
        embed_layer_norm=model_args.embed_layer_norm,
        action_tanh=model_args.action_tanh,
    )
    for name in ("hidden_size", "n_layer", "d_state", "mode", "init", "dropout", "dt_min"):
        if getattr(model_args, name) is not None:  # else the config's (or the preset's) default
            kwargs[name] = getattr(model_args, name)
    if not model_args.seed_preset:
        kwargs.setdefault("mode", DEFAULT_S4DM_MODE)
    return S4DecisionConfig.seed_preset(**kwargs) if model_args.seed_preset else S4DecisionConfig(**kwargs)


def build_model(model_args: ModelArguments, state_dim: int, act_dim: int, max_ep_len: int, max_length: int):
    """A fresh model of `model_type` sized for the data."""
    common = {"state_dim": state_dim, "act_dim": act_dim, "max_ep_len": max_ep_len}
    if model_args.model_type == "s4dm":
        return S4DecisionModel(s4dm_config(model_args, max_length=max_length, **common))
    hidden_size = model_args.hidden_size or 128  # DT reference width and depth, BC at the same size
    n_layer = model_args.n_layer or 3
    if model_args.model_type == "dt":
        dropout = 0.1 if model_args.dropout is None else model_args.dropout
        config = dt_config(
            **common, max_length=max_length, hidden_size=hidden_size, n_layer=n_layer, n_head=model_args.n_head,
            dropout=dropout, action_tanh=model_args.action_tanh,
        )  # fmt: skip
        return DecisionTransformerModel(config)
    config = BehaviorCloningConfig(
        **common,
        hidden_size=hidden_size,
        n_layer=n_layer,
        context_steps=model_args.context_steps,
        dropout=0.1 if model_args.dropout is None else model_args.dropout,
        action_tanh=model_args.action_tanh,
    )
    return BehaviorCloningModel(config)


