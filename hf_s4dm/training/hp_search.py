"""Seed 000's Table 3 grid through `Trainer.hyperparameter_search` (optuna backend, grid sampler).

`hf-s4dm train --hp_search` passes the Trainer a `model_init` and these pieces: the search space (a JSON
object of lists, default seed 000's grid: learning rate x d_state x n_layer), the objective (the last
evaluation's normalised score, as the Trainer reports it after every evaluation) and an optuna study in a
SQLite file in the output folder. The study is resumable: a second invocation with the same space runs only
the grid points not completed yet (one killed mid-run, or pruned by a study made before pruning was off, is queued
again and runs first: `requeue_unfinished`). Every point trains its whole budget (no pruner): the table needs each
point's *Last iteration*, and optuna's default median pruner would stop the deep models, which learn slower, at
their first evaluation. Intermediate values (one per evaluation) give the table's *Max* column, the final value its
*Last iteration*.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

# Seed 000, section 5.1 / Table 3 (Walker2d medium-replay).
SEED000_GRID: dict[str, list] = {
    "learning_rate": [1e-5, 3.1e-4, 6.1e-4, 9.1e-4],
    "d_state": [128, 256],
    "n_layer": [4, 8, 16],
}
SEED000_BEST = {"learning_rate": 6.1e-4, "d_state": 256, "n_layer": 16}
# What a trial may set: TrainingArguments fields the Trainer sets itself, and model fields model_init reads.
TRAINING_KEYS = ("learning_rate", "weight_decay", "warmup_steps", "per_device_train_batch_size")
MODEL_KEYS = ("d_state", "n_layer", "hidden_size", "dropout", "mode")
STUDY_FILE = "hp_search.db"


def parse_space(text: str | None) -> dict[str, list]:
    """A search space from JSON ({"name": [values, ...]}), or seed 000's grid when `text` is None."""
    if text is None:
        return {k: list(v) for k, v in SEED000_GRID.items()}
    try:
        space = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"--hp_space is not valid JSON ({exc.msg}): {text!r}") from exc
    if not isinstance(space, dict) or not space:
        raise ValueError(f"--hp_space must be a JSON object of lists, e.g. {json.dumps(SEED000_GRID)}")
    for key, values in space.items():
        if key not in TRAINING_KEYS + MODEL_KEYS:
            raise ValueError(
                f"--hp_space: {key!r} cannot be searched; choose from {', '.join(TRAINING_KEYS + MODEL_KEYS)}"
            )
        if not isinstance(values, list) or not values:
            raise ValueError(f"--hp_space: {key!r} needs a non-empty list of values, got {values!r}")
    return space


def grid_size(space: dict[str, list]) -> int:
    return math.prod(len(v) for v in space.values())


def hp_space_fn(space: dict[str, list]):
    """The Trainer's `hp_space`: one categorical per key (the grid sampler enumerates them)."""

    def hp_space(trial) -> dict[str, Any]:
        return {k: trial.suggest_categorical(k, v) for k, v in space.items()}

    return hp_space


def model_overrides(trial, space: dict[str, list] | None = None) -> dict[str, Any]:
    """The model fields of a trial's parameters ({} for the Trainer's first, trial-less `model_init`).

    `Trainer.train` (transformers 5) calls `model_init(trial)` before it asks the trial for its parameters
    (`_hp_search_setup` → `hp_space(trial)`), so an optuna trial holds none yet: with `space`, they are suggested
    here first. Optuna gives a name the same value however often it is suggested, so the Trainer's own
    `hp_space` call later gets the same point, and the model and the training arguments agree.
    """
    if trial is None:
        return {}
    if space is not None and hasattr(trial, "suggest_categorical"):
        params = hp_space_fn(space)(trial)
    else:
        params = trial if isinstance(trial, dict) else (getattr(trial, "params", None) or {})
    return {k: v for k, v in params.items() if k in MODEL_KEYS}


def objective(metrics: dict[str, float]) -> float:
    """The last evaluation's normalised score (MuJoCo), else its success rate (Fetch), else its mean return."""
    for key in ("eval_normalized_score", "eval_success_rate", "eval_return_mean"):
        if key in metrics and metrics[key] is not None and math.isfinite(metrics[key]):
            return float(metrics[key])
    raise ValueError(
        "hyperparameter search: the evaluation reported no eval_normalized_score / eval_success_rate / "
        "eval_return_mean; run with --eval_episodes > 0 and an --eval_steps schedule"
    )


