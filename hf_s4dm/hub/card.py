"""Model cards for trained checkpoints.

A checkpoint folder is what `hf-s4dm train` leaves in its output_dir: `config.json` (with env_id, the state
normalisation, return_scale and target_returns), `model.safetensors`, the model's source files (S4DM, BC),
`log.jsonl`, `rollouts.jsonl`, `final_results.json`, `trainer_state.json` and `training_args.json`. Only
`config.json` is required; the card says what is missing instead of failing.

The card is `model_cards/offline_rl_model_card.md` (shipped inside the wheel as `hf_s4dm/model_cards/`) rendered with `huggingface_hub.ModelCard.from_template`; its
YAML header holds the metadata the hub's RL pages read, as huggingface_sb3, sample-factory and cleanrl write
it: `library_name: transformers`, the tags (`reinforcement-learning`, `deep-reinforcement-learning`, the env
id, ...), and a `model-index` with one result per environment: task `reinforcement-learning`, dataset = the
environment id, metric `mean_reward` = "mean +/- std" (the format the RL leaderboards parse) at the primary
(high) target return. The low target, the normalised scores and the success rates are in the card's body.

"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path
from typing import Any

from huggingface_hub import EvalResult, ModelCard, ModelCardData
from huggingface_hub.errors import HFValidationError
from huggingface_hub.utils import validate_repo_id

from ..envs.specs import get_spec
from ..evaluation.plots import plot_training_curves
from ..evaluation.records import LOG_FILE, ROLLOUTS_FILE, read_json, read_log, read_rollouts

TEMPLATE_NAME = "offline_rl_model_card.md"
CURVES_PNG = "training_curves.png"

_MODELS: dict[str, dict[str, Any]] = {
    "s4_decision": {
        "short": "s4dm",
        "label": "S4DM, the Decision Transformer with an S4 backbone",
        "tags": ["s4", "s4dm", "state-space-model", "decision-transformer"],
        "summary": "S4DM, a return-conditioned policy: the Decision Transformer's GPT-2 stack replaced by S4 "
        "structured-state-space layers, trained offline on logged episodes.",
    },
    "decision_transformer": {
        "short": "dt",
        "label": "the stock transformers DecisionTransformerModel",
        "tags": ["decision-transformer"],
        "summary": "A Decision Transformer (`transformers.DecisionTransformerModel`), a return-conditioned "
        "GPT-2 policy, trained offline on logged episodes.",
    },
    "behavior_cloning": {
        "short": "bc",
        "label": "behaviour cloning, an MLP policy",
        "tags": ["behavior-cloning"],
        "summary": "A behaviour-cloning MLP policy trained offline on logged episodes, the baseline next to "
        "S4DM and the Decision Transformer.",
    },
}

# Every card and every pushed model carries these (the hub's RL pages and leaderboards select on them).
_RL_TAGS = ["reinforcement-learning", "deep-reinforcement-learning", "offline-rl", "hf_s4dm"]

_FAMILY_TAGS = {
    "mujoco": ["mujoco", "gymnasium"],
    "fetch": ["gymnasium-robotics", "fetch", "robotics"],
    "synthetic": ["gymnasium", "long-horizon"],
}
_FAMILY_LABELS = {
    "mujoco": "MuJoCo locomotion, gymnasium",
    "fetch": "gymnasium-robotics Fetch",
    "synthetic": "hf_s4dm long-horizon environments (graph shortest path, delayed credit)",
}

# training-argument fields shown in the card, in this order
_HYPERPARAMETERS = (
    "learning_rate",
    "weight_decay",
    "adam_beta1",
    "adam_beta2",
    "adam_epsilon",
    "optim",
    "lr_scheduler_type",
    "warmup_steps",
    "max_grad_norm",
    "per_device_train_batch_size",
    "gradient_accumulation_steps",
    "max_steps",
    "num_train_epochs",
    "seed",
)


def template_text() -> str:
    """The card template: the wheel's copy (`hf_s4dm/model_cards/`, package data) or, in a source checkout, the
    repository's `model_cards/`, where the template is edited."""
    shipped = resources.files("hf_s4dm") / "model_cards" / TEMPLATE_NAME
    if shipped.is_file():
        return shipped.read_text(encoding="utf-8")
    checkout = Path(__file__).resolve().parents[2] / "model_cards" / TEMPLATE_NAME
    if checkout.is_file():
        return checkout.read_text(encoding="utf-8")
    raise FileNotFoundError(
        f"model_cards/{TEMPLATE_NAME}: the model card template is missing from the installed package and "
        "from the source checkout; reinstall hf-s4dm"
    )


