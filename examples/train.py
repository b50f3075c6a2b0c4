"""Train S4DM, the stock Decision Transformer or BC on an offline-RL dataset with the Hugging Face Trainer.

    accelerate launch examples/train.py                          # embedded default: S4DM on a small Hopper set
    accelerate launch examples/train.py --model_type dt --dataset hf_s4dm/fetchpush/random-v0
    accelerate launch --multi_gpu --num_processes 2 examples/train.py --max_steps 200   # 2 CPU processes
    accelerate launch examples/train.py --dataset LONGER --init_from RUN --init_time_scale 10   # length curriculum
    python examples/train.py --help

With no `--dataset`, a small Hopper-v5 dataset is collected on first use from the real simulator (with the
shipped medium behaviour policy) into the Minari datasets folder, then reused. `--dataset` takes a local
Minari id or folder, a `save_to_disk` episode dataset, a D4RL-layout parquet/arrow file, or a hub id
(`--dataset edbeeching/decision_transformer_gym_replay --dataset_config hopper-medium-v2`).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import sys
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

import datasets
import torch
import transformers
from transformers import (
    DecisionTransformerConfig,
    DecisionTransformerModel,
    HfArgumentParser,
    TrainingArguments,
    set_seed,
)

import hf_s4dm  # noqa: F401  (registers the Auto classes)
from hf_s4dm import BehaviorCloningConfig, BehaviorCloningModel, S4DecisionConfig, S4DecisionModel, hp_search
from hf_s4dm.data import (
    DecisionTrajectoryCollator,
    episodes_fingerprint,
    get_metadata,
    load_episodes,
    summarize,
)
from hf_s4dm.envs.specs import get_spec
from hf_s4dm.hub import check_push_access
from hf_s4dm.run_folder import (
    OutputDirLock,
    check_identity,
    checkpoint_problem,
    last_complete_checkpoint,
    remove_checkpoints,
    remove_partial_checkpoints,
    run_identity,
    write_identity,
)
from hf_s4dm.training import DecisionTrainer, JsonLogCallback, load_warm_start_config, warm_start_model

logger = logging.getLogger("hf_s4dm.train")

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
    "context_steps",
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
    """Seed 000's Table 3 grid through `Trainer.hyperparameter_search` (hf_s4dm/hp_search.py)."""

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


def parse_args(argv: list[str] | None = None):
    parser = HfArgumentParser(
        (ModelArguments, DataArguments, EvalArguments, OfflineRLTrainingArguments, SearchArguments)
    )
    if argv is None and len(sys.argv) == 2 and sys.argv[1].endswith(".json"):
        return parser.parse_json_file(json_file=os.path.abspath(sys.argv[1]))
    return parser.parse_args_into_dataclasses(args=argv)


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
    if not (math.isfinite(model_args.init_time_scale) and model_args.init_time_scale > 0):
        raise ValueError(f"--init_time_scale must be a positive number, got {model_args.init_time_scale}")
    if model_args.init_time_scale != 1.0 and model_args.model_type != "s4dm":
        raise ValueError("--init_time_scale rescales S4 step sizes; it is for --model_type s4dm only")
    if model_args.init_time_scale != 1.0 and model_args.init_from is None:
        raise ValueError("--init_time_scale rescales a checkpoint's step sizes; it needs --init_from")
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
    from hf_s4dm.data.collator import PADDING_SIDES, SAMPLINGS

    if data_args.reward_type not in (None, "dense", "sparse"):
        raise ValueError(f"--reward_type must be dense or sparse, got {data_args.reward_type!r}")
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


def ensure_default_dataset(n_episodes: int) -> str:
    """The embedded default: the reference "hopper-medium" set at `n_episodes` episodes; returns its Minari id.

    Built on first use from the real simulator with the shipped SAC medium actor (sampled actions, as D4RL;
    see hf_s4dm/data/reference.py), then reused: the id carries the size, seed and a hash of the policy
    weights, so a retrained policy never reuses a stale cached dataset.
    """
    from minari.storage import get_dataset_path

    from hf_s4dm.data.reference import build_reference_dataset, reference_dataset_id

    dataset_id = reference_dataset_id("hopper-medium", size=n_episodes)
    if not (get_dataset_path(dataset_id) / "data" / "metadata.json").is_file():
        logger.info("collecting %s: %d %s episodes (first use only)", dataset_id, n_episodes, DEFAULT_ENV)
    return build_reference_dataset("hopper-medium", size=n_episodes).spec.dataset_id


