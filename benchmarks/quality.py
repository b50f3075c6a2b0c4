"""Decision quality on the seeds' own tasks: seed 000's MuJoCo Table 1 and seed 001's Fetch Table 2, rebuilt.

Every run trains one model (S4DM, the stock Decision Transformer or BC) on one reference dataset with one seed
through the real `examples/train.py` and its Trainer, and is rolled out in the real simulator after every
iteration (`--eval-every` optimiser steps) at the high and the low target return. The final checkpoint is then
evaluated again **in a fresh process** with the same episode seeds; the row records both, and whether they
agree episode for episode.

    python benchmarks/quality.py --suite lr        # the learning-rate search (one dataset, one seed)
    python benchmarks/quality.py --suite mujoco    # {hopper, halfcheetah, walker2d} x {medium, medium-replay}
    python benchmarks/quality.py --suite fetch     # {reach, push, pickandplace, slide} x {random, 90-10, expert}
    python benchmarks/quality.py --suite fetch-long  # the expert sets at 3x the optimiser steps (6000)
    python benchmarks/quality.py --report-only     # tables and plots from results.jsonl alone

Resumable: one JSON row per finished run in `results/quality/results.jsonl`; a second invocation skips the
runs that have a row (and the ones another live sweep holds), so a sweep killed at the end of a session
continues where it stopped; `touch results/quality/STOP` ends a sweep at its next run boundary instead (delete
the file to go on). `--jobs 2` runs two trainings at once (1 torch thread each). Runs of a suite go
in the order that fills the tables soonest: seed 0 of every cell first, then seed 1, then seed 2.

Fairness: every model gets the same data, optimiser steps, batch size, evaluation seeds and targets; each
model's learning rate is its best in the `lr` suite (the one with the highest last-iteration return), or
`DEFAULT_LR` before that suite has run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shlex
import subprocess
import sys
import threading
import time
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TRAIN = ROOT / "examples" / "train.py"
OUT = ROOT / "results" / "quality"
MODELS = ("s4dm", "dt", "bc")
MUJOCO = tuple(f"{env}-{kind}" for env in ("hopper", "halfcheetah", "walker2d") for kind in ("medium", "medium-replay"))
FETCH = tuple(
    f"fetch{task}-{kind}" for task in ("reach", "push", "pickandplace", "slide") for kind in ("random", "90-10", "expert")
)
# The expert sets again at three times the fetch suite's optimiser steps (suite fetch-long, session 20): at 2000
# steps S4DM's and DT's held-out losses are still falling, and S4DM fits the expert's phase switches more slowly
# (fetch_failure_probe.py --teacher-forced); every model gets the longer budget, the fetch suite's table stays.
FETCH_EXPERT = ("fetchpush-expert", "fetchslide-expert", "fetchpickandplace-expert", "fetchreach-expert")
LR_DATASET = "hopper-medium"
# Extended upwards while a model's best was the grid's top (session 9: DT 1e-2, then 3e-2 for DT alone).
LR_GRID = (1e-4, 3e-4, 1e-3, 3e-3, 1e-2)
DEFAULT_LR = {"s4dm": 1e-3, "dt": 1e-3, "bc": 1e-3}
# Fetch has its own search (session 14): on PickAndPlace expert, S4DM at the hopper-medium choice 3e-3 fell from
# 92 % success at step 500 to 78 % at 2000, at 1e-3 it rose to 89 %. One Fetch dataset, seed 0, the fetch
# suite's protocol, each model over the grid; the best last-evaluation success within 50 steps (high target,
# then return) goes to every Fetch run.
FETCH_LR_DATASET = "fetchpickandplace-expert"
FETCH_LR_GRID = (3e-4, 1e-3, 3e-3, 1e-2)
FORMER_FETCH_LR = {"s4dm": 3e-3, "dt": 1e-2, "bc": 3e-3}  # the lr suite's choice, used by Fetch until session 14
# The fetch suite's own examples/train.py arguments per model, beyond the model's defaults (session 16). S4DM's
# dropout 0.2 (seed 000's, and its default) stalls its PickAndPlace carries: at lr 1e-3 on fetchpickandplace-expert,
# success within 50 steps at the last evaluation was 89 / 84 % (seeds 0 / 1) at 0.2 and 100 / 92 % at 0.1, the
# dropout DT and BC have (fetch_failure_probe.py, seed 0: carries held 5-10 cm short at 0.2, none at 0.1). A run with these
# arguments carries them in its row ("protocol") and its name; the rows without them are listed as variants.
FETCH_PROTOCOL: dict[str, tuple[str, ...]] = {"s4dm": ("--dropout", "0.1")}

# Episodes per dataset: about 50k-120k steps each, the most this 2-core machine builds and trains on in a
# session (seed 000 used D4RL's 1M medium / 200k-400k medium-replay steps; seed 001 40k Fetch episodes).
EPISODES = {
    "hopper-medium": 200, "hopper-medium-replay": 600,
    "halfcheetah-medium": 100, "halfcheetah-medium-replay": 100,
    "walker2d-medium": 120, "walker2d-medium-replay": 400,
    **{name: 1000 for name in FETCH},
}  # fmt: skip
SUITES = {
    # suite: (datasets, steps, evaluate every, episodes per evaluation, evaluation horizon, seeds)
    "lr": ((LR_DATASET,), 2000, 1000, 10, None, (0,)),
    "mujoco": (MUJOCO, 2000, 500, 10, None, (0, 1, 2)),
    "fetch": (FETCH, 2000, 500, 100, 100, (0, 1, 2)),
    "fetch-long": (FETCH_EXPERT, 6000, 1000, 100, 100, (0, 1, 2)),
    "fetch-lr": ((FETCH_LR_DATASET,), 2000, 500, 100, 100, (0,)),
}
LR_SUITES = {"lr": LR_GRID, "fetch-lr": FETCH_LR_GRID}  # search suite -> its grid
FETCH_SUITES = ("fetch", "fetch-long")  # the suites that take the Fetch rates and FETCH_PROTOCOL
LONGER = {"fetch-long": "fetch"}  # suite -> the suite it repeats at a longer budget (the report sets them side by side)

# The seeds' own numbers. Seed 000 Table 1 (D4RL v2 data, max over iterations of the 3-seed mean) and Table 2
# (% of seed 000's own expert returns, its Table 4); seed 001 Table 2 (DT, best epoch, 100 trials).
SEED000 = {
    "halfcheetah-medium": {"data_max": 5309.38, "data_mean": 4770.33, "s4dm": 5134.56, "dt": 4961.148, "bc": 4437.66,
                           "pct": {"s4dm": 48.2, "dt": 46.6, "bc": 41.6}},
    "hopper-medium": {"data_max": 3222.36, "data_mean": 1422.06, "s4dm": 2438.59, "dt": 1707.403, "bc": 1893.73,
                      "pct": {"s4dm": 69.3, "dt": 48.3, "bc": 53.7}},
    "walker2d-medium": {"data_max": 4226.94, "data_mean": 2852.09, "s4dm": 3787.78, "dt": 3249.886, "bc": 3355.53,
                        "pct": {"s4dm": 77.0, "dt": 66.1, "bc": 68.2}},
    "halfcheetah-medium-replay": {"data_max": 4985.14, "data_mean": 3093.29, "s4dm": 4654.11, "dt": 3873.734,
                                  "bc": -0.95, "pct": {"s4dm": 43.7, "dt": 36.3, "bc": -0.01}},
    "hopper-medium-replay": {"data_max": 3192.93, "data_mean": 467.30, "s4dm": 2686.72, "dt": 1460.075, "bc": 1039.16,
                             "pct": {"s4dm": 76.4, "dt": 41.2, "bc": 29.2}},
    "walker2d-medium-replay": {"data_max": 4132.00, "data_mean": 682.70, "s4dm": 3450.24, "dt": 2402.301,
                               "bc": 1010.17, "pct": {"s4dm": 70.1, "dt": 48.8, "bc": 20.5}},
}  # fmt: skip
SEED001_SUCCESS = {  # task -> {kind: (50 steps, 100 steps)}; the 90/10 Slide cell at 50 steps is blank there
    "reach": {"random": (9, 100), "90-10": (9, 100), "expert": (100, 100)},
    "push": {"random": (14, 13), "90-10": (13, 24), "expert": (55, 73)},
    "pickandplace": {"random": (7, 7), "90-10": (6, 50), "expert": (82, 96)},
    "slide": {"random": (0, 2), "90-10": (None, 3), "expert": (4, 4)},
}
# Issue #17's goals: S4DM >= DT >= BC at the last iteration in 5 of the 6 MuJoCo cells; S4DM at least the data's
# mean return on every medium set; S4DM's success within 50 steps at the last evaluation on Fetch expert data and
# on random Reach (seed 001's DT: 100 / 55 / 82 / 4 % expert, 9 % random Reach).
GOAL_MUJOCO_ORDER = 5
GOALS_FETCH_EXPERT_50 = {"reach": 100, "push": 90, "pickandplace": 95, "slide": 40}
GOAL_FETCH_RANDOM_REACH_50 = 50

_write_lock = threading.Lock()


# ---------------------------------------------------------------------------------------------------- planning
def run_name(suite: str, dataset: str, model: str, seed: int, lr: float, protocol: tuple[str, ...] = (),
             steps: int | None = None) -> str:
    """A search run's name carries its rate; so does a Fetch run at a rate other than the one the fetch suite's
    first runs used (`FORMER_FETCH_LR`, whose names carry none), so that the two never share a name. Protocol
    arguments (`FETCH_PROTOCOL`) end it, flag and value: `--dropout 0.1` -> `-dropout0.1`. A fetch-long run is
    named as the fetch run of its cell with its optimiser steps after it (`-steps6000`)."""
    if suite in LONGER:
        return run_name(LONGER[suite], dataset, model, seed, lr, protocol) + f"-steps{steps or SUITES[suite][1]}"
    former = suite == "fetch" and lr == FORMER_FETCH_LR[model]
    tag = f"-lr{lr:g}" if suite in LR_SUITES or (suite == "fetch" and not former) else ""
    pairs = zip(protocol[::2], protocol[1::2])
    return f"{dataset}-{model}{tag}-s{seed}" + "".join(f"-{flag.lstrip('-')}{value}" for flag, value in pairs)


def protocol_of(suite: str, model: str) -> tuple[str, ...]:
    """The train.py arguments `suite`'s protocol gives `model` beyond its defaults (its variants' runs too)."""
    return FETCH_PROTOCOL.get(model, ()) if suite in FETCH_SUITES else ()


def _protocol(row: dict) -> tuple[str, ...]:
    return tuple(row.get("protocol") or ())


def read_rows(path: Path) -> list[dict]:
    """The rows of `path`, one per run: a later row with the name of an earlier one (two sweeps that both ran it,
    before runs were claimed) is left out with a warning, so that no run counts twice in a mean."""
    if not path.is_file():
        return []
    rows, first_line = [], {}
    for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if line.strip():
            try:
                row = json.loads(line)
            except json.JSONDecodeError as exc:
                raise ValueError(f"{path}, line {i}: not valid JSON ({exc.msg}); fix or delete that line") from exc
            name = row.get("name")
            if name in first_line:
                print(f"warning: {path}, line {i}: a second row for run {name} (first: line {first_line[name]}); "
                      "it is left out, delete it", file=sys.stderr)  # fmt: skip
                continue
            first_line[name] = i
            rows.append(row)
    return rows


def last_return(row: dict, target_index: int = 0) -> float:
    """Mean return of the row's last in-training evaluation at its high target."""
    evs = [e for e in row["evaluations"] if e["target_index"] == target_index]
    last = max(evs, key=lambda e: e["step"])
    return float(np.mean([ep["episode_return"] for ep in last["episodes"]]))


