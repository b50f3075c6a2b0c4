"""The evaluation protocols as commands: `hf-s4dm evaluate CHECKPOINT...` and `hf-s4dm report RUNS...`.

`evaluate` rolls out saved checkpoints (a run folder's `checkpoint-*` folders = its training iterations, or
single model folders) with `evaluation.evaluate` for every target return and writes one JSON file:

    {"format": "hf_s4dm.evaluate/1", "settings": {...},
     "results": [{"checkpoint", "run", "step", "epoch", "env_id", "model_type", "target", "target_return",
                  "context", "max_episode_steps", "wall_time_s", "aggregates", "episodes": [...]}, ...]}

one result per (checkpoint, target). The MuJoCo protocol (seed 000) is `--targets high,low --episodes 10` over
every checkpoint of each seed's run; the Fetch protocol (seed 001) is `--episodes 100 --max-episode-steps 100`
(success at 50 and at 100 steps from the same rollouts). `report` turns run folders and these files into
markdown tables and plots (`hf_s4dm.report`).
"""

from __future__ import annotations

import argparse
import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from .envs.specs import get_spec

EVALUATE_FORMAT = "hf_s4dm.evaluate/1"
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
                "pass the output_dir of examples/train.py or a folder written by save_pretrained"
            )
    return found


def resolve_targets(
    targets: str | Sequence[float | str], config: Any, env_id: str
) -> list[tuple[str, float]]:
    """(label, target return) pairs from "high,low", numbers, or a mix ("high,1800").

    "high"/"low" are the checkpoint's own `config.target_returns` (what it was trained and validated with) and
    fall back to the env spec's (seed 000: low = half of high). Numbers are labelled by their value.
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
        if isinstance(t, str) and t.lower() in named:
            out.append((t.lower(), named[t.lower()]))
            continue
        try:
            value = float(t)
        except (TypeError, ValueError):
            raise ValueError(f"--targets: {t!r} is neither high, low nor a number (in {targets!r})") from None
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
    from transformers import AutoModel

    import hf_s4dm  # noqa: F401  (registers S4DM and BC with the Auto classes)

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

    import hf_s4dm  # noqa: F401

    from .evaluation import evaluate

    if isinstance(n_episodes, bool) or not isinstance(n_episodes, int) or n_episodes < 1:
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


def run_protocol(
    argv: Sequence[str] | None,
    description: str,
    runs_help: str,
    episodes: int,
    targets: str,
    max_episode_steps: int | None,
    out: str,
) -> Path:
    """A seed protocol as a script: evaluate every checkpoint of the runs, save results.json, write the report.

    The defaults are the protocol (MuJoCo: examples/evaluate_mujoco.py, Fetch: examples/evaluate_fetch.py);
    every one can be overridden on the command line. Returns the report's path.
    """
    from .report import write_report

    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("runs", nargs="+", help=runs_help)
    parser.add_argument(
        "--episodes", type=int, default=episodes, help=f"episodes per checkpoint and target ({episodes})"
    )
    parser.add_argument(
        "--targets", default=targets, help=f"target returns: high, low or numbers ({targets})"
    )
    parser.add_argument("--seed", type=int, default=10_000, help="episode i uses seed + i")
    parser.add_argument(
        "--max-episode-steps", type=int, default=max_episode_steps, help="horizon (default: the env's)"
    )
    parser.add_argument("--out", default=out, help="folder for results.json and report/")
    args = parser.parse_args(argv)
    folder = Path(args.out)
    evaluate_checkpoints(
        args.runs,
        n_episodes=args.episodes,
        targets=args.targets,
        seed=args.seed,
        max_episode_steps=args.max_episode_steps,
        out=folder / "results.json",
    )
    report = write_report([folder / "results.json"], folder / "report")
    print(f"wrote {folder / 'results.json'} and {report}")
    return report


def _context(value: str) -> str | int:
    if value in ("auto", "recurrent"):
        return value
    if value.isdigit() and int(value) > 0:
        return int(value)
    raise argparse.ArgumentTypeError(f"expected auto, recurrent or a positive integer K, got {value!r}")


def _evaluate(args: argparse.Namespace) -> int:
    from .evaluation import EvaluationFaulted

    try:
        doc = evaluate_checkpoints(
            args.checkpoints,
            n_episodes=args.episodes,
            targets=args.targets,
            seed=args.seed,
            context=args.context,
            max_episode_steps=args.max_episode_steps,
            env_id=args.env_id,
            out=args.out,
            progress=not args.no_progress,
        )
    except EvaluationFaulted as e:  # not a usage error (cli.main answers those): the environment failed
        raise SystemExit(f"hf-s4dm evaluate: {e}") from None
    for r in doc["results"]:
        agg = r["aggregates"]
        extra = "".join(
            f"  {k} {agg[k]:.3g}"
            for k in ("normalized_score", "success_rate_50", "success_rate_100")
            if agg.get(k) is not None
        )
        print(
            f"{r['checkpoint']}  {r['model_type']} {r['env_id']} target {r['target']} ({r['target_return']:g}): "
            f"return {agg['return_mean']:.1f} ± {agg['return_sem']:.1f} (s.e., {agg['episodes']} episodes)"
            f"{extra}  faults {agg['faults']}"
        )
    print(f"wrote {args.out}")
    return 0


def _report(args: argparse.Namespace) -> int:
    from .report import write_report

    path = write_report(args.runs, args.out)
    print(f"wrote {path} and its plots")
    return 0


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    """Register `evaluate` and `report` with the `hf-s4dm` parser."""
    p = subparsers.add_parser(
        "evaluate",
        help="roll out checkpoints in their simulator and save records + aggregates as JSON",
        description=(__doc__ or "").split("\n\n")[1],
    )
    p.add_argument("checkpoints", nargs="+", metavar="CHECKPOINT", help="run folders or model folders")
    p.add_argument(
        "--episodes", type=int, default=10, help="episodes per checkpoint and target (seed 000: 10)"
    )
    p.add_argument("--targets", default="high,low", help="high, low and/or numbers, comma-separated")
    p.add_argument("--seed", type=int, default=10_000, help="episode i uses seed + i (train.py's eval_seed)")
    p.add_argument(
        "--context", type=_context, default="auto", help="auto | recurrent | K (window of K steps)"
    )
    p.add_argument("--max-episode-steps", type=int, default=None, help="horizon (Fetch protocol: 100)")
    p.add_argument("--env-id", default=None, help="default: each checkpoint's config.env_id")
    p.add_argument("--out", default="results.json", help="the JSON file to write")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_evaluate)

    r = subparsers.add_parser(
        "report",
        help="markdown tables and plots (seed 000 Tables 1-2, Figures 1-4; seed 001 Tables 1-2) from runs",
        description="Reads run folders (rollouts.jsonl, log.jsonl, config.json) and `hf-s4dm evaluate` JSON files.",
    )
    r.add_argument(
        "runs", nargs="+", metavar="RUN", help="run folders of examples/train.py or evaluate JSONs"
    )
    r.add_argument("--out", required=True, help="folder for report.md and the PNGs")
    r.set_defaults(func=_report)
