"""Training-curve plots from the Trainer's `log.jsonl` (one JSON object per log; see `training.JsonLogCallback`).

`plot_training_curves` draws one PNG with two panels: the action-MSE losses against the optimiser step, and the
evaluation return mean ± s.e. against the step, one line per target return. It takes one run or a list of
runs (each a `log.jsonl` path), so the model card and the report command share it. Figures are drawn with
`matplotlib.figure.Figure`, not pyplot: no display is needed, and importing this module leaves the user's
matplotlib backend (a notebook's, say) as it was.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from pathlib import Path

import matplotlib
from matplotlib.figure import Figure

from .records import read_log

# eval_return_mean is the first target's metric; further targets carry a suffix (training.DecisionTrainer)
_RETURN_KEY = re.compile(r"^eval_return_mean(_target(\d+))?$")


def _series(records: list[dict], key: str) -> tuple[list[int], list[float]]:
    """(steps, values) of `key`, the last value logged at each step (the final evaluate() repeats the last
    scheduled one at the same step), non-finite values dropped."""
    by_step: dict[int, float] = {}
    for rec in records:
        value = rec.get(key)
        if isinstance(value, (int, float)) and math.isfinite(value):
            by_step[rec["step"]] = float(value)
    steps = sorted(by_step)
    return steps, [by_step[s] for s in steps]


def return_series(records: list[dict]) -> dict[int, tuple[list[int], list[float], list[float]]]:
    """Target index -> (steps, return mean, return s.e.) of the evaluations in `records` (s.e. 0 where the log
    has none)."""
    indices = sorted({int(m.group(2) or 0) for rec in records for k in rec if (m := _RETURN_KEY.match(k))})
    out = {}
    for i in indices:
        tag = "" if i == 0 else f"_target{i}"
        steps, means = _series(records, f"eval_return_mean{tag}")
        sem_by_step = dict(zip(*_series(records, f"eval_return_sem{tag}")))
        out[i] = (steps, means, [sem_by_step.get(s, 0.0) for s in steps])
    return out


def plot_training_curves(
    log_jsonl: str | Path | Sequence[str | Path],
    out_png: str | Path,
    labels: Sequence[str] | None = None,
    target_returns: Sequence[float] | None = None,
    title: str | None = None,
) -> Path:
    """Write the training curves of one run or several runs to `out_png` and return its path.

    Left panel: training loss (solid) and, where logged, held-out eval loss (dashed) against the step. Right
    panel (when any run logged rollouts): evaluation return mean with a ± s.e. band against the step, one line
    per run and target. `labels` names the runs (default: each log's folder name); `target_returns` labels the
    targets by their value (index i = the i-th target; default "target i").

    Raises ValueError when `labels` does not match the runs or no run logged any loss.
    """
    paths = [Path(log_jsonl)] if isinstance(log_jsonl, (str, Path)) else [Path(p) for p in log_jsonl]
    if not paths:
        raise ValueError("plot_training_curves: no log.jsonl given")
    if labels is None:
        labels = [p.parent.name or str(p) for p in paths]
    if len(labels) != len(paths):
        raise ValueError(
            f"plot_training_curves: {len(labels)} labels for {len(paths)} runs; give one per run"
        )
    runs = [(label, read_log(p)) for label, p in zip(labels, paths)]
    if not any(_series(records, "loss")[0] or _series(records, "eval_loss")[0] for _, records in runs):
        raise ValueError(
            f"{', '.join(map(str, paths))}: no 'loss' or 'eval_loss' records to plot; "
            "was the run logged with logging_steps > 0?"
        )
    returns = [(label, return_series(records)) for label, records in runs]
    has_returns = any(series for _, series in returns)

    fig = Figure(figsize=(11 if has_returns else 6, 4))
    axes = fig.subplots(1, 2 if has_returns else 1, squeeze=False)
    colors = matplotlib.rcParams["axes.prop_cycle"].by_key()["color"]
    ax = axes[0, 0]
    for r, (label, records) in enumerate(runs):
        color = colors[r % len(colors)]
        prefix = f"{label}: " if len(runs) > 1 else ""
        steps, values = _series(records, "loss")
        if steps:
            ax.plot(steps, values, color=color, label=f"{prefix}train loss")
        steps, values = _series(records, "eval_loss")
        if steps:
            ax.plot(steps, values, color=color, linestyle="--", marker="o", label=f"{prefix}eval loss")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("action MSE")
    ax.set_title("loss")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)

    if has_returns:
        ax = axes[0, 1]
        line = 0
        for label, series in returns:
            for i, (steps, means, sems) in series.items():
                color = colors[line % len(colors)]
                line += 1
                name = (
                    f"target {target_returns[i]:g}"
                    if target_returns and i < len(target_returns)
                    else f"target {i}"
                )
                if len(runs) > 1:
                    name = f"{label}, {name}"
                lo = [m - s for m, s in zip(means, sems)]
                hi = [m + s for m, s in zip(means, sems)]
                ax.plot(steps, means, color=color, marker="o", label=name)
                ax.fill_between(steps, lo, hi, color=color, alpha=0.2)
        ax.set_xlabel("optimiser step")
        ax.set_ylabel("episode return (mean ± s.e.)")
        ax.set_title("evaluation return")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)

    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    return out