def last_success(row: dict, target_index: int = 0) -> tuple[float, float]:
    """(success within 50 steps, mean return) of the row's last in-training evaluation at its high target."""
    evs = [e for e in row["evaluations"] if e["target_index"] == target_index]
    last = max(evs, key=lambda e: e["step"])
    value = success_within(50)
    return float(np.mean([value(ep, last) for ep in last["episodes"]])), last_return(row, target_index)


def _searches_fetch(row: dict) -> bool:
    """A run of the Fetch search: the fetch-lr suite's, or the fetch suite's own seed-0 run of the search dataset
    (the same protocol and data at the suite's former rate)."""
    return row["suite"] == "fetch-lr" or (
        row["suite"] == "fetch" and row["dataset"] == FETCH_LR_DATASET and row["seed"] == 0 and not _protocol(row)
    )


def learning_rates(rows: list[dict], suite: str = "mujoco") -> dict[str, float]:
    """Each model's learning rate for `suite`: its best in the `lr` suite by last-iteration return (`DEFAULT_LR`
    before it ran); for Fetch, its best in the `fetch-lr` search by last-evaluation success within 50 steps once
    that search has every rate of `FETCH_LR_GRID` for the model (KeyError-free: a model whose search is begun but
    unfinished maps to None, and the fetch suite leaves its runs for later)."""
    lrs: dict[str, float | None] = dict(DEFAULT_LR)
    for model in MODELS:
        searched = [r for r in rows if r["suite"] == "lr" and r["model"] == model]
        if searched:
            lrs[model] = max(searched, key=last_return)["learning_rate"]
    if suite.split("-")[0] == "fetch" and suite != "fetch-lr":
        for model in MODELS:
            if not any(r["suite"] == "fetch-lr" and r["model"] == model for r in rows):
                continue  # no Fetch search for this model: the lr suite's rate, as before it existed
            searched = [r for r in rows if _searches_fetch(r) and r["model"] == model]
            have = {r["learning_rate"] for r in searched}
            lrs[model] = max(searched, key=last_success)["learning_rate"] if have >= set(FETCH_LR_GRID) else None
    return lrs


def run_key(row: dict) -> tuple:
    """What makes two runs the same run: suite, data, model, seed, learning rate, steps, protocol arguments."""
    return (row["suite"], row["dataset"], row["model"], row["seed"], float(row["learning_rate"]), row["max_steps"],
            _protocol(row))  # fmt: skip


def done_keys(rows: list[dict]) -> set[tuple]:
    """The run keys the rows cover. A Fetch search run and the fetch suite's seed-0 run of the search dataset at
    the same rate are one run (`_searches_fetch`), so neither suite trains it twice."""
    keys = set()
    for r in rows:
        keys.add(run_key(r))
        if _searches_fetch(r):
            keys |= {run_key({**r, "suite": s}) for s in ("fetch", "fetch-lr")}
    return keys


def table_rates(rows: list[dict]) -> dict[str, float]:
    """The rate whose Fetch runs the tables show: the Fetch search's choice, or while a model's search is
    unfinished, the lr suite's (the rate its runs so far used)."""
    fetch, before = learning_rates(rows, "fetch"), learning_rates(rows)
    return {m: before[m] if lr is None else lr for m, lr in fetch.items()}