def load_training_arguments(output_dir: str | Path) -> dict[str, Any]:
    """The Trainer's arguments of a checkpoint folder as a plain dict (`training_args.json`, which
    `hf-s4dm train` writes: `TrainingArguments.to_dict()`); {} when the folder has none. The Trainer's
    `training_args.bin` is a pickle and is not read. Raises ValueError when the file is corrupt."""
    as_json = Path(output_dir) / "training_args.json"
    return dict(read_json(as_json)) if as_json.is_file() else {}


# the aggregates of an evaluation that the card's table shows, per target
_ROW_METRICS = ("return_mean", "return_std", "return_sem", "normalized_score", "seed_normalized_score", "success_rate")


def _finite(x: Any) -> float | None:
    return float(x) if isinstance(x, (int, float)) and math.isfinite(x) else None


def evaluation_rows(
    output_dir: str | Path, target_returns: list[float] | None = None
) -> tuple[list[dict], str | None]:
    """The last evaluation of a checkpoint folder, one row per target return, and the file it came from.

    Each row: target_return, step, episodes, return_mean, return_std, return_sem, normalized_score,
    seed_normalized_score, success_rate (None where not measured) and best_return_mean / best_step, the best
    mean over all evaluations (seed 000 reports the maximum over iterations). Reads `rollouts.jsonl` (the last
    record per target at the last evaluated step), else `final_results.json`; ([], None) when neither exists.
    """
    folder = Path(output_dir)
    if (folder / ROLLOUTS_FILE).is_file():
        records = [rec for _, rec in read_rollouts(folder)]
        if records:
            last_step = max(rec["step"] for rec in records)
            last: dict[float, dict] = {}
            best: dict[float, tuple[float, int]] = {}
            for rec in records:
                target = rec["target_return"]
                mean = _finite(rec["aggregates"].get("return_mean"))
                if mean is not None and (target not in best or mean > best[target][0]):
                    best[target] = (mean, rec["step"])
                if rec["step"] == last_step:
                    last[target] = rec  # the final evaluate() repeats the last scheduled one: keep the later
            order = [t for t in (target_returns or []) if t in last] + [
                t for t in last if t not in (target_returns or [])
            ]
            rows = []
            for target in order:
                agg = last[target]["aggregates"]
                rows.append(
                    {
                        "target_return": target,
                        "step": last_step,
                        "context": last[target].get("context"),
                        "episodes": agg.get("episodes"),
                        **{
                            k: _finite(agg.get(k))
                            for k in _ROW_METRICS
                        },
                        "best_return_mean": best.get(target, (None, None))[0],
                        "best_step": best.get(target, (None, None))[1],
                    }
                )
            return rows, ROLLOUTS_FILE
    final = folder / "final_results.json"
    if final.is_file():
        metrics = read_json(final)
        rows = []
        for i, target in enumerate(target_returns or [None]):
            tag = "" if i == 0 else f"_target{i}"
            if _finite(metrics.get(f"eval_return_mean{tag}")) is None:
                continue
            rows.append(
                {
                    "target_return": target,
                    "step": None,
                    "context": None,
                    "episodes": int(metrics.get(f"eval_episodes{tag}", 0)) or None,
                    **{
                        k: _finite(metrics.get(f"eval_{k}{tag}"))
                        for k in _ROW_METRICS
                    },
                    "best_return_mean": None,
                    "best_step": None,
                }
            )
        if rows:
            return rows, final.name
    return [], None


def mean_reward(mean: float, std: float | None) -> str:
    """The hub RL leaderboards' metric string: "1540.23 +/- 120.50"."""
    return f"{mean:.2f} +/- {(std or 0.0):.2f}"


def _fmt(x: float | None, spec: str = ".2f") -> str:
    return "n/a" if x is None else format(x, spec)


