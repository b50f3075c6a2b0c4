"""Training pieces shared by S4DM, the stock Decision Transformer and BC: one loss, one Trainer, one evaluator.

`DecisionTrainer` is `transformers.Trainer` with
- the seeds' loss: mean squared error of predicted against dataset actions over real (unpadded) steps;
- the S4 parameter group (Δ, A, B, P at lr <= 1e-3, weight decay 0) wherever the model has S4 layers;
- `evaluate()` that, besides the held-out action loss, rolls the model out in its real environment and
  reports `eval_return_mean`, `eval_return_sem`, `eval_normalized_score` (and `eval_success_rate` for Fetch),
  which reach every logger (as `eval/...`) and which `metric_for_best_model` can select on.
"""

from __future__ import annotations

import json
import os
from typing import Any

import torch
from transformers import Trainer, TrainerCallback

from .evaluation import evaluate as rollout
from .ssm import ssm_parameter_groups


def action_loss(
    action_preds: torch.Tensor, labels: torch.Tensor, attention_mask: torch.Tensor
) -> torch.Tensor:
    """Mean squared error over real steps: action_preds, labels (B, L, act_dim); attention_mask (B, L)."""
    mask = attention_mask.to(action_preds.dtype).unsqueeze(-1)  # (B, L, 1)
    n = mask.sum() * action_preds.shape[-1]
    if n == 0:
        raise ValueError("action_loss: the batch has no real step (attention_mask is all zero)")
    return (((action_preds - labels) ** 2) * mask).sum() / n


class DecisionTrainer(Trainer):
    """`Trainer` for the three offline-RL models.

    `rollout_kwargs` configures the environment evaluation (env_id, n_episodes, target_returns, seed, context,
    max_episode_steps; None disables it). `eval_data_collator` collates the held-out segments (its own
    episodes, the training statistics); default: the training collator.
    """

    def __init__(
        self,
        *args,
        rollout_kwargs: dict[str, Any] | None = None,
        eval_data_collator: Any | None = None,
        **kwargs,
    ) -> None:
        super().__init__(*args, **kwargs)
        self.rollout_kwargs = rollout_kwargs
        self.eval_data_collator = eval_data_collator
        self.loss_is_scaled_for_ga = False  # action_loss is a per-batch mean

    def compute_loss(self, model, inputs, return_outputs=False, num_items_in_batch=None):
        labels = inputs.pop("labels")
        outputs = model(**inputs)
        loss = action_loss(outputs.action_preds, labels, inputs["attention_mask"])
        return (loss, outputs) if return_outputs else loss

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
        metrics: dict[str, float] = {}
        if eval_dataset is not None or self.eval_dataset is not None:
            metrics.update(super().evaluate(eval_dataset, ignore_keys, metric_key_prefix))
        if self.rollout_kwargs is None:
            return metrics
        kwargs = dict(self.rollout_kwargs)
        targets = kwargs.pop("target_returns", None) or [None]
        rollout_metrics: dict[str, float] = {}
        records = []
        for i, target in enumerate(targets):
            # metric names of the first target are plain (eval_return_mean); further targets get a suffix
            tag = "" if i == 0 else f"_target{i}"
            result = rollout(self.model, target_return=target, progress=False, **kwargs)
            for k, v in result.aggregates().items():
                if v is not None:
                    rollout_metrics[f"{metric_key_prefix}_{k}{tag}"] = float(v)
            records.append(result.to_dict())
        self._write_rollouts(records)
        # `Trainer.evaluate` has already logged and called `on_evaluate` for the loss; log the rollouts too
        self.log(rollout_metrics)
        metrics.update(rollout_metrics)
        return metrics

    def _write_rollouts(self, records: list[dict]) -> None:
        """Every evaluation's per-episode records, one JSON line per target, for the report command."""
        if not self.is_world_process_zero():
            return
        os.makedirs(self.args.output_dir, exist_ok=True)
        with open(os.path.join(self.args.output_dir, "rollouts.jsonl"), "a", encoding="utf-8") as f:
            for rec in records:
                f.write(json.dumps({"step": self.state.global_step, "epoch": self.state.epoch, **rec}) + "\n")


class JsonLogCallback(TrainerCallback):
    """Appends every log (losses, learning rate, eval metrics) as one JSON line to `output_dir/log.jsonl`."""

    def on_log(self, args, state, control, logs=None, **kwargs):
        if not state.is_world_process_zero or not logs:
            return
        os.makedirs(args.output_dir, exist_ok=True)
        with open(os.path.join(args.output_dir, "log.jsonl"), "a", encoding="utf-8") as f:
            f.write(json.dumps({"step": state.global_step, "epoch": state.epoch, **logs}) + "\n")