def suite_rows(rows: list[dict], suite: str) -> list[dict]:
    """The rows of `suite`'s tables. For Fetch, each model's runs at its chosen Fetch rate only (runs at a former
    rate are listed with the variants), and the search's run of the search dataset stands in for the suite's
    seed-0 run where the suite has none at that rate."""
    if suite not in FETCH_SUITES:
        return [r for r in rows if r["suite"] == suite]
    lrs = table_rates(rows)
    if suite != "fetch":
        return [r for r in rows if r["suite"] == suite and not _former(r, lrs)]
    chosen = [r for r in rows if r["suite"] == "fetch" and not _former(r, lrs)]
    have = {run_key(r) for r in chosen}
    stand_ins = [{**r, "suite": "fetch"} for r in rows
                 if r["suite"] == "fetch-lr" and not _former({**r, "suite": "fetch"}, lrs)
                 and run_key({**r, "suite": "fetch"}) not in have]  # fmt: skip
    return chosen + stand_ins


def _former(row: dict, lrs: dict[str, float]) -> str | None:
    """Why a fetch-suite row is not one of its tables' runs (a former rate or former protocol arguments), or None."""
    why = []
    if row["learning_rate"] != lrs[row["model"]]:
        why.append(f"former Fetch lr (now {lrs[row['model']]:g})")
    now = protocol_of("fetch", row["model"])
    if _protocol(row) != now:
        was = " ".join(_protocol(row)) or "none"
        why.append(f"former Fetch arguments ({was}; now {' '.join(now) or 'none'})")
    return "; ".join(why) or None


def plan(args: argparse.Namespace, rows: list[dict]) -> list[dict]:
    """The runs of the chosen suite, seed-major, each a dict of what `train_argv` needs."""
    datasets, steps, every, episodes, horizon, seeds = SUITES[args.suite]
    datasets = args.datasets or datasets
    seeds = args.seeds if args.seeds is not None else seeds
    steps = args.max_steps or steps
    every = args.eval_every or every
    episodes = args.eval_episodes or episodes
    lrs = learning_rates(rows, args.suite)
    runs = []
    for seed in seeds:
        for dataset in datasets:
            for model in args.models:
                grid = args.learning_rates or LR_SUITES.get(args.suite) or (lrs[model],)
                if grid == (None,):
                    continue  # its Fetch search is unfinished (`learning_rates`); `sweep` says so
                protocol = protocol_of(args.suite, model)
                for lr in grid:
                    name = run_name(args.suite, dataset, model, seed, lr, protocol, steps) + (
                        f"-{args.variant}" if args.variant else ""
                    )
                    runs.append(
                        dict(suite=f"{args.suite}-{args.variant}" if args.variant else args.suite, dataset=dataset, model=model, seed=seed, learning_rate=lr,
                             max_steps=steps, eval_every=every, eval_episodes=episodes, eval_horizon=horizon,
                             size=args.size or EPISODES[dataset], batch=args.batch_size,
                             extra=shlex.split(args.train_args or ""), protocol=list(protocol),
                             name=name)
                    )  # fmt: skip
    return runs


def train_argv(run: dict, dataset_id: str, out: Path) -> list[str]:
    """examples/train.py arguments: the project's defaults for each model, the run's lr, steps and seed."""
    argv = [
        "--dataset", dataset_id, "--model_type", run["model"], "--output_dir", str(out), "--overwrite_output_dir",
        "--seed", str(run["seed"]), "--learning_rate", f"{run['learning_rate']:g}",
        "--max_steps", str(run["max_steps"]), "--eval_steps", str(run["eval_every"]),
        "--save_strategy", "no", "--per_device_train_batch_size", str(run["batch"]),
        "--eval_episodes", str(run["eval_episodes"]), "--logging_steps", "50", "--disable_tqdm", "true",
        "--report_to", "none",
    ]  # fmt: skip
    if run["eval_horizon"]:
        argv += ["--eval_max_episode_steps", str(run["eval_horizon"])]
    return argv + list(run.get("protocol") or ()) + own_flags(run["extra"], run["model"])


def own_flags(extra: list[str], model: str) -> list[str]:
    """--train-args reach every run, but a flag of one model type (--d_state, --n_head, ...) only that model's
    runs: train.py refuses a flag the model does not use."""
    from hf_s4dm.training.arguments import MODEL_ONLY_FLAGS

    foreign = {f"--{name}" for owner, flags in MODEL_ONLY_FLAGS.items() if owner != model for name in flags}
    out, skip = [], False
    for i, token in enumerate(extra):
        if skip:
            skip = False
            continue
        if token.split("=")[0] in foreign:
            skip = "=" not in token and i + 1 < len(extra) and not extra[i + 1].startswith("--")
            continue
        out.append(token)
    return out


# ---------------------------------------------------------------------------------------------------- running
def ensure_dataset(name: str, size: int) -> tuple[str, dict]:
    """Build (once) the reference dataset; returns its Minari id and its return statistics."""
    from hf_s4dm.data.reference import build_reference_dataset

    ds = build_reference_dataset(name, size=size, progress=False)
    returns = [float(np.sum(ep.rewards)) for ep in ds.iterate_episodes()]
    stats = {
        "episodes": len(returns), "steps": int(ds.total_steps), "return_max": max(returns),
        "return_mean": float(np.mean(returns)), "return_min": min(returns),
    }  # fmt: skip
    return ds.spec.dataset_id, stats


def take_next(todo: list[dict], building: set[tuple[str, int]]) -> dict:
    """Remove and return the next run to train: the first in `todo` whose dataset no other process is building now
    and no other job of this sweep is about to build (`building`). Datasets are built when their first run comes,
    so training starts as soon as the first run's data is there, and two sweeps started together on a fresh machine
    (12 Fetch datasets to build, 5-10 min each) build two datasets at once instead of one waiting on the other.
    When every run left needs a dataset being built, the first run is taken (its build is waited on)."""
    from hf_s4dm.data.reference import reference_dataset_busy

    for i, run in enumerate(todo):
        item = (run["dataset"], run["size"])
        if item not in building and not reference_dataset_busy(*item):
            return todo.pop(i)
    return todo.pop(0)


def stop_file(results: Path) -> Path:
    """`touch` it to end a sweep at its next run boundary: every job finishes the run it has, then takes no other
    (a session's end, without losing a run that is half done). Delete it to go on."""
    return results.parent / "STOP"


def run_all(todo: list[dict], jobs: int, results: Path, runs_dir: Path) -> None:
    """Train `todo` with `jobs` runs at once, in order, except that a run whose dataset is being built elsewhere
    waits for a later one (`take_next`). A failed run does not stop the others; the first failure is raised at
    the end. A `stop_file` ends the sweep at the next run boundary."""
    todo, building, lock, failures = list(todo), set(), threading.Lock(), []
    stop = stop_file(results)

    def worker() -> None:
        while True:
            with lock:
                if not todo:
                    return
                if stop.exists():
                    print(f"{stop} exists: no new run starts ({len(todo)} left); delete it to go on", flush=True)
                    todo.clear()
                    return
                run = take_next(todo, building)
                item = (run["dataset"], run["size"])
                building.add(item)
            try:
                ensure_dataset(*item)  # builds it, opens it, or waits for the process building it
            finally:
                with lock:
                    building.discard(item)
            try:
                run_one(run, results, runs_dir)
            except Exception as exc:  # noqa: BLE001 - reported after the other runs
                print(f"FAILED {run['name']}: {exc}", file=sys.stderr, flush=True)
                failures.append(exc)

    with ThreadPoolExecutor(max_workers=jobs) as pool:
        for fut in [pool.submit(worker) for _ in range(jobs)]:
            fut.result()
    if failures:
        raise RuntimeError(f"{len(failures)} run(s) failed; the first: {failures[0]}") from failures[0]


