"""The report of seeds 000 and 001 from saved evaluations: markdown tables and PNG plots.

Inputs are run folders of `hf-s4dm train` (`rollouts.jsonl`: one line per evaluation and target;
`config.json`: model type, env id, target returns; `log.jsonl`: losses) and JSON files of `hf-s4dm evaluate`.
Evaluations are grouped by (environment, model, target) over runs (one run = one training seed) and by
training iteration (the optimiser step of the evaluation).

Per group and iteration, the *seed mean* is the mean return over every episode of every run evaluated at that
step (equal to the mean of the runs' means when they ran the same number of episodes), and its standard error
is the standard deviation of those pooled episodes over the square root of their number. Seed 000 Table 1
reports the maximum over iterations of the seed mean; the report gives that (with its step) **and** the last
iteration. Normalised scores are linear in the return, so they are the normalised seed means (and s.e.).
For Fetch (seed 001) the tables give the average return and the success rates at horizons 50 and 100 at the
best iteration (highest success at the longest horizon evaluated) and the last one.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure  # not pyplot: importing this module leaves the user's backend alone

from ..envs.specs import get_spec, normalized_score, seed_normalized_score
from .plots import plot_training_curves
from .records import EVALUATE_FORMAT, LOG_FILE, ROLLOUTS_FILE, read_json, read_rollouts

MODEL_NAMES = {"s4dm": "S4DM", "dt": "DT", "bc": "BC"}
_CONFIG_KINDS = {"s4_decision": "s4dm", "decision_transformer": "dt", "behavior_cloning": "bc"}
_MODEL_ORDER = {"s4dm": 0, "dt": 1, "bc": 2}


@dataclass
class Evaluation:
    """One evaluation of one run at one training step and target: its per-episode records."""

    run: str
    env_id: str
    model_type: str  # s4dm | dt | bc
    target: str  # high | low | the value
    target_return: float
    step: int | None
    epoch: float | None
    returns: list[float]
    success_50: list[bool] | None = None
    success_100: list[bool] | None = None


@dataclass
class Iteration:
    """One training step of a group: the seed mean return, its s.e. and the success rates, pooled over runs."""

    step: int
    n_runs: int
    n_episodes: int
    return_mean: float
    return_sem: float
    success_rate_50: float | None = None
    success_rate_100: float | None = None


@dataclass
class Group:
    """All evaluations of one (environment, model, target), over runs and iterations."""

    env_id: str
    model_type: str
    target: str
    target_return: float
    runs: list[str] = field(default_factory=list)
    iterations: list[Iteration] = field(default_factory=list)

    @property
    def label(self) -> str:
        return f"{MODEL_NAMES.get(self.model_type, self.model_type)} {self.target}"

    def best(self) -> Iteration:
        """The iteration with the highest seed-mean return (seed 000 Table 1)."""
        return max(self.iterations, key=lambda it: it.return_mean)

    def last(self) -> Iteration:
        return self.iterations[-1]

    def best_success(self) -> Iteration:
        """The iteration with the highest success rate at the longest horizon evaluated (seed 001 Table 2)."""
        key = "success_rate_100" if self.iterations[-1].success_rate_100 is not None else "success_rate_50"
        return max(self.iterations, key=lambda it: getattr(it, key) or 0.0)


def _first_success(episodes: list[dict], horizon: int, max_steps: int | None) -> list[bool] | None:
    if max_steps is None or max_steps < horizon or not episodes or episodes[0].get("success") is None:
        return None
    return [e.get("first_success_step") is not None and e["first_success_step"] < horizon for e in episodes]


def _from_record(rec: dict, where: str, run: str, labels: dict[float, str]) -> Evaluation:
    for key in ("env_id", "model_type", "target_return", "episodes"):
        if key not in rec:
            raise ValueError(f"{where}: missing field {key!r}; not an evaluation record of hf_s4dm")
    # a faulted episode (env error, unstable simulation, non-finite action) was not played: it counts nowhere
    episodes = [e for e in rec["episodes"] if e.get("fault") is None]
    if not episodes:
        raise ValueError(f"{where}: the evaluation has no episodes played without a fault")
    returns = [e.get("episode_return") for e in episodes]
    if not all(isinstance(r, (int, float)) and math.isfinite(r) for r in returns):
        bad = next(i for i, r in enumerate(returns) if not (isinstance(r, (int, float)) and math.isfinite(r)))
        raise ValueError(
            f"{where}: episode {bad} has episode_return {returns[bad]!r}; expected a finite number"
        )
    spec = get_spec(rec["env_id"])
    max_steps = rec.get("max_episode_steps") or spec.max_episode_steps
    target_return = float(rec["target_return"])
    return Evaluation(
        run=run,
        env_id=spec.env_id,
        model_type=rec["model_type"],
        target=rec.get("target") or labels.get(target_return, f"{target_return:g}"),
        target_return=target_return,
        step=rec.get("step"),
        epoch=rec.get("epoch"),
        returns=[float(r) for r in returns],
        success_50=_first_success(episodes, 50, max_steps),
        success_100=_first_success(episodes, 100, max_steps),
    )


def _target_labels(config: dict) -> dict[float, str]:
    """target return -> "high" / "low" from a run's config.json (index 0 = high, 1 = low, as train.py sets)."""
    targets = config.get("target_returns") or []
    if not targets and config.get("env_id"):
        targets = list(get_spec(config["env_id"]).target_returns)
    return {float(t): name for t, name in zip(targets, ("high", "low"))}


