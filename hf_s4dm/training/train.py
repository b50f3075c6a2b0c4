"""Train S4DM, the stock Decision Transformer or BC on an offline-RL dataset with the Hugging Face Trainer.

    hf-s4dm train                                   # embedded default: S4DM on a small Hopper set
    hf-s4dm train --model_type dt --dataset hf_s4dm/fetchpush/random-v0
    accelerate launch -m hf_s4dm.training.train --max_steps 200
    accelerate launch --multi_gpu --num_processes 2 examples/train.py --max_steps 200   # 2 CPU processes
    hf-s4dm train --dataset LONGER --init_from RUN --init_time_scale 10   # length curriculum
    hf-s4dm train --help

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
from dataclasses import fields, replace
from pathlib import Path

import datasets
import torch
import transformers
from transformers import TrainingArguments, set_seed

from ..data import DecisionTrajectoryCollator, episodes_fingerprint, get_metadata, load_episodes, summarize
from ..envs.specs import get_spec
from ..evaluation.start_targets import StartTargets
from ..hub.push import check_push_access
from ..models.normalization import Normalization
from . import hp_search
from .arguments import (
    ARCHITECTURE_FIELDS,
    DEFAULT_ENV,
    DataArguments,
    ModelArguments,
    OfflineRLTrainingArguments,
    build_model,
    check_arguments,
    check_env_matches,
    parse_args,
    parse_target_returns,
)
from .run_folder import (
    OutputDirLock,
    check_identity,
    checkpoint_problem,
    last_complete_checkpoint,
    remove_checkpoints,
    remove_partial_checkpoints,
    run_identity,
    write_identity,
)
from .trainer import DecisionTrainer, JsonLogCallback
from .warm_start import load_warm_start_config, warm_start_model

logger = logging.getLogger("hf_s4dm.train")


def ensure_default_dataset(n_episodes: int) -> str:
    """The embedded default: the reference "hopper-medium" set at `n_episodes` episodes; returns its Minari id.

    Built on first use from the real simulator with the shipped SAC medium actor (sampled actions, as D4RL;
    see hf_s4dm/data/reference.py), then reused: the id carries the size, seed and a hash of the policy
    weights, so a retrained policy never reuses a stale cached dataset.
    """
    from minari.storage import get_dataset_path

    from ..data.reference import build_reference_dataset, reference_dataset_id

    dataset_id = reference_dataset_id("hopper-medium", size=n_episodes)
    if not (get_dataset_path(dataset_id) / "data" / "metadata.json").is_file():
        logger.info("collecting %s: %d %s episodes (first use only)", dataset_id, n_episodes, DEFAULT_ENV)
    return build_reference_dataset("hopper-medium", size=n_episodes).spec.dataset_id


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
    if search_args.hp_trials < 0:
        raise ValueError(f"--hp_trials must be >= 0 (0: every grid point left), got {search_args.hp_trials}")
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
        hindsight=data_args.hindsight,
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
        norm = Normalization.from_config(init_config, return_scale=data_args.return_scale)
        normalisation = {"state_mean": norm.state_mean, "state_std": norm.state_std}
        collator_kwargs["return_scale"] = norm.return_scale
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

    # Fetch: the training episodes' returns by start goal distance, for a target per episode (StartTargets)
    start_targets = None
    if spec.family == "fetch" and "achieved_goal" in train_episodes.column_names and len(train_episodes) > 1:
        start_targets = StartTargets.from_episodes(
            train_episodes, neighbours=min(50, len(train_episodes)), source=str(dataset_id)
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
            if overrides:
                n = sum(p.numel() for p in m.parameters())
                logger.info("search trial model: %s, %s parameters", overrides, f"{n:,}")
        collator.write_to_config(m.config)
        m.config.target_returns = targets
        if start_targets is not None:
            start_targets.to_config(m.config)  # target "start": each episode's own target (Fetch)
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
        {"model_init": lambda trial: new_model(hp_search.model_overrides(trial, space))} if space else {"model": model}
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
        return run_search(trainer, space, training_args.output_dir, search_args.hp_storage, search_args.hp_trials)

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


def run_search(
    trainer: DecisionTrainer, space: dict, output_dir: str, storage: str | None, max_trials: int = 0
) -> dict:
    """`Trainer.hyperparameter_search` over the grid `space` (the points not finished yet, at most `max_trials` of
    them when > 0), then the table."""
    kwargs = hp_search.study_kwargs(space, output_dir, storage)
    if trainer.is_world_process_zero():  # it holds the output folder's lock: a RUNNING trial here was killed
        for params, why in hp_search.requeue_unfinished(space, kwargs):
            logger.warning("grid search: the point %s was %s before its last evaluation; it runs again first", params, why)
    left = max_trials if max_trials > 0 else None
    todo = hp_search.remaining_trials(space, kwargs)
    logger.info("grid search: %d of %d points to go (study %s)", todo, hp_search.grid_size(space), kwargs["storage"])
    # The grid sampler stops the study after any trial once every grid point has been started, so queued points
    # left over at the end run one per call: call again while a call completes points.
    while todo and left != 0:
        now = todo if left is None else min(todo, left)
        trainer.hyperparameter_search(
            hp_space=hp_search.hp_space_fn(space),
            compute_objective=hp_search.objective,
            n_trials=now,
            direction="maximize",
            backend="optuna",
            **kwargs,
        )
        before, todo = todo, hp_search.remaining_trials(space, kwargs)
        if todo >= before:  # nothing completed: what is left failed with an error (see the log), or is not runnable
            break
        if left is not None:
            left = max(left - (before - todo), 0)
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
        "hindsight": data_args.hindsight,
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


def run(argv: list[str] | None = None) -> dict:
    """`main`, then the (gloo) process group torn down before the interpreter exits: left to exit-time
    destructors, a rank's communication threads can still be joinable and abort it ("terminate called without
    an active exception") after a successful run. What `hf-s4dm train`, `python -m hf_s4dm.training.train` and
    examples/train.py run."""
    try:
        return main(argv)
    finally:
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            torch.distributed.destroy_process_group()


if __name__ == "__main__":
    run()
