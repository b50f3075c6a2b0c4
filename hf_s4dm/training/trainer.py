"""Training pieces shared by S4DM, the stock Decision Transformer and BC: one loss, one Trainer, one evaluator.

`DecisionTrainer` is `transformers.Trainer` with
- the seeds' loss: mean squared error of predicted against dataset actions over real (unpadded) steps;
- the S4 parameter group (Δ, A, B, P at lr <= 1e-3, weight decay 0) wherever the model has S4 layers;
- `evaluate()` that, besides the held-out action loss, rolls the model out in its real environment and
  reports `eval_return_mean`, `eval_return_sem`, `eval_normalized_score` (and `eval_success_rate` for Fetch),
  which reach every logger (as `eval/...`) and which `metric_for_best_model` can select on. The rollouts run
  at every `eval_steps` with or without a held-out set; under data parallelism each process plays its share
  of the episodes and the records are gathered;
- `output_dir/rollouts.jsonl` (every evaluation's per-episode records) and, with `JsonLogCallback`,
  `output_dir/log.jsonl`: started afresh by a new run; a resumed run keeps the rows up to its checkpoint;
- `create_model_card()` rendering the project's RL card (hf_s4dm/hub/card.py), so the Trainer's own hub path
  (`--push_to_hub`, `--hub_strategy`, `trainer.push_to_hub()`) uploads it.
"""

from __future__ import annotations

import dataclasses
import inspect
import logging
import math
import os
import shutil
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm
from transformers import Trainer, TrainerCallback
from transformers.trainer_utils import IntervalStrategy

from ..envs.specs import get_spec
from ..evaluation.records import LOG_FILE, ROLLOUTS_FILE, append_log, append_rollouts, restart_records
from ..evaluation.rollout import EpisodeRecord, EvaluationResult, first_non_finite
from ..evaluation.rollout import evaluate as rollout
from ..hub.card import model_tags, write_model_card
from ..models.s4dm.ssm import ssm_parameter_groups
from .run_folder import STAGING_PREFIX, last_complete_checkpoint

logger = logging.getLogger(__name__)

def action_loss(
    action_preds: torch.Tensor, labels: torch.Tensor, attention_mask: torch.Tensor
) -> torch.Tensor:
    """Mean squared error over real steps: action_preds, labels (B, L, act_dim); attention_mask (B, L)."""
    mask = attention_mask.to(action_preds.dtype).unsqueeze(-1)  # (B, L, 1)
    n = mask.sum() * action_preds.shape[-1]
    if n == 0:
        raise ValueError("action_loss: the batch has no real step (attention_mask is all zero)")
    return (((action_preds - labels) ** 2) * mask).sum() / n


class _RolloutRecordsCallback(TrainerCallback):
    """Starts `rollouts.jsonl` afresh on a new run and cuts it back to the checkpoint on resume."""

    def on_train_begin(self, args, state, control, **kwargs):
        if state.is_world_process_zero and not state.is_hyper_param_search:
            restart_records(Path(args.output_dir) / ROLLOUTS_FILE, state.global_step)