def study_kwargs(space: dict[str, list], output_dir: str | Path, storage: str | None) -> dict[str, Any]:
    """optuna.create_study arguments: a grid sampler over `space`, no pruner (every point runs its whole budget), a
    persistent study that a rerun resumes."""
    import optuna

    Path(output_dir).mkdir(parents=True, exist_ok=True)
    return {
        "sampler": optuna.samplers.GridSampler(space, seed=0),
        # optuna.create_study's default is a MedianPruner: after 5 points it stops any point whose evaluation falls
        # below the median of the points done at that step, which cut seed 000's best point at half its budget.
        "pruner": optuna.pruners.NopPruner(),
        "storage": storage or f"sqlite:///{Path(output_dir).resolve() / STUDY_FILE}",
        "study_name": "hf_s4dm-grid",
        "load_if_exists": True,
    }


def remaining_trials(space: dict[str, list], kwargs: dict[str, Any]) -> int:
    """Grid points of `space` not completed in the stored study yet."""
    import optuna

    try:
        study = optuna.load_study(study_name=kwargs["study_name"], storage=kwargs["storage"])
    except KeyError:  # no such study yet
        return grid_size(space)
    done = {
        tuple(sorted(t.params.items()))
        for t in study.get_trials(deepcopy=False)
        if t.state == optuna.trial.TrialState.COMPLETE and set(t.params) == set(space)
    }
    return grid_size(space) - len(done)


def requeue_unfinished(space: dict[str, list], kwargs: dict[str, Any]) -> list[tuple[dict, str]]:
    """Queue again, to run first, the points that never got their whole budget through no fault of their own:

    - a trial left RUNNING by a process that was killed ("killed"; call this holding the output folder's lock, so
      that no live process owns it) is marked FAIL;
    - a trial PRUNED ("pruned"; studies made before `study_kwargs` turned the pruner off).

    A point with a COMPLETE or a WAITING trial is left alone, and a trial that FAILED with an error is not retried
    (it would fail again first on every rerun). Without this the grid sampler, which counts every finished trial as
    a visited point, would never run such a point again. Returns (parameters, why) for each point queued."""
    import optuna

    state = optuna.trial.TrialState
    try:
        study = optuna.load_study(study_name=kwargs["study_name"], storage=kwargs["storage"])
    except KeyError:  # no such study yet
        return []
    trials = [t for t in study.get_trials(deepcopy=False) if set(t.params) == set(space)]
    settled = {_key(t.params) for t in trials if t.state == state.COMPLETE}
    settled |= {_key(t.system_attrs.get("fixed_params") or t.params)
                for t in study.get_trials(deepcopy=False, states=(state.WAITING,))}  # fmt: skip
    queued: list[tuple[dict, str]] = []
    for t in trials:
        if t.state == state.RUNNING:
            study.tell(t.number, state=state.FAIL)
            why = "killed"
        elif t.state == state.PRUNED:
            why = "pruned"
        else:
            continue
        if _key(t.params) in settled:
            continue
        settled.add(_key(t.params))
        study.enqueue_trial(dict(t.params))
        queued.append((dict(t.params), why))
    return queued


def _key(params: dict) -> tuple:
    return tuple(sorted(params.items()))


def write_table(storage: str, out_md: str | Path, study_name: str = "hf_s4dm-grid") -> Path:
    """Every finished trial: its parameters, the Max over evaluations and the Last evaluation's objective, beside
    seed 000's best point. Returns the markdown path (a JSON twin is written beside it)."""
    import optuna

    study = optuna.load_study(study_name=study_name, storage=storage)
    trials = [t for t in study.get_trials(deepcopy=False) if t.state == optuna.trial.TrialState.COMPLETE]
    keys = sorted({k for t in trials for k in t.params})
    rows = []
    for t in trials:
        inter = t.intermediate_values
        rows.append({
            "trial": t.number, **t.params, "max": max(inter.values()) if inter else t.value,
            "max_step": max(inter, key=inter.get) if inter else None, "last": t.value,
            "minutes": round((t.datetime_complete - t.datetime_start).total_seconds() / 60, 1),
        })  # fmt: skip
    rows.sort(key=lambda r: tuple(r[k] for k in keys))
    lines = [
        "| " + " | ".join(keys) + " | Max (step) | Last iteration | minutes |",
        "|" + "---|" * (len(keys) + 3),
    ]
    for r in rows:
        mark = " **(seed 000's best)**" if all(r.get(k) == v for k, v in SEED000_BEST.items()) else ""
        lines.append(
            "| " + " | ".join(f"{r[k]:g}" if isinstance(r[k], float) else str(r[k]) for k in keys)
            + f" | {r['max']:.1f} ({r['max_step']}) | {r['last']:.1f}{mark} | {r['minutes']} |"
        )
    if rows:
        best = max(rows, key=lambda r: r["last"])
        lines += ["", "Best by last iteration: " + ", ".join(f"{k} = {best[k]}" for k in keys) + f" ({best['last']:.1f})."]
    out = Path(out_md)
    out.write_text("\n".join(lines) + "\n", encoding="utf-8")
    out.with_suffix(".json").write_text(json.dumps(rows, indent=1), encoding="utf-8")
    return out