def read_run(run_dir: str | Path) -> list[Evaluation]:
    """The evaluations in a run folder's rollouts.jsonl, the last one at each (step, target) (train.py's final
    evaluate() repeats the last scheduled one at the same step).

    Raises FileNotFoundError when the folder or its rollouts.jsonl is missing, ValueError naming the file and
    line of a corrupt record.
    """
    run = Path(run_dir)
    records = read_rollouts(run)
    config = read_json(run / "config.json") if (run / "config.json").is_file() else {}
    labels = _target_labels(config)
    by_key: dict[tuple, Evaluation] = {}
    for lineno, rec in records:
        ev = _from_record(rec, f"{run / ROLLOUTS_FILE}, line {lineno}", str(run), labels)
        by_key[(ev.step, ev.target)] = ev
    if not by_key:
        raise ValueError(f"{run / ROLLOUTS_FILE}: holds no evaluation")
    return list(by_key.values())


def read_evaluate_json(path: str | Path) -> list[Evaluation]:
    """The evaluations in a JSON file written by `hf-s4dm evaluate` (one per checkpoint and target)."""
    path = Path(path)
    doc = read_json(path)
    if not isinstance(doc, dict) or doc.get("format") != EVALUATE_FORMAT or "results" not in doc:
        raise ValueError(
            f"{path}: not a file written by `hf-s4dm evaluate` (expected format {EVALUATE_FORMAT})"
        )
    return [
        _from_record(rec, f"{path}, result {i}", str(rec.get("run", path)), {})
        for i, rec in enumerate(doc["results"])
    ]


def load_evaluations(paths: Sequence[str | Path]) -> list[Evaluation]:
    """Every evaluation of the given run folders and evaluate JSON files. When two inputs hold the same
    (run, step, target) — a run folder and an evaluate JSON of its checkpoints — the later input wins, so no
    episode is counted twice."""
    if not paths:
        raise ValueError("report: give at least one run folder or evaluate JSON file")
    out: list[Evaluation] = []
    for p in map(Path, paths):
        if p.is_dir():
            out.extend(read_run(p))
        elif p.is_file():
            out.extend(read_evaluate_json(p))
        else:
            raise FileNotFoundError(f"{p}: no such run folder or evaluate JSON file")
    latest = {(str(Path(ev.run).resolve()), ev.env_id, ev.model_type, ev.target, ev.step): ev for ev in out}
    return list(latest.values())


def _rate(values: list[list[bool] | None]) -> float | None:
    if any(v is None for v in values):
        return None
    pooled = [s for v in values for s in v]
    return float(np.mean(pooled))