def _dataset_size(dataset_id: str) -> tuple[int | None, int | None]:
    """(episodes, steps) of a local Minari dataset; (None, None) for anything else."""
    try:
        import minari

        if dataset_id not in minari.list_local_datasets():
            return None, None
        dataset = minari.load_dataset(dataset_id)
        return int(dataset.total_episodes), int(dataset.total_steps)
    except Exception:  # noqa: BLE001 - the size is decoration; an unreadable dataset must not stop the card
        return None, None


def _is_hub_dataset(dataset_id: str) -> bool:
    """Whether `dataset_id` names a hub dataset (owner/name), not a Minari id (a/b/c-v0) or a local path."""
    if Path(dataset_id).exists() or dataset_id.count("/") != 1:
        return False
    try:
        validate_repo_id(dataset_id)
    except HFValidationError:
        return False
    return True


def model_tags(config: Any) -> list[str]:
    """The hub tags of a model of `config` (a config object or config.json's dict): the RL tags, the model's,
    and, when the config names its env_id, the environment and its family."""
    get = config.get if isinstance(config, dict) else lambda k, d=None: getattr(config, k, d)
    model_type = get("model_type")
    tags = list(_RL_TAGS)
    env_id = get("env_id")
    if env_id:
        spec = get_spec(env_id)
        tags.append(spec.env_id)
    tags += _MODELS[model_type]["tags"] if model_type in _MODELS else []
    if env_id:
        tags += _FAMILY_TAGS[spec.family]
    return list(dict.fromkeys(tags))