_FRESH = """
import json, sys
import hf_s4dm
from transformers import AutoModel
from hf_s4dm.evaluation import evaluate
run, episodes, seed, horizon = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
model = AutoModel.from_pretrained(run)
result = evaluate(model, n_episodes=episodes, target_return=model.config.target_returns[0], seed=seed,
                  max_episode_steps=int(horizon) if horizon != "none" else None, progress=False)
print(json.dumps([e.episode_return for e in result.episodes]))
"""


def _running_elsewhere(run_dir: Path) -> bool:
    lock = run_dir / "sweep.pid"
    if not lock.is_file():
        return False
    try:
        pid = int(lock.read_text())
        os.kill(pid, 0)
    except (ValueError, ProcessLookupError, PermissionError):
        return False
    return pid != os.getpid()


def _claim(run: dict, results: Path, out: Path) -> str | None:
    """Take the run for this process, or say why not. Under a file lock, so two sweeps into the same results
    never both take a run: the rows are read again (another sweep may have finished the run since this one
    planned), then the live claim (`sweep.pid` of a running process) is checked and written."""
    from filelock import FileLock

    with FileLock(f"{results}.lock"):
        if run["name"] in {r["name"] for r in read_rows(results)}:
            return "its row has landed since this sweep planned"
        if _running_elsewhere(out):
            return "another sweep runs it"
        out.mkdir(parents=True, exist_ok=True)
        (out / "sweep.pid").write_text(str(os.getpid()))
    return None


def run_one(run: dict, results: Path, runs_dir: Path) -> dict | None:
    """Train, read the in-training evaluations, re-evaluate the final checkpoint in a fresh process; one row."""
    out = runs_dir / run["name"]
    why = _claim(run, results, out)
    if why:
        print(f"skip {run['name']}: {why}", flush=True)
        return None
    dataset_id, data = ensure_dataset(run["dataset"], run["size"])
    argv = train_argv(run, dataset_id, out)
    env = dict(os.environ, OMP_NUM_THREADS="1", HF_HUB_OFFLINE="1")
    code, start = _code_version(), time.perf_counter()
    with open(out / "train.log", "w") as log:
        proc = subprocess.run([sys.executable, str(TRAIN), *argv], stdout=log, stderr=subprocess.STDOUT, env=env,
                              cwd=ROOT)  # fmt: skip
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        tail = "\n".join((out / "train.log").read_text().splitlines()[-15:])
        raise RuntimeError(f"{run['name']} failed (exit {proc.returncode}), {out / 'train.log'}:\n{tail}")
    config = json.loads((out / "config.json").read_text())
    targets = [float(t) for t in config["target_returns"]]
    evaluations = []
    for line in (out / "rollouts.jsonl").read_text().splitlines():
        rec = json.loads(line)
        evaluations.append({
            "step": rec["step"], "target_return": rec["target_return"], "context": rec.get("context"),
            "target_index": targets.index(float(rec["target_return"])), "max_episode_steps": rec["max_episode_steps"],
            "episodes": [{k: e[k] for k in ("seed", "episode_return", "length", "success", "first_success_step",
                                             "fault")} for e in rec["episodes"]],
        })  # fmt: skip
    fresh = subprocess.run(
        [sys.executable, "-c", _FRESH, str(out), str(run["eval_episodes"]), str(10_000), str(run["eval_horizon"] or "none")],
        capture_output=True, text=True, env=env, cwd=ROOT,
    )  # fmt: skip
    if fresh.returncode != 0:
        raise RuntimeError(f"{run['name']}: fresh-process evaluation failed:\n{fresh.stderr[-2000:]}")
    fresh_returns = json.loads(fresh.stdout.splitlines()[-1])
    last_high = max((e for e in evaluations if e["target_index"] == 0), key=lambda e: e["step"])
    in_process = [e["episode_return"] for e in last_high["episodes"]]
    row = {
        **{k: run[k] for k in ("name", "suite", "dataset", "model", "seed", "learning_rate", "max_steps",
                               "eval_every", "eval_episodes", "eval_horizon", "batch")},
        "env_id": config["env_id"], "dataset_id": dataset_id, "data": data, "targets": targets,
        "n_parameters": _n_parameters(out), "wall_s": round(wall, 1),
        "machine": f"{platform.node()} {os.cpu_count()} cpus", "argv": argv, "code": code,
        "extra": run["extra"], "protocol": run["protocol"], "evaluations": evaluations,
        "fresh_check": {"step": last_high["step"], "returns": fresh_returns,
                        "equal": [round(x, 6) for x in fresh_returns] == [round(x, 6) for x in in_process]},
    }  # fmt: skip
    from filelock import FileLock

    with _write_lock, FileLock(f"{results}.lock"), open(results, "a", encoding="utf-8") as f:
        f.write(json.dumps(row) + "\n")
    (out / "sweep.pid").unlink(missing_ok=True)
    print(f"done {run['name']}: last return {last_return(row):.1f} in {wall:.0f} s, fresh-process check "
          f"{'equal' if row['fresh_check']['equal'] else 'DIFFERS'}", flush=True)  # fmt: skip
    return row