def group_evaluations(evaluations: Sequence[Evaluation]) -> list[Group]:
    """Groups by (env, model, target), each with its iterations sorted by step (seed means pooled over runs)."""
    buckets: dict[tuple, dict[int, list[Evaluation]]] = defaultdict(lambda: defaultdict(list))
    for ev in evaluations:
        buckets[(ev.env_id, ev.model_type, ev.target, ev.target_return)][ev.step or 0].append(ev)
    groups = []
    for (env_id, model_type, target, target_return), by_step in buckets.items():
        group = Group(env_id, model_type, target, target_return)
        group.runs = sorted({ev.run for evs in by_step.values() for ev in evs})
        for step in sorted(by_step):
            evs = by_step[step]
            r = np.array([x for ev in evs for x in ev.returns], dtype=np.float64)
            sem = float(r.std(ddof=1) / math.sqrt(len(r))) if len(r) > 1 else 0.0
            group.iterations.append(
                Iteration(
                    step=step,
                    n_runs=len({ev.run for ev in evs}),
                    n_episodes=len(r),
                    return_mean=float(r.mean()),
                    return_sem=sem,
                    success_rate_50=_rate([ev.success_50 for ev in evs]),
                    success_rate_100=_rate([ev.success_100 for ev in evs]),
                )
            )
        groups.append(group)
    order = {"high": 0, "low": 1}
    groups.sort(key=lambda g: (g.env_id, _MODEL_ORDER.get(g.model_type, 9), order.get(g.target, 2), g.target))
    return groups


def _pm(mean: float, sem: float, digits: int = 1) -> str:
    return f"{mean:.{digits}f} ± {sem:.{digits}f}"


def _scaled(env_id: str, it: Iteration, fn) -> str:
    """A normalised seed mean and its s.e. (the normalisation is affine, so the s.e. scales by its slope)."""
    slope = float(fn(env_id, 1.0) - fn(env_id, 0.0))
    return _pm(float(fn(env_id, it.return_mean)), abs(slope) * it.return_sem)


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.0f}%"


def mujoco_tables(groups: Sequence[Group]) -> str:
    """Seed 000 Tables 1 and 2 as markdown: raw returns, then D4RL- and seed-expert-normalised scores."""
    rows = [g for g in groups if get_spec(g.env_id).family == "mujoco"]
    if not rows:
        return ""
    t1 = [
        "### Returns (seed 000, Table 1)",
        "",
        "Maximum over iterations of the seed mean (at step), and the last iteration; ± standard error.",
        "",
        "| Environment | Model | Target | Runs | Max over iterations | Step | Last iteration | Step |",
        "|---|---|---|---|---|---|---|---|",
    ]
    t2 = [
        "### Normalised scores (seed 000, Table 2)",
        "",
        "D4RL-normalised 100·(R − R_random)/(R_expert − R_random) with the D4RL reference returns (primary), "
        "and against seed 000's own expert returns (secondary); ± standard error.",
        "",
        "| Environment | Model | Target | D4RL max | D4RL last | Seed-expert max | Seed-expert last |",
        "|---|---|---|---|---|---|---|",
    ]
    for g in rows:
        best, last = g.best(), g.last()
        name = MODEL_NAMES.get(g.model_type, g.model_type)
        head = f"| {g.env_id} | {name} | {g.target} ({g.target_return:g})"
        t1.append(
            f"{head} | {len(g.runs)} | {_pm(best.return_mean, best.return_sem)} | {best.step} | "
            f"{_pm(last.return_mean, last.return_sem)} | {last.step} |"
        )
        t2.append(
            f"{head} | {_scaled(g.env_id, best, normalized_score)} | {_scaled(g.env_id, last, normalized_score)} | "
            f"{_scaled(g.env_id, best, seed_normalized_score)} | {_scaled(g.env_id, last, seed_normalized_score)} |"
        )
    note = (
        "Gymnasium `-v5` environments differ from D4RL's `-v2` (e.g. Walker2d-v5 foot friction): scores of "
        "policies trained on D4RL data and run on v5 are slightly off-distribution."
    )
    return "\n".join([*t1, "", *t2, "", note, ""])