def s4dm_config(model_args: ModelArguments, **sizes) -> S4DecisionConfig:
    """The S4DM config the flags ask for (`sizes`: state_dim, act_dim, max_ep_len, max_length)."""
    kwargs = dict(
        sizes,
        token_layout=model_args.token_layout,
        prenorm=model_args.prenorm,
        embed_layer_norm=model_args.embed_layer_norm,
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
        p = 0.1 if model_args.dropout is None else model_args.dropout
        config = DecisionTransformerConfig(
            **common,
            hidden_size=hidden_size,
            n_layer=n_layer,
            n_head=model_args.n_head,
            n_positions=max(1024, 3 * max_length),
            resid_pdrop=p,
            embd_pdrop=p,
            attn_pdrop=p,
        )
        return DecisionTransformerModel(config)
    config = BehaviorCloningConfig(
        **common,
        hidden_size=hidden_size,
        n_layer=n_layer,
        context_steps=model_args.context_steps,
        dropout=0.1 if model_args.dropout is None else model_args.dropout,
    )
    return BehaviorCloningModel(config)


class TracingCollator:
    """Wraps the collator to append each rank's (episode, start) rows to a file: an audit of what each
    process trained on (used to check that data-parallel ranks see different segments)."""

    def __init__(self, collator: DecisionTrajectoryCollator, path: str, rank: int) -> None:
        self.collator, self.path, self.rank = collator, path, rank

    def __call__(self, rows):
        with open(self.path, "a", encoding="utf-8") as f:
            for r in rows:
                f.write(
                    json.dumps({"rank": self.rank, "episode": int(r["episode"]), "start": int(r["start"])})
                    + "\n"
                )
        return self.collator(rows)


def setup_logging(training_args: TrainingArguments) -> None:
    """As transformers' example scripts: INFO on the main process, WARNING on the others, unless --log_level /
    --log_level_replica say otherwise; for this script, hf_s4dm, transformers and datasets alike."""
    logging.basicConfig(
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%m/%d/%Y %H:%M:%S",
        handlers=[logging.StreamHandler(sys.stdout)],
    )
    if training_args.should_log:
        transformers.utils.logging.set_verbosity_info()  # log_level's default, "passive", keeps this
    log_level = training_args.get_process_log_level()
    logging.getLogger("hf_s4dm").setLevel(log_level)
    datasets.utils.logging.set_verbosity(log_level)
    transformers.utils.logging.set_verbosity(log_level)
    transformers.utils.logging.enable_default_handler()
    transformers.utils.logging.enable_explicit_format()


def main(argv: list[str] | None = None) -> dict:
    model_args, data_args, eval_args, training_args, search_args = parse_args(argv)
    space = hp_search.parse_space(search_args.hp_space) if search_args.hp_search else None
    setup_logging(training_args)
    check_arguments(model_args, data_args, eval_args)
    if training_args.push_to_hub:
        # offline mode, the repo id and the token, before any data is read: a push that cannot work fails now,
        # not after training
        training_args.hub_model_id = check_push_access(
            training_args.hub_model_id, training_args.output_dir, token=training_args.hub_token
        )
    # One run per output folder for the life of the run: a second one stops here, naming the first. Rank 0
    # holds the lock for all ranks of a data-parallel run.
    lock = OutputDirLock(training_args.output_dir) if training_args.process_index == 0 else None
    with lock or contextlib.nullcontext():
        return train(model_args, data_args, eval_args, training_args, search_args, space)


def train(model_args, data_args, eval_args, training_args, search_args, space) -> dict:
    """The run itself, in its locked output folder: data, model, Trainer, training, final evaluation."""
    init_config = (
        load_warm_start_config(model_args.init_from, model_args.model_type) if model_args.init_from else None
    )
    set_seed(training_args.seed)

    # ---------------------------------------------------------------- data
    dataset_id = data_args.dataset
    if dataset_id is None:
        with training_args.main_process_first(desc="default dataset"):  # rank 0 collects, the others wait
            dataset_id = ensure_default_dataset(data_args.default_dataset_episodes)
    episodes = load_episodes(
        dataset_id,
        data_args.dataset_config,
        reward_type=data_args.reward_type,
        progress=training_args.process_index == 0,
    )
    summary = summarize(episodes)
    logger.info(
        "dataset %s: %d episodes, %d steps, return max / mean / min %.1f / %.1f / %.1f",
        dataset_id, summary.n_episodes, summary.n_steps, summary.return_max, summary.return_mean, summary.return_min,
    )  # fmt: skip
    recorded_env = get_metadata(episodes).get("env_id")
    check_env_matches(data_args, recorded_env, dataset_id)
    env_id = data_args.env_id or recorded_env
    if env_id is None:
        raise ValueError(f"{dataset_id}: the dataset names no environment; pass --env_id (e.g. Hopper-v5)")
    spec = get_spec(env_id)
    state_dim = len(episodes[0]["observations"][0])
    act_dim = len(episodes[0]["actions"][0])
    if (state_dim, act_dim) != (spec.state_dim, spec.act_dim):
        raise ValueError(
            f"{dataset_id}: episodes have state_dim={state_dim}, act_dim={act_dim} but {spec.env_id} has "
            f"state_dim={spec.state_dim}, act_dim={spec.act_dim}; pass the matching --env_id"
        )
    if init_config is not None and (init_config.state_dim, init_config.act_dim) != (state_dim, act_dim):
        raise ValueError(
            f"--init_from {model_args.init_from}: the checkpoint has state_dim={init_config.state_dim}, "
            f"act_dim={init_config.act_dim} but {dataset_id} has state_dim={state_dim}, act_dim={act_dim}; "
            "warm-start from a checkpoint trained on the same environment family"
        )

    n_val = int(round(len(episodes) * data_args.validation_episodes)) if len(episodes) > 1 else 0
    n_val = min(
        max(n_val, 1 if data_args.validation_episodes > 0 and len(episodes) > 1 else 0), len(episodes) - 1
    )
    split = (
        episodes.train_test_split(test_size=n_val, seed=training_args.seed, shuffle=True) if n_val else None
    )
    train_episodes = split["train"] if split else episodes
    K = data_args.context_length or None
    longest = max(len(r) for r in train_episodes["rewards"])
    max_ep_len = max(spec.max_episode_steps, longest)
    collator_kwargs = dict(
        padding_side=data_args.padding_side,
        gamma=data_args.gamma,
        max_ep_len=max_ep_len,
        sampling=data_args.sampling,
        seed=training_args.data_seed or training_args.seed,
        return_scale=data_args.return_scale or spec.return_scale,
        env_id=spec.env_id,
    )
    normalisation = {}
    if init_config is not None:
        # the checkpoint's state normalisation and return scale: its weights were learned on those inputs
        if getattr(init_config, "state_mean", None) is not None and getattr(init_config, "state_std", None):
            normalisation = {"state_mean": init_config.state_mean, "state_std": init_config.state_std}
        collator_kwargs["return_scale"] = (
            data_args.return_scale or getattr(init_config, "return_scale", None) or spec.return_scale
        )
    collator = DecisionTrajectoryCollator(train_episodes, context_length=K, **collator_kwargs, **normalisation)
    world = max(training_args.world_size, 1)
    global_batch = (
        training_args.per_device_train_batch_size * training_args.gradient_accumulation_steps * world
    )
    n_samples = (
        training_args.max_steps * global_batch
        if training_args.max_steps > 0
        else collator.lengths.sum() // (K or 1)
    )
    train_dataset = collator.segments(int(n_samples))
    eval_dataset = None
    if split is not None:
        # held-out episodes, normalised with the training statistics
        val = DecisionTrajectoryCollator(
            split["test"],
            context_length=K,
            state_mean=collator.state_mean,
            state_std=collator.state_std,
            **collator_kwargs,
        )
        eval_dataset = val.segments(max(training_args.per_device_eval_batch_size * 4, 64), seed=1)
    else:
        val = None
    if eval_dataset is None and training_args.eval_strategy != "no" and eval_args.eval_episodes > 0:
        logger.info("no held-out episodes: each evaluation (every eval_steps) reports rollouts only")

    # ---------------------------------------------------------------- model
    max_length = K or longest
    targets = (
        parse_target_returns(eval_args.eval_target_returns)
        if eval_args.eval_target_returns
        else list(spec.target_returns)
    )

    def new_model(overrides: dict | None = None):
        """A fresh model (or the warm start) with the run's statistics and targets; `overrides` = a search trial's
        model fields."""
        if model_args.init_from:
            defaults = {f.name: f.default for f in fields(ModelArguments)}
            asked = {n: getattr(model_args, n) for n in ARCHITECTURE_FIELDS if getattr(model_args, n) != defaults[n]}
            m = warm_start_model(
                model_args.init_from,
                model_args.model_type,
                max_ep_len=max_ep_len,
                max_length=max_length,
                dropout=model_args.dropout,
                architecture=asked,
                time_scale=model_args.init_time_scale,
            )
            logger.info("initialised from %s (architecture, weights, state normalisation)", model_args.init_from)
        else:
            m = build_model(replace(model_args, **(overrides or {})), state_dim, act_dim, max_ep_len, max_length)
        collator.write_to_config(m.config)
        m.config.target_returns = targets
        return m

    model = new_model()
    n_params = sum(p.numel() for p in model.parameters())
    logger.info(
        "%s: %s parameters, context %s steps", type(model).__name__, f"{n_params:,}", K or "whole episode"
    )

    eval_context: str | int = eval_args.eval_context
    if eval_context.isdigit():
        eval_context = int(eval_context)
    rollout_kwargs = None
    if eval_args.eval_episodes > 0:
        rollout_kwargs = dict(
            env_id=spec.env_id,
            n_episodes=eval_args.eval_episodes,
            target_returns=targets,
            seed=eval_args.eval_seed,
            context=eval_context,
            max_episode_steps=eval_args.eval_max_episode_steps,
        )
    data_collator = collator
    if data_args.trace_segments:
        data_collator = TracingCollator(collator, data_args.trace_segments, training_args.process_index)
    if eval_dataset is None and rollout_kwargs is None:
        training_args.eval_strategy = "no"  # nothing to evaluate: no held-out set, no rollouts
    # With --push_to_hub the Trainer's own hub path runs (--hub_strategy, --hub_private_repo, --hub_revision):
    # DecisionTrainer.create_model_card renders the project's RL card for it.
    # A search builds a fresh model per trial (its model fields from the trial); a plain run trains `model`.
    model_or_init = (
        {"model_init": lambda trial: new_model(hp_search.model_overrides(trial))} if space else {"model": model}
    )
    trainer = DecisionTrainer(
        **model_or_init,
        args=training_args,
        train_dataset=train_dataset,
        eval_dataset=eval_dataset,
        data_collator=data_collator,
        callbacks=[JsonLogCallback()],
        rollout_kwargs=rollout_kwargs,
        eval_data_collator=val,
        dataset_name=dataset_id,
    )

    if space:
        return run_search(trainer, space, training_args.output_dir, search_args.hp_storage)

    # ---------------------------------------------------------------- train
    identity = run_identity(dataset_identity(dataset_id, data_args, episodes), model.config)
    checkpoint = resume_point(training_args, identity)
    result = trainer.train(resume_from_checkpoint=checkpoint)
    metrics = dict(result.metrics)
    last_eval = [h for h in trainer.state.log_history if "eval_return_mean" in h]
    if rollout_kwargs is not None and (
        not last_eval or last_eval[-1].get("step") != trainer.state.global_step
    ):
        metrics.update(trainer.evaluate())
    elif last_eval:  # the last periodic evaluation ran at the final step: report it instead of repeating it
        metrics.update({k: v for k, v in last_eval[-1].items() if k.startswith("eval_")})
    trainer.log_metrics("final", metrics)
    trainer.save_metrics("final", metrics)
    trainer.save_state()
    if trainer.is_world_process_zero():
        with open(os.path.join(training_args.output_dir, "training_args.json"), "w", encoding="utf-8") as f:
            json.dump(training_args.to_dict(), f, indent=2, default=str)
    # config.json (with normalisation, scale, env id, targets) + model.safetensors, and the RL model card
    if training_args.push_to_hub:
        trainer.push_to_hub(commit_message="End of training")  # saves, renders the card, uploads output_dir
    else:
        trainer.save_model()
        trainer.create_model_card()
    if trainer.is_world_process_zero():
        logger.info("model card: %s", os.path.join(training_args.output_dir, "README.md"))
        if training_args.push_to_hub:
            logger.info("pushed to https://huggingface.co/%s", trainer.hub_model_id)
        final = {
            "checkpoint": os.path.abspath(training_args.output_dir),
            "model_type": model_args.model_type,
            "env_id": spec.env_id,
            "return_mean": metrics.get("eval_return_mean"),
            "return_sem": metrics.get("eval_return_sem"),
            "normalized_score": metrics.get("eval_normalized_score"),
            "success_rate": metrics.get("eval_success_rate"),
            "data_return_mean": summary.return_mean,
            "data_return_max": summary.return_max,
        }
        print(
            f"\nCheckpoint: {final['checkpoint']}  (AutoModel.from_pretrained loads it)\n"
            f"{spec.env_id}, target {targets[0]:g}: return {_fmt(final['return_mean'])} ± {_fmt(final['return_sem'])}"
            f" (s.e.), D4RL-normalised score {_fmt(final['normalized_score'])}\n"
            f"the data it learned from ({summary.n_episodes} episodes): mean return {_fmt(summary.return_mean)}, "
            f"max {_fmt(summary.return_max)}"
        )
        return final
    return {}


def run_search(trainer: DecisionTrainer, space: dict, output_dir: str, storage: str | None) -> dict:
    """`Trainer.hyperparameter_search` over the grid `space` (the points not finished yet), then the table."""
    kwargs = hp_search.study_kwargs(space, output_dir, storage)
    todo = hp_search.remaining_trials(space, kwargs)
    logger.info("grid search: %d of %d points to go (study %s)", todo, hp_search.grid_size(space), kwargs["storage"])
    if todo:
        trainer.hyperparameter_search(
            hp_space=hp_search.hp_space_fn(space),
            compute_objective=hp_search.objective,
            n_trials=todo,
            direction="maximize",
            backend="optuna",
            **kwargs,
        )
    if not trainer.is_world_process_zero():
        return {}
    table = hp_search.write_table(kwargs["storage"], Path(output_dir) / "hp_search.md")
    print(table.read_text(encoding="utf-8"))
    return {"hp_search": str(table), "storage": kwargs["storage"]}


def dataset_identity(dataset_id: str, data_args: DataArguments, episodes) -> dict:
    """The dataset part of the run's identity (run.json): id, config, reward relabelling, content fingerprint."""
    return {
        "id": dataset_id,
        "config": data_args.dataset_config,
        "reward_type": data_args.reward_type,
        "fingerprint": episodes_fingerprint(episodes),
        "episodes": len(episodes),
    }


def resume_point(training_args: OfflineRLTrainingArguments, identity: dict) -> str | None:
    """The checkpoint this run continues from (None: from scratch), after checking that the output folder (and
    an explicit --resume_from_checkpoint) holds a run of the same dataset and architecture; records the run's
    identity in output_dir/run.json. Raises ValueError before any training otherwise."""
    output_dir, main_process = training_args.output_dir, training_args.process_index == 0
    checkpoint = training_args.resume_from_checkpoint
    if training_args.overwrite_output_dir:
        if main_process:
            remove_checkpoints(output_dir)  # a later resume must never pick up the replaced run's checkpoints
    else:
        check_identity(output_dir, identity)
    if main_process:
        remove_partial_checkpoints(output_dir)
    if checkpoint is not None:
        problem = checkpoint_problem(checkpoint) if os.path.isdir(checkpoint) else "no such folder"
        if problem:
            raise ValueError(f"--resume_from_checkpoint {checkpoint}: {problem}; pass a complete checkpoint-N folder")
        check_identity(checkpoint, identity)
    elif not training_args.overwrite_output_dir:
        checkpoint = last_complete_checkpoint(output_dir)
        if checkpoint:
            logger.info("resuming from %s (pass --overwrite_output_dir to start over)", checkpoint)
    if main_process:
        write_identity(output_dir, identity)
    return checkpoint


def _fmt(x) -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.1f}"


if __name__ == "__main__":
    try:
        main()
    finally:
        # Tear the (gloo) process group down before the interpreter exits: left to exit-time destructors, a
        # rank's communication threads can still be joinable and abort it ("terminate called without an
        # active exception") after a successful run.
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()