def _code_version() -> str:
    """The commit the run's code came from, with "+dirty" when hf_s4dm/, examples/ or benchmarks/ had changes."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT,
                              check=True).stdout.strip()  # fmt: skip
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "hf_s4dm", "examples", "benchmarks"],
                               capture_output=True, text=True, cwd=ROOT, check=True).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return "unknown (not a git checkout)"
    return head + ("+dirty" if dirty else "")


def _n_parameters(run_dir: Path) -> int:
    from safetensors import safe_open

    with safe_open(run_dir / "model.safetensors", "pt") as f:
        return int(sum(math.prod(f.get_slice(k).get_shape()) for k in f.keys()))


def sweep(args: argparse.Namespace) -> None:
    results = args.out / "results.jsonl"
    rows = read_rows(results)
    done = done_keys(rows)
    todo = [r for r in plan(args, rows) if run_key(r) not in done]
    print(f"{args.suite}: {len(todo)} runs to go ({len(rows)} rows in {results})", flush=True)
    waiting = [m for m, lr in learning_rates(rows, args.suite).items() if lr is None and m in args.models]
    if waiting and not args.learning_rates:
        print(f"{args.suite}: no runs of {', '.join(waiting)} yet: the Fetch learning-rate search is unfinished "
              f"for them; run python benchmarks/quality.py --suite fetch-lr first", flush=True)  # fmt: skip
    if args.dry_run:
        for r in todo:
            print(r["name"], f"lr {r['learning_rate']:g}, {r['max_steps']} steps, {r['size']} episodes")
        return
    args.out.mkdir(parents=True, exist_ok=True)
    run_all(todo, args.jobs, results, args.out / "runs")
    report(args.out)


# ---------------------------------------------------------------------------------------------------- report
def _seed_means(rows: list[dict], target_index: int, value) -> dict[int, list[float]]:
    """step -> one value per seed (the seed's mean over its episodes of `value(episode, evaluation)`)."""
    by_step: dict[int, list[float]] = defaultdict(list)
    for row in rows:
        for ev in row["evaluations"]:
            if ev["target_index"] == target_index:
                by_step[ev["step"]].append(float(np.mean([value(ep, ev) for ep in ev["episodes"]])))
    return dict(sorted(by_step.items()))


def _mean_se(values: list[float]) -> tuple[float, float]:
    v = np.asarray(values, dtype=np.float64)
    return float(v.mean()), (float(v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else float("nan"))


def curve(rows: list[dict], target_index: int = 0, value=None) -> list[tuple[int, float, float, int]]:
    """(step, seed mean, s.e. over seeds, seeds) per iteration; steps where not every seed evaluated are left out."""
    value = value or (lambda ep, ev: ep["episode_return"])
    n = len(rows)
    return [(s, *_mean_se(v), len(v)) for s, v in _seed_means(rows, target_index, value).items() if len(v) == n]


def success_within(horizon: int):
    def value(ep: dict, ev: dict) -> float:
        first = ep.get("first_success_step")
        return float(first is not None and first < horizon)

    return value


def _cell(points, fn=None, digits=1, pct=False) -> tuple[str, str]:
    """'max (step)' and 'last' cells from a curve: mean ± s.e. over seeds."""
    if not points:
        return "—", "—"
    fn = fn or (lambda x: x)
    scale = 100 if pct else 1

    def fmt(p):
        mean, se = fn(p[1]) * scale, abs(fn(p[1] + (0 if math.isnan(p[2]) else p[2])) - fn(p[1])) * scale
        return f"{mean:.{digits}f}" + ("" if math.isnan(p[2]) else f" ± {se:.{digits}f}")

    best = max(points, key=lambda p: p[1])
    return f"{fmt(best)} ({best[0]})", fmt(points[-1])


def _group(rows: list[dict], suite: str) -> dict[tuple[str, str], list[dict]]:
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in suite_rows(rows, suite):
        groups[(r["dataset"], r["model"])].append(r)
    return groups


def mujoco_section(rows: list[dict], out: Path) -> list[str]:
    from hf_s4dm.envs.specs import normalized_score, seed_normalized_score

    groups = _group(rows, "mujoco")
    if not groups:
        return []
    lines = [
        "## MuJoCo (seed 000 Table 1 layout)",
        "",
        "Ours: rebuilt `-v5` data (sizes below), high target, 10 episodes per iteration, mean ± s.e. over seeds; "
        "**max** over iterations of the seed mean (its step) and the **last** iteration. Seed 000: D4RL `-v2` "
        "data (1M medium / 200k-400k medium-replay steps), max over iterations of its 3-seed mean, no s.e.",
        "",
        "| Dataset | Env | Ours: data max / mean | Seed: data max / mean | S4DM max | S4DM last | DT max | DT last "
        "| BC max | BC last | Seeds | Seed S4DM | Seed DT | Seed BC |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    norm = [
        "",
        "### Normalised scores (seed 000 Table 2 layout)",
        "",
        "D4RL-normalised (primary; D4RL's random/expert returns), last iteration, and seed-expert-normalised "
        "(seed 000's Table 4 experts; the seed's own %), max over iterations.",
        "",
        "| Dataset | Env | S4DM D4RL last | DT D4RL last | BC D4RL last | S4DM %expert max | DT %expert max "
        "| BC %expert max | Seed S4DM % | Seed DT % | Seed BC % |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for dataset in MUJOCO:
        models = {m: groups.get((dataset, m), []) for m in MODELS}
        if not any(models.values()):
            continue
        any_row = next(r for rs in models.values() for r in rs)
        env, data, seed = any_row["env_id"], any_row["data"], SEED000[dataset]
        cells, ncells, pcells, seeds = [], [], [], []
        for m in MODELS:
            points = curve(models[m])
            cells += list(_cell(points))
            ncells.append(_cell(points, lambda x, e=env: normalized_score(e, x))[1])
            pcells.append(_cell(points, lambda x, e=env: seed_normalized_score(e, x))[0])
            seeds.append(str(len(models[m])))
        lines.append(
            f"| {dataset.split('-', 1)[1]} | {env} | {data['return_max']:.0f} / {data['return_mean']:.0f} "
            f"({data['episodes']} ep, {data['steps'] // 1000}k steps) | {seed['data_max']:.0f} / {seed['data_mean']:.0f} | "
            + " | ".join(cells) + f" | {'/'.join(seeds)} | {seed['s4dm']:.0f} | {seed['dt']:.0f} | {seed['bc']:.0f} |"
        )
        norm.append(
            f"| {dataset.split('-', 1)[1]} | {env} | " + " | ".join(ncells + pcells)
            + f" | {seed['pct']['s4dm']} | {seed['pct']['dt']} | {seed['pct']['bc']} |"
        )
        _plot(models, out / f"returns_{dataset}.png", f"{env} {dataset.split('-', 1)[1]}: return (high target)",
              "episode return (mean ± s.e. over seeds)", data["return_mean"])  # fmt: skip
    figures = ["", "Return against iteration, one PNG per dataset (band: ± s.e. over seeds; dotted: data mean):", ""]
    figures += [f"![{d}](returns_{d}.png)" for d in MUJOCO if (out / f"returns_{d}.png").is_file()]
    return lines + norm + figures + [""]


def _last(rows: list[dict], value=None) -> tuple[float, int] | None:
    """(seed mean at the last iteration every seed evaluated, seeds), high target; None without rows."""
    points = curve(rows, value=value)
    return (points[-1][1], points[-1][3]) if points else None


def goals_section(rows: list[dict]) -> list[str]:
    """Issue #17's goals, each cell and its verdict recomputed from the rows (last iteration, high target, mean
    over seeds): the section a reader looks at first."""
    mujoco, fetch, long = _group(rows, "mujoco"), _group(rows, "fetch"), _group(rows, "fetch-long")
    if not mujoco and not fetch and not long:
        return []

    def seeds(n: int) -> str:
        return f"{n} seed{'s' if n > 1 else ''}"

    lines = [
        "## Goals (issue #17)",
        "",
        "Last iteration, high target, mean over seeds; every cell is recomputed from `results.jsonl` with the "
        "tables below. A goal whose cells are not all measured yet says so.",
        "",
        "| goal | measured | met |",
        "|---|---|---|",
    ]
    # S4DM >= DT >= BC in GOAL_MUJOCO_ORDER of the six MuJoCo cells
    cells, held, missing = [], 0, 0
    for dataset in MUJOCO:
        last = {m: _last(mujoco.get((dataset, m), [])) for m in MODELS}
        if any(v is None for v in last.values()):
            missing += 1
            continue
        s, d, b = (last[m][0] for m in MODELS)
        ok = s >= d >= b
        held += ok
        why = "" if ok else (" (S4DM < DT)" if s < d else " (DT < BC)")
        cells.append(f"{dataset} {round(s)} / {round(d)} / {round(b)}{why}")
    if cells:
        verdict = ("yes" if held >= GOAL_MUJOCO_ORDER else
                   "no" if held + missing < GOAL_MUJOCO_ORDER else "not yet measured")  # fmt: skip
        lines.append(f"| S4DM ≥ DT ≥ BC in ≥ {GOAL_MUJOCO_ORDER} of {len(MUJOCO)} MuJoCo cells (S4DM / DT / BC) | "
                     f"holds in {held} of {len(cells)}: " + "; ".join(cells) + f" | {verdict} |")  # fmt: skip
    # S4DM >= the data's mean return on every medium set
    cells, ok_all, missing = [], True, 0
    for dataset in (d for d in MUJOCO if d.endswith("-medium")):
        rs = mujoco.get((dataset, "s4dm"), [])
        last = _last(rs)
        if last is None:
            missing += 1
            continue
        mean = rs[0]["data"]["return_mean"]
        ok_all &= last[0] >= mean
        cells.append(f"{dataset} {round(last[0])} against {round(mean)}")
    if cells:
        verdict = "no" if not ok_all else ("yes" if not missing else "not yet measured")
        lines.append("| S4DM ≥ the data's mean return on every medium set | " + "; ".join(cells) + f" | {verdict} |")
    # Fetch: S4DM's success within 50 steps
    asks = [(f"fetch{t}-expert", g) for t, g in GOALS_FETCH_EXPERT_50.items()]
    asks.append(("fetchreach-random", GOAL_FETCH_RANDOM_REACH_50))
    budgets = [(fetch, "")] + [(long, f", {SUITES['fetch-long'][1]} steps")] * bool(long)
    for dataset, goal in asks:
        for groups, at in budgets:
            if at and dataset not in SUITES["fetch-long"][0]:
                continue
            last = _last(groups.get((dataset, "s4dm"), []), value=success_within(50))
            cell = "—" if last is None else f"{100 * last[0]:.0f} % ({seeds(last[1])})"
            verdict = "not yet measured" if last is None else ("yes" if 100 * last[0] >= goal else "no")
            lines.append(f"| {dataset}{at}: S4DM success within 50 steps ≥ {goal} % | {cell} | {verdict} |")
    return lines + [""]


def _rates(rows: list[dict]) -> str:
    fetch, shown = learning_rates(rows, "fetch"), table_rates(rows)
    searched = {r["model"] for r in rows if r["suite"] == "fetch-lr"}
    parts = []
    for m in MODELS:
        if m not in searched:
            parts.append(f"{m} {shown[m]:g} (the lr suite's, {LR_DATASET})")
        elif fetch[m] is None:
            parts.append(f"{m} {shown[m]:g} (the lr suite's; its Fetch search is unfinished)")
        else:
            parts.append(f"{m} {shown[m]:g} (the Fetch search's)")
    return ", ".join(parts)


def _protocols() -> str:
    return ", ".join(f"{m} {' '.join(FETCH_PROTOCOL[m])}" for m in MODELS if FETCH_PROTOCOL.get(m)) or "none"


def fetch_section(rows: list[dict], out: Path, suite: str = "fetch") -> list[str]:
    """The seed 001 Table 2 layout for `suite` (fetch, or fetch-long: the expert sets at a longer budget), with one
    success PNG per dataset (`success_DATASET.png`; fetch-long's `success_DATASET_steps6000.png`)."""
    groups = _group(rows, suite)
    if not groups:
        return []
    datasets, steps = SUITES[suite][0], SUITES[suite][1]
    title = ("## Fetch (seed 001 Table 2 layout)" if suite == "fetch" else
             f"## Fetch expert data at {steps} optimiser steps (suite {suite}; seed 001 Table 2 layout)")  # fmt: skip
    png = (lambda d: f"success_{d}.png") if suite == "fetch" else (lambda d: f"success_{d}_steps{steps}.png")
    lines = [
        title,
        "",
        f"{steps} optimiser steps. Success within 0.05 of the goal at some step before 50 / 100 steps over 100 trials, at the best "
        "evaluation (by 50-step success) and the last; mean over seeds; high target, and the last evaluation at "
        "the low target (twice as far from 0) beside it, as seed 000 shows both. \"At the goal at the end\": within "
        "0.05 at the trial's last (100th) step, gymnasium-robotics' `is_success` there, the usual HER-style "
        "measure; a policy that passes through the goal counts for the seed's measure but not for this one. "
        "Seed 001: its DT, best epoch. "
        f"Learning rates: {_rates(rows)}. Arguments beyond each model's defaults: {_protocols()}.",
        "",
        "| Task | Data | Model | Seeds | 50 steps best | 50 steps last | 50 steps last, low target | 100 steps best | "
        "100 steps last | At the goal at the end, last | Average return last | Data mean return | Seed 001 DT 50 / 100 |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for dataset in (d for d in FETCH if d in datasets):
        task, kind = dataset[len("fetch"):].split("-", 1)
        present = [m for m in MODELS if groups.get((dataset, m))]
        for m in present:
            rs = groups[(dataset, m)]
            s50, s100 = curve(rs, value=success_within(50)), curve(rs, value=success_within(100))
            ret = curve(rs)
            b50, l50 = _cell(s50, digits=0, pct=True)
            low50 = _cell(curve(rs, target_index=1, value=success_within(50)), digits=0, pct=True)[1]
            b100, l100 = _cell(s100, digits=0, pct=True)
            held = _cell(curve(rs, value=lambda ep, ev: float(bool(ep.get("success")))), digits=0, pct=True)[1]
            seed = SEED001_SUCCESS[task][kind]
            # the seed's DT beside our DT, or beside the first model of the cell while our DT has no row
            shown = "dt" if "dt" in present else present[0]
            seed_cell = f"{'—' if seed[0] is None else seed[0]}% / {seed[1]}%" if m == shown else ""
            lines.append(
                f"| {task} | {kind} | {m.upper() if m != 's4dm' else 'S4DM'} | {len(rs)} | {b50} | {l50} | {low50} | {b100} | "
                f"{l100} | {held} | {_cell(ret, digits=2)[1]} | {rs[0]['data']['return_mean']:.2f} | {seed_cell} |"
            )
        models = {m: groups.get((dataset, m), []) for m in MODELS}
        if any(models.values()):
            _plot(models, out / png(dataset), f"{dataset}: success within 50 steps ({steps} steps)",
                  "success rate (mean ± s.e. over seeds)", None, value=success_within(50))  # fmt: skip
    figures = ["", "Success (50 steps) against evaluation, one PNG per task and dataset:", ""]
    figures += [f"![{d}]({png(d)})" for d in FETCH if d in datasets and (out / png(d)).is_file()]
    return lines + figures + [""]


def start_target_section(out: Path) -> list[str]:
    """Fetch final checkpoints at the constant high target and at per-start targets (`StartTargets`), on the same
    100 fresh trials: the rows `benchmarks/quality_recheck.py RUN [--target start]` wrote to recheck.jsonl."""
    rows = {r["name"]: r for r in read_rows(out / "recheck.jsonl")}
    pairs = {}
    for r in rows.values():
        if "success" in r and isinstance(r["target"], str) and r["target"].startswith("start"):
            const = rows.get(r["name"].split("-tstart")[0])
            if const is not None:
                pairs[r["run"]] = (const, r)
    if not pairs:
        return []
    lines = [
        "### Per-start return targets (final checkpoints, 100 fresh trials)",
        "",
        "In Fetch the return an episode can earn is set by its start (push expert data: returns against the first "
        "goal distance, correlation −0.97), so one constant target asks far starts for more than any expert earned "
        "from there. `StartTargets` asks each episode for the 0.9 quantile of the returns its run's data earned from "
        "the 50 nearest starts. `python benchmarks/quality_recheck.py RUN` and `... RUN --target start`, seeds "
        "20000+ (new episodes), success within 0.05 in 50 steps; rows in `recheck.jsonl`, not `results.jsonl`.",
        "",
        "| Task | Data | Model | constant high target | per-start target | mean per-start target | return: constant "
        "/ per-start |",
        "|---|---|---|---:|---:|---:|---|",
    ]
    for dataset in FETCH:
        task, kind = dataset[len("fetch"):].split("-", 1)
        for m in MODELS:
            got = [v for k, v in pairs.items() if k.startswith(f"{dataset}-{m}-s")]
            for const, start in got:
                lines.append(
                    f"| {task} | {kind} | {m.upper() if m != 's4dm' else 'S4DM'} | {100 * np.mean(const['success']):.0f} % "
                    f"({const['target']:g}) | {100 * np.mean(start['success']):.0f} % | "
                    f"{np.mean(start['episode_targets']):.2f} | {np.mean(const['returns']):.2f} / "
                    f"{np.mean(start['returns']):.2f} |"
                )
    return lines + [""]


def lr_section(rows: list[dict]) -> list[str]:
    searched = [r for r in rows if r["suite"] == "lr"]
    if not searched:
        return []
    chosen = learning_rates(rows)
    grid = sorted({r["learning_rate"] for r in searched})
    lines = [
        f"## Learning-rate search ({LR_DATASET}, seed 0)",
        "",
        "Last-iteration return at the high target (10 episodes); each model's best goes to the sweep.",
        "",
        "| Model | " + " | ".join(f"lr {lr:g}" for lr in grid) + " | chosen |",
        "|---|" + "---|" * (len(grid) + 1),
    ]
    for m in MODELS:
        by_lr = {r["learning_rate"]: last_return(r) for r in searched if r["model"] == m}
        if by_lr:
            cells = [f"{by_lr[lr]:.0f}" if lr in by_lr else "—" for lr in grid]
            lines.append(f"| {m} | " + " | ".join(cells) + f" | {chosen[m]:g} |")
    return lines + [""] + fetch_lr_section(rows)


def fetch_lr_section(rows: list[dict]) -> list[str]:
    if not any(r["suite"] == "fetch-lr" for r in rows):
        return []
    chosen = learning_rates(rows, "fetch")
    searched = [r for r in rows if _searches_fetch(r)]
    lines = [
        f"## Fetch learning-rate search ({FETCH_LR_DATASET}, seed 0)",
        "",
        "The fetch suite's protocol (2000 steps, 100 trials at each evaluation). Cells: success within 50 steps at the "
        "last evaluation, high target (its mean return); the fetch suite's own seed-0 run of this dataset counts at "
        "its rate. Each model's best (success, then return) goes to every Fetch run once its row is complete.",
        "",
        "| Model | " + " | ".join(f"lr {lr:g}" for lr in FETCH_LR_GRID) + " | chosen |",
        "|---|" + "---|" * (len(FETCH_LR_GRID) + 1),
    ]
    for m in MODELS:
        by_lr = {r["learning_rate"]: last_success(r) for r in searched if r["model"] == m}
        if by_lr:
            cells = [f"{100 * by_lr[lr][0]:.0f} % ({by_lr[lr][1]:.2f})" if lr in by_lr else "—" for lr in FETCH_LR_GRID]
            pick = f"{chosen[m]:g}" if set(by_lr) >= set(FETCH_LR_GRID) else "unfinished"
            lines.append(f"| {m} | " + " | ".join(cells) + f" | {pick} |")
    return lines + [""]


def base_suite(suite: str) -> str | None:
    """The suite a variant's suite (SUITE-TAG) belongs to; None for a suite of its own."""
    bases = [b for b in SUITES if suite != b and suite.startswith(b + "-")]
    return max(bases, key=len) if bases else None  # fetch-lr-TAG is a fetch-lr variant, not a fetch one


def variant_means(rows: list[dict]) -> list[str]:
    """Each variant with 2 or more seeds beside its suite's runs of the same dataset, model, budget and seeds:
    the max over iterations of the seed mean (its step) and the last iteration, mean ± s.e. over seeds, high
    target; MuJoCo also D4RL-normalised. This is the test a variant passes before it becomes a default."""
    from hf_s4dm.envs.specs import normalized_score

    groups: dict[tuple[str, str, str], list[dict]] = defaultdict(list)
    for r in rows:
        if r["suite"] not in SUITES and base_suite(r["suite"]) is not None:
            groups[(r["suite"], r["dataset"], r["model"])].append(r)
    out = []
    for (suite, dataset, model), runs in sorted(groups.items()):
        seeds = sorted(r["seed"] for r in runs)
        base = [s for s in suite_rows(rows, base_suite(suite)) if s["dataset"] == dataset and s["model"] == model
                and s["seed"] in seeds and s["max_steps"] == runs[0]["max_steps"]]  # fmt: skip
        if len(seeds) < 2 or sorted(s["seed"] for s in base) != seeds:
            continue
        fetch = dataset.startswith("fetch")
        value = success_within(50) if fetch else None
        cells = []
        for rs in (runs, base):
            points = curve(rs, value=value)
            best, last = _cell(points, digits=0, pct=fetch)
            norm = "" if fetch else f" ({_cell(points, lambda x, e=rs[0]['env_id']: normalized_score(e, x))[1]})"
            cells.append(f"{best} | {last}{norm}")
        extra = " ".join(runs[0].get("extra") or [])
        lrs = f"{runs[0]['learning_rate']:g} / {base[0]['learning_rate']:g}"
        out.append(f"| {suite} | {dataset} | {model.upper() if model != 's4dm' else 'S4DM'} | {extra} | {lrs} | "
                   f"{', '.join(map(str, seeds))} | {cells[0]} | {cells[1]} |")
    if not out:
        return []
    head = ["", "Variants against their suite at the same budget and seeds (high target, mean ± s.e. over seeds; "
            "MuJoCo: return, D4RL-normalised Last in brackets; Fetch: success within 50 steps):", "",
            "| variant | data | model | arguments | lr: variant / suite | seeds | variant max (step) | variant last | "
            "suite max (step) | suite last |", "|---|---|---|---|---|---|---:|---:|---:|---:|"]  # fmt: skip
    return head + out


def variants_section(rows: list[dict]) -> list[str]:
    """Runs made with `--variant` (a suite's runs with other train.py arguments), and Fetch runs at a rate the
    Fetch search did not choose (the `lr` suite's, before that search): one line each."""
    lrs = table_rates(rows)
    former = [dict(r, note=_former(r, lrs)) for r in rows if r["suite"] == "fetch" and _former(r, lrs)]
    variants = [r for r in rows if r["suite"] not in SUITES] + former
    if not variants:
        return []
    lines = ["## Variants", "", "Runs with other `examples/train.py` arguments than their suite's (`--variant`), and "
             "Fetch runs at a former learning rate; they take no part in the tables above.", "",
             "| run | arguments (a later one wins) | lr | last return (high target) | Fetch: success in 50 steps, each evaluation | wall s |",
             "|---|---|---:|---:|---|---:|"]  # fmt: skip
    for r in variants:
        extra = " ".join(r.get("extra") or []) or r.get("note", "")
        # in the order train.py reads them: the suite's protocol, then the variant's own (the later one wins)
        extra = ", then ".join(x for x in (" ".join(_protocol(r)) if r["suite"] not in SUITES else "", extra) if x)
        fetch = r["name"].startswith("fetch")
        success = (
            " / ".join(f"{100 * v:.0f} %" for _, v, _, _ in curve([r], value=success_within(50))) if fetch else "—"
        )
        ret = f"{last_return(r):.2f}" if fetch else f"{last_return(r):.0f}"
        lines.append(f"| {r['name']} | {extra} | {r['learning_rate']:g} | {ret} | {success} | {r['wall_s']:.0f} |")
    return lines + variant_means(rows) + [""]


def budget_section(rows: list[dict], out: Path) -> list[str]:
    """Variant runs with more optimiser steps than their suite's runs of the same dataset and model (e.g. `--variant
    steps6000 --max-steps 6000`) beside those runs: each model's curve at the suite's budget and at the longer one,
    one table and one PNG (`budget_DATASET.png`) per dataset. Fetch: success within 50 steps; MuJoCo: return."""
    longer: dict[str, dict[str, tuple[list[dict], list[dict]]]] = defaultdict(dict)  # dataset -> model -> (suite, longer)
    for r in rows:
        if r["suite"] in LONGER:
            if r not in suite_rows(rows, r["suite"]):
                continue
            base = LONGER[r["suite"]]
        else:
            base = base_suite(r["suite"])
            if base is None:
                continue
        suite = [s for s in suite_rows(rows, base) if s["dataset"] == r["dataset"] and s["model"] == r["model"]]
        if suite and r["max_steps"] > max(s["max_steps"] for s in suite):
            longer[r["dataset"]].setdefault(r["model"], (suite, []))[1].append(r)
    if not longer:
        return []
    lines = ["## Budget", "",
             "Runs with more optimiser steps (suite fetch-long, and longer-budget variants), beside the suite's runs of "
             "the same dataset and model (its own budget, every seed it has); each evaluation's mean over seeds, high target. The learning-rate schedule "
             "(warm-up over 10 %, then linear decay) stretches with the budget, so the two curves part before the "
             "shorter one ends.", "",
             "| data | model | budget (steps, seeds) | each evaluation: step value | last |", "|---|---|---|---|---:|"]  # fmt: skip
    for dataset, by_model in sorted(longer.items()):
        fetch = dataset.startswith("fetch")
        value = success_within(50) if fetch else None
        fmt = (lambda v: f"{100 * v:.0f} %") if fetch else (lambda v: f"{v:.0f}")
        curves = {}
        for m in MODELS:
            if m not in by_model:
                continue
            suite, runs = by_model[m]
            for rs in (suite, runs):
                points = curve(rs, value=value)
                if not points:
                    continue
                steps = max(r["max_steps"] for r in rs)
                curves[(m, steps)] = points
                each = ", ".join(f"{s}: {fmt(v)}" for s, v, _, _ in points)
                name = m.upper() if m != "s4dm" else "S4DM"
                lines.append(f"| {dataset} | {name} | {steps}, {len(rs)} | {each} | {fmt(points[-1][1])} |")
        _plot_budget(curves, out / f"budget_{dataset}.png", dataset, "success within 50 steps" if fetch else "return")
    lines += ["", *(f"![{d}](budget_{d}.png)" for d in sorted(longer) if (out / f"budget_{d}.png").is_file()), ""]
    return lines


def _plot_budget(curves: dict[tuple[str, int], list], png: Path, dataset: str, ylabel: str) -> None:
    """One line per (model, budget): a model keeps its colour, its suite's (shortest) budget is solid."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    colors, shortest = {}, {}
    for (m, steps), _ in sorted(curves.items(), key=lambda kv: kv[0][1]):
        shortest.setdefault(m, steps)
    for (m, steps), points in curves.items():
        name = m.upper() if m != "s4dm" else "S4DM"
        suite = steps == shortest[m]
        kwargs = {"color": colors[m]} if m in colors else {}
        (line,) = ax.plot([p[0] for p in points], [p[1] for p in points], marker="o" if suite else "s",
                          linestyle="-" if suite else "--", label=f"{name}, {steps} steps", **kwargs)  # fmt: skip
        colors.setdefault(m, line.get_color())
    ax.set_xlabel("optimiser step")
    ax.set_ylabel(ylabel + " (mean over seeds)")
    ax.set_title(f"{dataset}: the suite's budget and a longer one", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)


def checks_section(rows: list[dict]) -> list[str]:
    if not rows:
        return []
    bad = [r["name"] for r in rows if not r["fresh_check"]["equal"]]
    return [
        "## Two ways",
        "",
        f"Each run's final checkpoint was evaluated again in a fresh process with the same episode seeds: "
        f"{len(rows) - len(bad)} of {len(rows)} runs agree with the in-training evaluation episode for episode"
        + (f"; they differ in {', '.join(bad)}." if bad else "."),
        "",
    ]


def _plot(models: dict[str, list[dict]], png: Path, title: str, ylabel: str, hline: float | None, value=None) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 3.8))
    for m, rs in models.items():
        points = curve(rs, value=value) if rs else []
        if not points:
            continue
        steps = [p[0] for p in points]
        mean = np.array([p[1] for p in points])
        se = np.nan_to_num(np.array([p[2] for p in points]))
        (line,) = ax.plot(steps, mean, marker="o", label=f"{m.upper() if m != 's4dm' else 'S4DM'} ({len(rs)} seed{'s' if len(rs) != 1 else ''})")
        ax.fill_between(steps, mean - se, mean + se, color=line.get_color(), alpha=0.2)
    if hline is not None:
        ax.axhline(hline, color="grey", linestyle=":", label="data mean")
    ax.set_xlabel("optimiser step")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)


def report(out: Path) -> Path:
    """results/quality/README.md (goals, plan, tables, checks, session log) and the PNGs, from results.jsonl and
    the hand-written PLAN.md / HISTORY.md."""
    import matplotlib

    matplotlib.use("Agg")
    rows = read_rows(out / "results.jsonl")
    def text(name: str) -> list[str]:  # the hand-written parts: the plan (top) and the session log (bottom)
        path = out / name
        return [path.read_text(encoding="utf-8").strip(), ""] if path.is_file() else []

    lines = ["# Decision quality: seed 000 Table 1 and seed 001 Table 2, rebuilt", ""]
    lines += [f"{len(rows)} runs in `results.jsonl`; every cell below is recomputed from it by "
              "`python benchmarks/quality.py --report-only`. The probes and ablations behind them, each with its "
              "command: [FINDINGS.md](FINDINGS.md).", ""]  # fmt: skip
    lines += goals_section(rows) + text("PLAN.md")
    for section in (lr_section(rows), mujoco_section(rows, out), fetch_section(rows, out), fetch_section(rows, out, "fetch-long"),
                    start_target_section(out), budget_section(rows, out), variants_section(rows), checks_section(rows)):
        lines += section
    lines += text("HISTORY.md")
    path = out / "README.md"
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--suite", choices=tuple(SUITES), default="mujoco")
    p.add_argument("--datasets", nargs="+", help="subset of the suite's datasets")
    p.add_argument("--models", nargs="+", choices=MODELS, default=list(MODELS))
    p.add_argument("--seeds", nargs="+", type=int)
    p.add_argument("--learning-rates", nargs="+", type=float, help="override the searched / default rates")
    p.add_argument("--max-steps", type=int)
    p.add_argument("--eval-every", type=int)
    p.add_argument("--eval-episodes", type=int)
    p.add_argument("--size", type=int, help="episodes per dataset (default: EPISODES)")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--train-args", help="more examples/train.py arguments for every run (one string)")
    p.add_argument("--variant", help="a tag for runs with other --train-args: they go to suite SUITE-TAG, out of "
                   "the tables, and their names end in -TAG")
    p.add_argument("--out", type=Path, default=OUT)
    p.add_argument("--dry-run", action="store_true", help="list the runs still to do")
    p.add_argument("--report-only", action="store_true")
    args = p.parse_args(argv)
    for name in args.datasets or ():
        if name not in SUITES[args.suite][0] and name not in EPISODES:
            p.error(f"--datasets {name}: not a dataset of any suite; choose from {', '.join(EPISODES)}")
    if args.jobs < 1:
        p.error("--jobs must be >= 1")
    if args.report_only:
        print(report(args.out))
        return 0
    sweep(args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
