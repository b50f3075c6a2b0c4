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
- `create_model_card()` rendering the project's RL card (hf_s4dm/hub.py), so the Trainer's own hub path
  (`--push_to_hub`, `--hub_strategy`, `trainer.push_to_hub()`) uploads it.

`warm_start_model` builds a model from a saved checkpoint's config and weights, grown to a longer horizon
where needed (a length curriculum: train at T, go on at 10 T), for `examples/train.py --init_from`.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import logging
import math
import os
import shutil
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm
from transformers import AutoConfig, AutoModel, PretrainedConfig, Trainer, TrainerCallback
from transformers.trainer_utils import IntervalStrategy

from .envs.specs import get_spec
from .evaluation import EpisodeRecord, EvaluationResult
from .evaluation import evaluate as rollout
from .ssm import ssm_parameter_groups

logger = logging.getLogger(__name__)

ROLLOUTS_FILE = "rollouts.jsonl"
LOG_FILE = "log.jsonl"


def action_loss(
    action_preds: torch.Tensor, labels: torch.Tensor, attention_mask: torch.Tensor
) -> torch.Tensor:
    """Mean squared error over real steps: action_preds, labels (B, L, act_dim); attention_mask (B, L)."""
    mask = attention_mask.to(action_preds.dtype).unsqueeze(-1)  # (B, L, 1)
    n = mask.sum() * action_preds.shape[-1]
    if n == 0:
        raise ValueError("action_loss: the batch has no real step (attention_mask is all zero)")
    return (((action_preds - labels) ** 2) * mask).sum() / n


def restart_records(path: str | Path, resumed_step: int) -> None:
    """Bring a run's JSON-lines record file (log.jsonl, rollouts.jsonl: one object with a "step" per line) to
    the start of training: removed for a new run (`resumed_step` 0), so a rerun in the same output_dir reports
    only itself; for a run resumed from the checkpoint at `resumed_step`, cut to the rows up to that step (the
    Trainer logs and evaluates a step before it saves it; later rows belong to steps the resumed run repeats).
    The callbacks leave the files alone during a hyperparameter search: its trials share them, each row
    tagged with its trial, and a resumed search keeps the finished trials' rows.
    """
    path = Path(path)
    if not path.is_file():
        return
    if resumed_step <= 0:
        path.unlink()
        return
    kept = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            step = json.loads(line).get("step")
        except (json.JSONDecodeError, AttributeError):
            continue  # a line cut short by a crash: no step to keep it for
        if isinstance(step, int) and step <= resumed_step:
            kept.append(line + "\n")
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(kept), encoding="utf-8")
    os.replace(tmp, path)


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
            from .hub import model_tags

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

        from .run_folder import STAGING_PREFIX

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
        os.makedirs(self.args.output_dir, exist_ok=True)
        with open(os.path.join(self.args.output_dir, ROLLOUTS_FILE), "a", encoding="utf-8") as f:
            trial = getattr(getattr(self, "_trial", None), "number", None)  # a hyperparameter-search trial
            for rec in records:
                head = {"step": self.state.global_step, "epoch": self.state.epoch}
                if trial is not None:
                    head["trial"] = trial
                f.write(json.dumps({**head, **rec}) + "\n")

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
        from .hub import write_model_card  # the hub layer renders the card; training only hands it the run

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
        from .run_folder import last_complete_checkpoint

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
        from .evaluation import first_non_finite

        bad = first_non_finite(model)
        if bad is not None:
            name, count, numel = bad
            what = f"the optimizer step left {count} of {numel} values of parameter {name} NaN or inf"
            raise TrainingDiverged(args, state.global_step, what)


class JsonLogCallback(TrainerCallback):
    """Appends every log (losses, learning rate, eval metrics) as one JSON line to `output_dir/log.jsonl`;
    a new run starts the file afresh, a resumed run keeps the rows up to its checkpoint (`restart_records`)."""

    def on_train_begin(self, args, state, control, **kwargs):
        if state.is_world_process_zero and not state.is_hyper_param_search:
            restart_records(Path(args.output_dir) / LOG_FILE, state.global_step)

    def on_log(self, args, state, control, logs=None, **kwargs):
        if not state.is_world_process_zero or not logs:
            return
        os.makedirs(args.output_dir, exist_ok=True)
        with open(os.path.join(args.output_dir, LOG_FILE), "a", encoding="utf-8") as f:
            f.write(json.dumps({"step": state.global_step, "epoch": state.epoch, **logs}) + "\n")


# `examples/train.py --model_type` against the `model_type` a checkpoint's config.json records.
CONFIG_MODEL_TYPES = {"s4dm": "s4_decision", "dt": "decision_transformer", "bc": "behavior_cloning"}


def load_warm_start_config(path: str | Path, model_type: str) -> PretrainedConfig:
    """The config of the checkpoint in `path` (a folder written by `save_pretrained`), checked to be a
    `model_type` ("s4dm" | "dt" | "bc") model with weights in model.safetensors.

    Raises FileNotFoundError naming what is missing and ValueError on a corrupt config or another model type,
    before any data is read.
    """
    import hf_s4dm  # noqa: F401  (registers S4DM and BC with the Auto classes)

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
    if not (isinstance(time_scale, (int, float)) and math.isfinite(time_scale) and time_scale > 0):
        raise ValueError(f"--init_time_scale must be a positive number, got {time_scale!r}")
    if time_scale != 1.0 and model_type != "s4dm":
        raise ValueError("--init_time_scale rescales S4 step sizes; it is for --model_type s4dm only")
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
        config.n_positions = max(config.n_positions, 3 * max_length)
    if time_scale != 1.0:  # the record of Δ's initial range follows the rescaled Δ
        config.dt_min, config.dt_max = config.dt_min / time_scale, config.dt_max / time_scale
    if dropout is not None:
        names = ("resid_pdrop", "embd_pdrop", "attn_pdrop") if model_type == "dt" else ("dropout",)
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