class DecisionTrainer(Trainer):
    """`Trainer` for the three offline-RL models.

    `rollout_kwargs` configures the environment evaluation (env_id, n_episodes, target_returns, seed, context,
    max_episode_steps; None disables it); with it, `eval_strategy` needs no `eval_dataset` (rollouts alone are
    an evaluation). `eval_data_collator` collates the held-out segments (its own episodes, the training
    statistics); default: the training collator. `dataset_name` names the offline dataset in the model card.
    """

    def __init__(
        self,
        *args,
        rollout_kwargs: dict[str, Any] | None = None,
        eval_data_collator: Any | None = None,
        dataset_name: str | None = None,
        **kwargs,
    ) -> None:
        given = inspect.signature(Trainer.__init__).bind_partial(None, *args, **kwargs).arguments
        training_args, eval_dataset = given.get("args"), given.get("eval_dataset")
        # Trainer.__init__ refuses eval_strategy without an eval_dataset; here the rollouts are the evaluation.
        rollouts_only = (
            rollout_kwargs is not None
            and eval_dataset is None
            and training_args is not None
            and training_args.eval_strategy != IntervalStrategy.NO
        )
        strategy = training_args.eval_strategy if rollouts_only else None
        if rollouts_only:
            training_args.eval_strategy = IntervalStrategy.NO
        try:
            super().__init__(*args, **kwargs)
        finally:
            if rollouts_only:
                training_args.eval_strategy = strategy
        self.rollout_kwargs = rollout_kwargs
        self.eval_data_collator = eval_data_collator
        self.dataset_name = dataset_name
        self.loss_is_scaled_for_ga = False  # action_loss is a per-batch mean
        # compute_loss ignores num_items_in_batch: do not count (and gather) it every step. S4DM and BC say so
        # themselves (accepts_loss_kwargs = False); transformers' DecisionTransformerModel does not.
        self.model_accepts_loss_kwargs = False
        self.add_callback(_RolloutRecordsCallback())
        if self.model is not None and hasattr(self.model, "add_model_tags"):
            # the hub layer's tags, for model.push_to_hub() and trainer.push_to_hub()
            self.model.add_model_tags(model_tags(self.model.config))
        self.add_callback(FiniteParametersCallback())
        self._checkpoint_root: str | None = None

    def compute_loss(self, model, inputs, return_outputs=False, num_items_in_batch=None):
        labels = inputs.pop("labels")
        outputs = model(**inputs)
        loss = action_loss(outputs.action_preds, labels, inputs["attention_mask"])
        return (loss, outputs) if return_outputs else loss

    def training_step(self, model, inputs, num_items_in_batch=None):
        loss = super().training_step(model, inputs, num_items_in_batch)
        if not torch.isfinite(loss):  # one device sync, as the Trainer's own NaN filter costs
            raise TrainingDiverged(self.args, self.state.global_step + 1, f"the loss is {loss.item()}")
        return loss

    def _get_grad_norm(self, model, grad_norm=None):
        grad_norm = super()._get_grad_norm(model, grad_norm=grad_norm)
        # before the optimizer step: the parameters are still those of the last step that was good
        if grad_norm is not None and not math.isfinite(float(grad_norm)):
            raise TrainingDiverged(
                self.args, self.state.global_step + 1, f"the gradient norm is {float(grad_norm)}"
            )
        return grad_norm

    # ------------------------------------------------------------------ atomic checkpoints
    def _get_output_dir(self, trial) -> str:
        return self._checkpoint_root or super()._get_output_dir(trial)

    def _save_checkpoint(self, model, trial) -> None:
        """`Trainer._save_checkpoint` into `.partial-checkpoint-N/checkpoint-N`, moved to `checkpoint-N` once every
        process has written its part: a crash mid-save leaves no `checkpoint-N` that looks complete and is not
        (run_folder.last_complete_checkpoint resumes from the one before). Old checkpoints are rotated out only
        after the new one is in place."""
        from transformers.trainer_utils import PREFIX_CHECKPOINT_DIR, rotate_checkpoints

        run_dir = super()._get_output_dir(trial)
        name = f"{PREFIX_CHECKPOINT_DIR}-{self.state.global_step}"
        staging = os.path.join(run_dir, STAGING_PREFIX + name)
        final = os.path.join(run_dir, name)
        self._checkpoint_root = staging
        save_total_limit, self.args.save_total_limit = self.args.save_total_limit, None  # rotation: below
        try:
            super()._save_checkpoint(model, trial)
        finally:
            self._checkpoint_root = None
            self.args.save_total_limit = save_total_limit
        self.accelerator.wait_for_everyone()  # every rank's RNG state is in the staging folder
        if self.args.should_save:
            best = self.state.best_global_step
            best_dir = os.path.join(run_dir, f"{PREFIX_CHECKPOINT_DIR}-{best}") if best else None
            if best_dir and (best == self.state.global_step or os.path.isdir(best_dir)):
                # the Trainer saw the staging path; the state saved with the checkpoint must name the final one
                self.state.best_model_checkpoint = best_dir
                self.state.save_to_json(os.path.join(staging, name, "trainer_state.json"))
            if os.path.isdir(final):  # a checkpoint of the same step from an earlier attempt: replaced whole
                old = final + ".replaced"
                os.replace(final, old)
                shutil.rmtree(old)
            os.replace(os.path.join(staging, name), final)
            shutil.rmtree(staging, ignore_errors=True)
            rotate_checkpoints(
                output_dir=run_dir,
                save_total_limit=save_total_limit,
                best_model_checkpoint=self.state.best_model_checkpoint,
                use_mtime=True,
            )
        self.accelerator.wait_for_everyone()

    def prediction_step(self, model, inputs, prediction_loss_only, ignore_keys=None):
        inputs = self._prepare_inputs(inputs)
        with torch.no_grad():
            loss = self.compute_loss(model, dict(inputs))
        return loss.detach(), None, None

    def get_eval_dataloader(self, eval_dataset=None):
        if self.eval_data_collator is None:
            return super().get_eval_dataloader(eval_dataset)
        train_collator, self.data_collator = self.data_collator, self.eval_data_collator
        try:
            return super().get_eval_dataloader(eval_dataset)
        finally:
            self.data_collator = train_collator

    def create_optimizer(self, model=None):
        if self.optimizer is None:
            opt_model = self.model if model is None else model
            groups = ssm_parameter_groups(
                opt_model, lr=self.args.learning_rate, weight_decay=self.args.weight_decay
            )
            optimizer_cls, optimizer_kwargs = self.get_optimizer_cls_and_kwargs(self.args, opt_model)
            self.optimizer = optimizer_cls(groups, **optimizer_kwargs)
        return self.optimizer

    def evaluate(
        self, eval_dataset=None, ignore_keys=None, metric_key_prefix: str = "eval"
    ) -> dict[str, float]:
        """The held-out loss (if there is a held-out set) and the rollouts at every target.

        An evaluation leaves the training's random stream where it found it: building the held-out DataLoader
        draws a base seed from torch's global generator, and dropout after the evaluation would otherwise
        differ with `eval_steps`. So the same seed trains the same weights however often it is evaluated.
        """
        devices = [torch.cuda.current_device()] if torch.cuda.is_available() and torch.cuda.is_initialized() else []
        with torch.random.fork_rng(devices=devices):
            return self._held_out_and_rollouts(eval_dataset, ignore_keys, metric_key_prefix)

    def _held_out_and_rollouts(self, eval_dataset, ignore_keys, metric_key_prefix: str) -> dict[str, float]:
        metrics: dict[str, float] = {}
        held_out = eval_dataset is not None or self.eval_dataset is not None
        if held_out:
            metrics.update(super().evaluate(eval_dataset, ignore_keys, metric_key_prefix))
        if self.rollout_kwargs is None:
            return metrics
        kwargs = dict(self.rollout_kwargs)
        targets = kwargs.pop("target_returns", None) or [None]
        n_episodes, seed = kwargs.pop("n_episodes", 10), kwargs.pop("seed", 0)
        # This process's share of the episodes (all of them on one process): a contiguous block of the seeds.
        rank, world = self.args.process_index, max(self.args.world_size, 1)
        first, stop = rank * n_episodes // world, (rank + 1) * n_episodes // world
        if world > 1:
            logger.info(
                "process %d of %d: rollouts of %d of the %d episodes (seeds %d-%d)",
                rank, world, stop - first, n_episodes, seed + first, seed + stop - 1,
            )  # fmt: skip
        horizon = kwargs.get("max_episode_steps") or get_spec(
            kwargs.get("env_id") or self.model.config.env_id
        ).max_episode_steps
        # One bar per evaluation, on the main process: every target's rollout advances it by its horizon.
        bar = tqdm(
            total=len(targets) * horizon,
            desc=f"rollouts at step {self.state.global_step}",
            unit="step",
            leave=False,
            disable=bool(self.args.disable_tqdm) or not self.is_world_process_zero(),
        )
        rollout_metrics: dict[str, float] = {}
        records = []
        try:
            for i, target in enumerate(targets):
                local = None
                if stop > first:
                    local = rollout(
                        self.model, target_return=target, n_episodes=stop - first, seed=seed + first,
                        progress=bar, **kwargs,
                    )  # fmt: skip
                else:
                    bar.update(horizon)
                result = self._gather_rollouts(local)
                # metric names of the first target are plain (eval_return_mean); further targets get a suffix
                tag = "" if i == 0 else f"_target{i}"
                for k, v in result.aggregates().items():
                    if v is not None:
                        rollout_metrics[f"{metric_key_prefix}_{k}{tag}"] = float(v)
                records.append(result.to_dict())
        finally:
            bar.close()
        self._write_rollouts(records)
        # `Trainer.evaluate` has already logged and called `on_evaluate` for the loss; log the rollouts too
        self.log(rollout_metrics)
        if not held_out:
            # rollouts alone: this is the evaluation the callbacks hear of (and on_evaluate clears the
            # control's should_evaluate, or the epoch's end would evaluate the same step again)
            self.control = self.callback_handler.on_evaluate(self.args, self.state, self.control, rollout_metrics)
        metrics.update(rollout_metrics)
        return metrics

    def _gather_rollouts(self, local: EvaluationResult | None) -> EvaluationResult:
        """One target's evaluation over every process's episodes, in seed order (on one process: `local`)."""
        if self.args.world_size <= 1:
            return local
        from accelerate.utils import gather_object

        parts = [p for p in gather_object([None if local is None else local.to_dict()]) if p is not None]
        first = parts[0]
        return EvaluationResult(
            env_id=first["env_id"],
            model_type=first["model_type"],
            target_return=first["target_return"],
            context=first["context"],
            episodes=sorted(
                (EpisodeRecord(**e) for p in parts for e in p["episodes"]), key=lambda e: e.seed
            ),
            wall_time_s=max(p["wall_time_s"] for p in parts),
            max_episode_steps=first["max_episode_steps"],
        )

    def _write_rollouts(self, records: list[dict]) -> None:
        """Every evaluation's per-episode records, one JSON line per target, for the report command."""
        if not self.is_world_process_zero():
            return
        head = {"step": self.state.global_step, "epoch": self.state.epoch}
        trial = getattr(getattr(self, "_trial", None), "number", None)  # a hyperparameter-search trial
        if trial is not None:
            head["trial"] = trial
        append_rollouts(self.args.output_dir, head, records)

    def create_model_card(
        self,
        language: str | None = None,
        license: str | None = None,
        tags: str | list[str] | None = None,
        model_name: str | None = None,
        finetuned_from: str | None = None,
        tasks: str | list[str] | None = None,
        dataset_tags: str | list[str] | None = None,
        dataset: str | list[str] | None = None,
        dataset_args: str | list[str] | None = None,
    ) -> None:
        """Write the project's RL model card (`hf_s4dm.hub.render_model_card`) to `output_dir/README.md`, in
        place of the Trainer's generic one; `Trainer.push_to_hub` calls this before uploading output_dir.

        Reads the saved model (config.json) in output_dir, its rollouts.jsonl / log.jsonl, and this Trainer's
        state and arguments (when it has trained; else the folder's trainer_state.json and training_args.*). `dataset` defaults to the `dataset_name` given to the Trainer; `tags` are added
        to the card's own; `language`, `finetuned_from`, `tasks`, `dataset_tags` and `dataset_args` (text-model
        fields) are not used.
        """
        if not self.is_world_process_zero():
            return
        if isinstance(dataset, (list, tuple)):
            dataset = dataset[0] if dataset else None
        write_model_card(
            self.args.output_dir,
            dataset_id=dataset or self.dataset_name,
            model_name=model_name,
            repo_id=getattr(self, "hub_model_id", None) or self.args.hub_model_id,
            license=license,
            tags=[tags] if isinstance(tags, str) else tags,
            # a Trainer that trained describes its own run; one built only to push a saved folder defers to
            # the folder's trainer_state.json and training_args.*
            trainer_state=dataclasses.asdict(self.state) if self.state.global_step else None,
            training_args=self.args.to_dict() if self.state.global_step else None,
        )