def fetch_tables(groups: Sequence[Group]) -> str:
    """Seed 001 Tables 1 and 2 as markdown: average return, and success at horizons 50 and 100."""
    rows = [g for g in groups if get_spec(g.env_id).family == "fetch"]
    if not rows:
        return ""
    t1 = [
        "### Average return (seed 001, Table 1)",
        "",
        "Seed mean of the episode return ± standard error, at the best iteration by return and the last one.",
        "",
        "| Environment | Model | Target | Runs | Episodes | Best | Step | Last | Step |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    t2 = [
        "### Success rate (seed 001, Table 2)",
        "",
        "Share of episodes whose achieved goal came within 0.05 of the desired goal at some step before the "
        "horizon, at the best iteration (by success at the longest horizon evaluated) and the last one.",
        "",
        "| Environment | Model | Target | Best: 50 steps | Best: 100 steps | Step | Last: 50 steps | "
        "Last: 100 steps |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for g in rows:
        best, last, best_s = g.best(), g.last(), g.best_success()
        name = MODEL_NAMES.get(g.model_type, g.model_type)
        head = f"| {g.env_id} | {name} | {g.target} ({g.target_return:g})"
        t1.append(
            f"{head} | {len(g.runs)} | {last.n_episodes} | {_pm(best.return_mean, best.return_sem, 2)} | "
            f"{best.step} | {_pm(last.return_mean, last.return_sem, 2)} | {last.step} |"
        )
        t2.append(
            f"{head} | {_pct(best_s.success_rate_50)} | {_pct(best_s.success_rate_100)} | {best_s.step} | "
            f"{_pct(last.success_rate_50)} | {_pct(last.success_rate_100)} |"
        )
    return "\n".join([*t1, "", *t2, ""])


def plot_returns(groups: Sequence[Group], out_png: str | Path, title: str | None = None) -> Path:
    """Mean return against the training step with ± s.e. bands, one line per group (seed 000 Figures 1-2:
    S4DM high, S4DM low, DT, BC). Returns the PNG's path."""
    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    for g in groups:
        steps = [it.step for it in g.iterations]
        mean = np.array([it.return_mean for it in g.iterations])
        sem = np.array([it.return_sem for it in g.iterations])
        (line,) = ax.plot(steps, mean, marker="o", label=f"{g.label} ({len(g.runs)} runs)")
        ax.fill_between(steps, mean - sem, mean + sem, color=line.get_color(), alpha=0.2)
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("episode return (seed mean ± s.e.)")
    ax.set_title(title or "evaluation return")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    return out


def _run_config(run: Path) -> dict:
    return read_json(run / "config.json") if (run / "config.json").is_file() else {}


def write_report(paths: Sequence[str | Path], out_dir: str | Path) -> Path:
    """Write `out_dir/report.md` with the tables and, per environment, `returns_<env>.png` (mean return
    against iteration) and `loss_<env>.png` (training losses of the runs that logged them). Returns the path of
    report.md. Everything is read and checked before anything is written."""
    evaluations = load_evaluations(paths)
    groups = group_evaluations(evaluations)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    lines = [
        "# Evaluation report",
        "",
        f"{len({ev.run for ev in evaluations})} runs, {len(evaluations)} evaluations, from: "
        + ", ".join(f"`{p}`" for p in paths),
        "",
    ]
    for family_tables in (mujoco_tables(groups), fetch_tables(groups)):
        if family_tables:
            lines += [family_tables, ""]
    lines += ["## Figures", ""]
    for env_id in sorted({g.env_id for g in groups}):
        short = get_spec(env_id).short_name
        env_groups = [g for g in groups if g.env_id == env_id]
        png = plot_returns(env_groups, out / f"returns_{short}.png", title=f"{env_id}: evaluation return")
        lines += [f"![{env_id} returns]({png.name})", ""]
        logs, labels = [], []
        for run in sorted({r for g in env_groups for r in g.runs}):
            log = Path(run) / LOG_FILE
            if log.is_file():
                kind = _CONFIG_KINDS.get(_run_config(Path(run)).get("model_type"), "?")
                logs.append(log)
                labels.append(f"{MODEL_NAMES.get(kind, kind)} {Path(run).name}")
        if logs:
            try:
                loss_png = plot_training_curves(logs, out / f"loss_{short}.png", labels=labels, title=env_id)
            except ValueError as exc:  # runs logged no loss: the table still stands
                lines += [f"(no training-loss plot for {env_id}: {exc})", ""]
            else:
                lines += [f"![{env_id} training loss]({loss_png.name})", ""]
    report = out / "report.md"
    report.write_text("\n".join(lines), encoding="utf-8")
    return report