def render_model_card(
    output_dir: str | Path,
    dataset_id: str | None = None,
    model_name: str | None = None,
    repo_id: str | None = None,
    license: str | None = None,
    tags: list[str] | None = None,
    trainer_state: dict[str, Any] | None = None,
    training_args: dict[str, Any] | None = None,
) -> ModelCard:
    """The model card of the checkpoint in `output_dir`, rendered from model_cards/offline_rl_model_card.md.

    Writes the training-curves PNG (`training_curves.png`) into `output_dir` when `log.jsonl` has losses, and
    embeds it by relative path. `dataset_id` names the offline dataset (the folder does not record it);
    `model_name` names the model-index entry (default "<s4dm|dt|bc>-<env_id>"); `repo_id` is used in the
    loading snippet (default: the folder path); `tags` are added to the card's own. `trainer_state` /
    `training_args` (a `TrainerState` and `TrainingArguments.to_dict()` as dicts) stand in for the folder's
    trainer_state.json / training_args.* (a Trainer passes its own). Raises FileNotFoundError when
    `output_dir` or its config.json is missing, ValueError when config.json lacks env_id or has an unknown
    model_type or a file is corrupt.
    """
    template = template_text()
    folder = Path(output_dir)
    config_path = folder / "config.json"
    if not config_path.is_file():
        raise FileNotFoundError(
            f"{config_path}: not found; output_dir must be a saved checkpoint folder "
            "(hf-s4dm train / trainer.save_model() writes config.json there)"
        )
    config = read_json(config_path)
    model_type = config.get("model_type")
    if model_type not in _MODELS:
        raise ValueError(
            f"{config_path}: model_type {model_type!r} has no model card; expected one of {', '.join(_MODELS)}"
        )
    env_id = config.get("env_id")
    if not env_id:
        raise ValueError(
            f"{config_path}: no env_id; the card's evaluation needs it. Set config.env_id (the collator's "
            "write_to_config does) and save again"
        )
    spec = get_spec(env_id)
    info = _MODELS[model_type]
    targets = [float(t) for t in config.get("target_returns") or spec.target_returns]
    model_name = model_name or f"{info['short']}-{spec.env_id}"

    if trainer_state is None:
        trainer_state = (
            read_json(folder / "trainer_state.json") if (folder / "trainer_state.json").is_file() else {}
        )
    args = dict(training_args) if training_args is not None else load_training_arguments(folder)
    hyperparameters = []
    for k in _HYPERPARAMETERS:
        value = args.get(k)
        if value is None or (k == "num_train_epochs" and (args.get("max_steps") or 0) > 0):
            continue  # max_steps > 0 overrides the epoch count
        if k == "warmup_steps" and isinstance(value, float) and 0 < value < 1:
            value = f"{value:g} (a fraction of the steps)"
        hyperparameters.append((k, value))
    if trainer_state.get("train_batch_size") and not args:
        hyperparameters.append(("train_batch_size", trainer_state["train_batch_size"]))

    curves = None
    log = folder / LOG_FILE
    # a corrupt log raises; a log without losses (logging_steps 0) just gives a card without curves
    if log.is_file() and any("loss" in r or "eval_loss" in r for r in read_log(log)):
        plot_training_curves(log, folder / CURVES_PNG, target_returns=targets, title=model_name)
        curves = CURVES_PNG

    rows, eval_source = evaluation_rows(folder, targets)
    has_d4rl = spec.ref_expert_score is not None and any(r["normalized_score"] is not None for r in rows)
    is_fetch = spec.family == "fetch"
    for row in rows:
        if row["return_mean"] is None:
            continue
        target = row["target_return"]
        row.update(
            target=_fmt(target, "g") if target is not None else "default",
            return_text=f"{row['return_mean']:.2f} ± {_fmt(row['return_std'])}",
            sem_text=_fmt(row["return_sem"]),
            normalized_text=_fmt(row["normalized_score"], ".1f"),
            seed_normalized_text=_fmt(row["seed_normalized_score"], ".1f"),
            success_text=_fmt(row["success_rate"], ".2f"),
            best_text=(
                f"{row['best_return_mean']:.2f} ({row['best_step']})"
                if row["best_return_mean"] is not None
                else "n/a"
            ),
        )
    rows = [r for r in rows if r["return_mean"] is not None]
    # The RL convention (huggingface_sb3, sample-factory, cleanrl): one mean_reward per environment. Here it is
    # the primary (high) target's; the other target, the normalised scores and success rates are in the body.
    primary = next((r for r in rows if r["target_return"] == targets[0]), rows[0] if rows else None)
    eval_results = []
    if primary is not None:
        eval_results.append(
            EvalResult(
                task_type="reinforcement-learning",
                task_name="reinforcement-learning",
                dataset_type=spec.env_id,
                dataset_name=spec.env_id,
                metric_type="mean_reward",
                metric_name="mean_reward",
                metric_value=mean_reward(primary["return_mean"], primary["return_std"]),
            )
        )

    has_remote_code = "auto_map" in config
    tags = model_tags(config) + (["custom_code"] if has_remote_code else []) + list(tags or [])
    tags = list(dict.fromkeys(tags))
    card_data = ModelCardData(
        library_name="transformers",
        pipeline_tag="reinforcement-learning",
        license=license,
        tags=tags,
        datasets=[dataset_id] if dataset_id and _is_hub_dataset(dataset_id) else None,
        model_name=model_name,
        eval_results=eval_results or None,
    )
    episodes, steps = _dataset_size(dataset_id) if dataset_id else (None, None)
    return ModelCard.from_template(
        card_data,
        template_str=template,
        title=f"{model_name}: {info['label']} on {spec.env_id}",
        summary=info["summary"],
        model_type=model_type,
        model_label=info["label"],
        config=config,
        env_id=spec.env_id,
        env_family_label=_FAMILY_LABELS[spec.family],
        dataset_id=dataset_id,
        dataset_episodes=episodes,
        dataset_steps=steps,
        global_step=trainer_state.get("global_step"),
        epoch=trainer_state.get("epoch"),
        transformers_version=config.get("transformers_version"),
        hyperparameters=hyperparameters,
        primary_target=_fmt(primary["target_return"], "g") if primary else None,
        curves_png=curves,
        eval_rows=rows,
        eval_step=rows[0]["step"]
        if rows and rows[0]["step"] is not None
        else trainer_state.get("global_step"),
        eval_source=eval_source,
        eval_context=rows[0]["context"] if rows else None,
        has_d4rl=has_d4rl,
        has_best=any(r["best_return_mean"] is not None for r in rows),
        is_fetch=is_fetch,
        ref_random=spec.ref_random_score,
        ref_expert=spec.ref_expert_score,
        has_remote_code=has_remote_code,
        load_id=repo_id or str(folder),
        first_target=f"{targets[0]:g}",
    )


def write_model_card(output_dir: str | Path, **kwargs: Any) -> Path:
    """Render the card (`render_model_card(output_dir, **kwargs)`) and save it as `output_dir/README.md`; returns
    that path."""
    card = render_model_card(output_dir, **kwargs)
    path = Path(output_dir) / "README.md"
    card.save(path)
    return path
