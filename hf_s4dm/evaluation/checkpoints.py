"""The checkpoints of a run and their evaluation: finding them, loading them, and rolling each out at every
target return into the `hf-s4dm evaluate` JSON document (records.EVALUATE_FORMAT):

    {"format": "hf_s4dm.evaluate/1", "settings": {...},
     "results": [{"checkpoint", "run", "step", "epoch", "env_id", "model_type", "target", "target_return",
                  "context", "max_episode_steps", "wall_time_s", "aggregates", "episodes": [...]}, ...]}

one result per (checkpoint, target).
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from ..checks import is_int_at_least
from ..envs.specs import get_spec
from .records import EVALUATE_FORMAT

_CHECKPOINT = re.compile(r"^checkpoint-(\d+)$")


def _is_model_dir(path: Path) -> bool:
    return (path / "config.json").is_file()


def find_checkpoints(paths: Sequence[str | Path]) -> list[Path]:
    """The model folders to evaluate, in order: for a run folder with `checkpoint-*` sub-folders, those folders
    sorted by step (the training iterations); for any other folder, the folder itself (it needs a config.json).

    Raises FileNotFoundError naming a path that does not exist or holds no model, ValueError when none is given.
    """
    if not paths:
        raise ValueError("evaluate: give at least one checkpoint or run folder")
    found: list[Path] = []
    for p in map(Path, paths):
        if not p.is_dir():
            raise FileNotFoundError(f"{p}: no such checkpoint or run folder")
        checkpoints = sorted(
            (c for c in p.iterdir() if c.is_dir() and _CHECKPOINT.match(c.name) and _is_model_dir(c)),
            key=lambda c: int(_CHECKPOINT.match(c.name).group(1)),
        )
        if checkpoints:
            found.extend(checkpoints)
        elif _is_model_dir(p):
            found.append(p)
        else:
            raise FileNotFoundError(
                f"{p}: neither a model folder (config.json) nor a run folder with checkpoint-* sub-folders; "
                "pass the output_dir of hf-s4dm train or a folder written by save_pretrained"
            )
    return found


def resolve_targets(
    targets: str | Sequence[float | str], config: Any, env_id: str
) -> list[tuple[str, float]]:
    """(label, target return) pairs from "high,low", numbers, or a mix ("high,1800").

    "high"/"low" are the checkpoint's own `config.target_returns` (what it was trained and validated with) and
    fall back to the env spec's (seed 000: low = half of high). Numbers are labelled by their value. "start" is
    the per-start table of a Fetch training run (`StartTargets.of_model`): a target for each episode.
    """
    items = [t.strip() for t in targets.split(",")] if isinstance(targets, str) else list(targets)
    if not items or any(t == "" for t in items):
        raise ValueError(f"--targets: expected high, low or numbers separated by commas, got {targets!r}")
    spec = get_spec(env_id)
    own = list(getattr(config, "target_returns", None) or [])
    named = {
        "high": float(own[0]) if len(own) > 0 else spec.target_return_high,
        "low": float(own[1]) if len(own) > 1 else spec.target_return_low,
    }
    out = []
    for t in items:
        if isinstance(t, str) and t.lower() == "start":  # each episode's own target from its start (Fetch)
            from .start_targets import StartTargets

            out.append(("start", StartTargets.of_model(config)))
            continue
        if isinstance(t, str) and t.lower() in named:
            out.append((t.lower(), named[t.lower()]))
            continue
        try:
            value = float(t)
        except (TypeError, ValueError):
            raise ValueError(f"--targets: {t!r} is neither high, low, start nor a number (in {targets!r})") from None
        if value != value or value in (float("inf"), float("-inf")):
            raise ValueError(f"--targets: {t!r} is not a finite number")
        out.append((f"{value:g}", value))
    return out


def _trainer_state(path: Path) -> dict:
    state = path / "trainer_state.json"
    if not state.is_file():
        return {}
    try:
        return json.loads(state.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{state}: not valid JSON ({exc.msg}); the checkpoint is corrupt") from exc


def load_checkpoint(path: str | Path):
    """The model in `path`, loaded with `AutoModel.from_pretrained` (S4DM, DT or BC), ready for evaluation."""
    from transformers import AutoModel  # hf_s4dm, this package's parent, has registered S4DM and BC

    path = Path(path)
    if not _is_model_dir(path):
        raise FileNotFoundError(f"{path}: no config.json; not a checkpoint written by save_pretrained")
    from safetensors import SafetensorError

    try:
        return AutoModel.from_pretrained(path)
    except SafetensorError as exc:  # truncated or overwritten mid-write: says neither which file nor what to do
        weights = sorted(p.name for p in path.glob("*.safetensors")) or ["model.safetensors"]
        raise ValueError(
            f"{path / weights[0]}: not a readable safetensors file ({exc}); it is truncated or corrupt (a save that "
            "did not finish?). Evaluate another checkpoint of the run, or save this one again"
        ) from exc
    except OSError as exc:
        raise FileNotFoundError(f"{path}: the checkpoint's weights could not be loaded ({exc})") from exc


def evaluate_checkpoints(
    paths: Sequence[str | Path],
    n_episodes: int = 10,
    targets: str | Sequence[float | str] = "high,low",
    seed: int = 10_000,
    context: str | int = "auto",
    max_episode_steps: int | None = None,
    env_id: str | None = None,
    out: str | Path | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Evaluate every checkpoint of `paths` (see `find_checkpoints`) at every target; returns the JSON document
    described in the module docstring, also written to `out` when given.

    All arguments are checked, and every checkpoint's config read, before the first rollout.
    """
    from transformers import AutoConfig

    from .rollout import evaluate

    if not is_int_at_least(n_episodes):
        raise ValueError(f"--episodes must be a positive integer, got {n_episodes!r}")
    checkpoints = find_checkpoints(paths)
    plan = []
    for ckpt in checkpoints:
        try:
            config = AutoConfig.from_pretrained(ckpt)
        except (OSError, ValueError) as exc:
            raise ValueError(f"{ckpt}/config.json: cannot be read as a model config ({exc})") from exc
        ckpt_env = env_id or getattr(config, "env_id", None)
        if ckpt_env is None:
            raise ValueError(f"{ckpt}: its config names no env_id; pass --env-id (e.g. Hopper-v5)")
        match = _CHECKPOINT.match(ckpt.name)
        state = _trainer_state(ckpt)
        step = int(match.group(1)) if match else state.get("global_step")
        for label, value in resolve_targets(targets, config, ckpt_env):
            plan.append((ckpt, ckpt_env, step, state.get("epoch"), label, value))
    results = []
    model, loaded = None, None
    for ckpt, ckpt_env, step, epoch, label, value in tqdm(
        plan, desc="checkpoints x targets", disable=not progress
    ):
        if loaded != ckpt:  # the targets of one checkpoint follow each other in the plan
            model, loaded = load_checkpoint(ckpt), ckpt
        result = evaluate(
            model,
            env_id=ckpt_env,
            n_episodes=n_episodes,
            target_return=value,
            seed=seed,
            context=context,
            max_episode_steps=max_episode_steps,
            progress=False,
        )
        run = ckpt.parent if _CHECKPOINT.match(ckpt.name) else ckpt
        results.append(
            {"checkpoint": str(ckpt), "run": str(run), "step": step, "epoch": epoch, "target": label}
            | result.to_dict()
        )
    doc = {
        "format": EVALUATE_FORMAT,
        "settings": {
            "episodes": n_episodes,
            "targets": targets if isinstance(targets, str) else list(targets),
            "seed": seed,
            "context": str(context),
            "max_episode_steps": max_episode_steps,
        },
        "results": results,
    }
    if out is not None:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(doc, indent=1), encoding="utf-8")
    return doc
