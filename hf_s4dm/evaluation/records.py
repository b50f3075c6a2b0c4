"""The run's record files, read and written here only: `rollouts.jsonl`, `log.jsonl` and `hf-s4dm evaluate` JSON.

- `rollouts.jsonl`: one JSON object per evaluation and target, `{"step", "epoch", ["trial"], **EvaluationResult
  .to_dict()}` (env_id, model_type, target_return, context, max_episode_steps, wall_time_s, aggregates,
  episodes), appended by `DecisionTrainer.evaluate` (`append_rollouts`);
- `log.jsonl`: one JSON object per Trainer log, `{"step", "epoch", **logs}` (`append_log`);
- the JSON document of `hf-s4dm evaluate`, `{"format": EVALUATE_FORMAT, "settings", "results"}`.

A new run starts the JSON-lines files afresh and a resumed run cuts them back to its checkpoint
(`restart_records`). Readers name the file and line of a corrupt record.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

ROLLOUTS_FILE = "rollouts.jsonl"
LOG_FILE = "log.jsonl"
EVALUATE_FORMAT = "hf_s4dm.evaluate/1"


def read_json(path: str | Path) -> Any:
    """The JSON document in `path`; ValueError naming the file and line when it is not valid JSON."""
    path = Path(path)
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(
            f"{path}: not valid JSON ({exc.msg} at line {exc.lineno}); the file is corrupt"
        ) from exc


def read_jsonl(path: str | Path, what: str = "file") -> list[tuple[int, dict]]:
    """(line number, object) for every non-blank line of the JSON-lines file `path`.

    ValueError naming the file and line of a line that is not a JSON object (`what` names the file's kind in
    the message: "the log is corrupt").
    """
    path = Path(path)
    records = []
    for lineno, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}, line {lineno}: not valid JSON ({exc.msg}); the {what} is corrupt") from exc
        if not isinstance(rec, dict):
            raise ValueError(f"{path}, line {lineno}: expected a JSON object")
        records.append((lineno, rec))
    return records


def read_rollouts(run_dir: str | Path) -> list[tuple[int, dict]]:
    """(line number, record) for every evaluation in `run_dir/rollouts.jsonl`, in file order.

    Raises FileNotFoundError when the file is missing and ValueError naming the line of a corrupt record or of
    one without `step`, `target_return` and `aggregates`.
    """
    path = Path(run_dir) / ROLLOUTS_FILE
    if not path.is_file():
        raise FileNotFoundError(
            f"{Path(run_dir)}: no {ROLLOUTS_FILE}; train with --eval_episodes > 0, or evaluate its checkpoints "
            "with `hf-s4dm evaluate` and pass that JSON file to the report"
        )
    records = read_jsonl(path)
    for lineno, rec in records:
        if not isinstance(rec.get("aggregates"), dict) or "step" not in rec or "target_return" not in rec:
            raise ValueError(
                f"{path}, line {lineno}: expected keys step, target_return, aggregates "
                "(written by hf_s4dm.training.DecisionTrainer)"
            )
    return records


def append_rollouts(output_dir: str | Path, head: dict, results: list[dict]) -> None:
    """Append one line per target's `EvaluationResult.to_dict()` to `output_dir/rollouts.jsonl`, each led by
    `head` (step, epoch and, in a hyperparameter search, the trial)."""
    os.makedirs(output_dir, exist_ok=True)
    with open(os.path.join(output_dir, ROLLOUTS_FILE), "a", encoding="utf-8") as f:
        for rec in results:
            f.write(json.dumps({**head, **rec}) + "\n")


def read_log(log_jsonl: str | Path) -> list[dict]:
    """The log records of `log_jsonl`, in file order.

    Raises FileNotFoundError when the file is missing and ValueError naming the line when a line is not a JSON
    object with an integer `step`.
    """
    path = Path(log_jsonl)
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: no such log file; training with hf_s4dm.training.JsonLogCallback writes {LOG_FILE}"
        )
    records = []
    for lineno, rec in read_jsonl(path, what="log"):
        if not isinstance(rec.get("step"), int):
            raise ValueError(f"{path}, line {lineno}: expected a JSON object with an integer 'step'")
        records.append(rec)
    return records


def append_log(output_dir: str | Path, head: dict, logs: dict) -> None:
    """Append one Trainer log, led by `head` (step, epoch), to `output_dir/log.jsonl`."""
    os.makedirs(output_dir, exist_ok=True)
    with open(os.path.join(output_dir, LOG_FILE), "a", encoding="utf-8") as f:
        f.write(json.dumps({**head, **logs}) + "\n")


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