class TrainingDiverged(RuntimeError):
    """A loss, gradient norm or parameter went NaN or inf: training stopped at that step, nothing of it saved."""

    def __init__(self, args, step: int, what: str) -> None:
        last = last_complete_checkpoint(args.output_dir) if args.output_dir else None
        super().__init__(
            f"training diverged at step {step}: {what}. Training stopped before anything of step {step} was saved; "
            f"the last good checkpoint is {last or 'none (none was saved yet)'}. Lower --learning_rate "
            f"(now {args.learning_rate:g}), clip gradients with --max_grad_norm > 0 (now {args.max_grad_norm:g}), "
            "or look for outliers in the data"
        )
        self.step = step


class FiniteParametersCallback(TrainerCallback):
    """Stops training at the end of a step whose update left a parameter NaN or inf, before that step can be
    logged, evaluated or saved (the Trainer runs every callback's `on_step_end` first, and this one comes after
    the flow callback that decides whether the step is logged, evaluated or saved). Other steps are left to the
    loss check of the next step: a NaN parameter makes a NaN loss."""

    def on_step_end(self, args, state, control, model=None, **kwargs):
        last = state.max_steps > 0 and state.global_step >= state.max_steps
        acts = control.should_log or control.should_evaluate or control.should_save or control.should_training_stop
        if model is None or not (acts or last):
            return
        bad = first_non_finite(model)
        if bad is not None:
            name, count, numel = bad
            what = f"the optimizer step left {count} of {numel} values of parameter {name} NaN or inf"
            raise TrainingDiverged(args, state.global_step, what)


class JsonLogCallback(TrainerCallback):
    """Appends every log (losses, learning rate, eval metrics) as one JSON line to `output_dir/log.jsonl`;
    a new run starts the file afresh, a resumed run keeps the rows up to its checkpoint (`records.restart_records`)."""

    def on_train_begin(self, args, state, control, **kwargs):
        if state.is_world_process_zero and not state.is_hyper_param_search:
            restart_records(Path(args.output_dir) / LOG_FILE, state.global_step)

    def on_log(self, args, state, control, logs=None, **kwargs):
        if not state.is_world_process_zero or not logs:
            return
        append_log(args.output_dir, {"step": state.global_step, "epoch": state.epoch}, logs)
