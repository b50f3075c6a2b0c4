"""Long-horizon credit assignment: S4DM against the Decision Transformer and BC on delayed credit and graph paths.

    python benchmarks/long_horizon.py                       # T = 100, 1000, 10000; 3 seeds; table + plot
    python benchmarks/long_horizon.py --horizons 100 --seeds 0 --quick     # a smoke run in a few minutes
    python benchmarks/long_horizon.py --report-only         # redraw the table and plot from results.jsonl

For each horizon T it records a DelayedCredit-T{T}-v0 dataset with `collect` (the env's behaviour policy,
which answers right about half the time), then trains with `hf_s4dm.training.train` (the real Trainer, as examples/train.py) and
evaluates in the env at target return 1:

    s4dm     S4DM (S4D, fused tokens), trained on whole episodes by FFT convolution, acting with `step` (recurrent)
    s4dm-n256-noln   the same with state size 256 and without layer norms on the embeddings and before the
             blocks (`embed_layer_norm=False, prenorm=False`; see benchmarks/long_horizon_probe.py)
    s4dm-n256-noln-warm   a length curriculum: s4dm-n256-noln trained at T / 10 (its run of the same seed,
             reused when its checkpoint is in runs/), then trained on at T from that checkpoint
             (`hf-s4dm train --init_from`; the timestep embedding grows, the T / 10 run's state
             normalisation is kept); its training time is both stages'
    s4dm-n256-noln-stretch   the same curriculum with the T / 10 model's S4 step sizes Δ divided by 10 at the
             start of the second stage (`--init_time_scale 10`), so its memory spans the 10x longer episode
    dt20     transformers.DecisionTransformerModel with K = 20, acting over a 20-step window
    dtlong   the Decision Transformer with the longest window run here, K = min(T, --dt-long-max)
    bc       the behaviour-cloning MLP on the current state

The DTs train at lr 1e-3; dt20-lr1e-2 and dtlong-lr1e-2 are the same models at S4DM's dense-layer lr 1e-2
(a fairness check, not in the default sweep).

and the same three kinds on GraphShortestPath-v0 (1000 random walks; path length against the random walk
and the true shortest path). Every run is a subprocess, so its peak resident memory is its own; rows go to
`<out>/results.jsonl` as they finish (an interrupted sweep resumes where it stopped), and the sweep ends with
`<out>/README.md` (the tables) and `<out>/long_horizon.png`.

S4DM at T = 10000 trains on whole 10000-step episodes in one FFT convolution (memory O(B·T·H), time
O(B·T·log T·H) per layer) and acts in O(1) per step; the Decision Transformer's attention costs O((3K)²).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

from hf_s4dm.data.long_horizon import DELAYED_CREDIT_EPISODES, behavior_dataset

ROOT = Path(__file__).resolve().parents[1]
MODELS = ("s4dm", "s4dm-n256-noln", "s4dm-n256-noln-warm", "s4dm-n256-noln-stretch", "dt20", "dt20-lr1e-2", "dtlong", "dtlong-lr1e-2", "bc")
DEFAULT_MODELS = ("s4dm", "s4dm-n256-noln", "s4dm-n256-noln-stretch", "dt20", "dtlong", "bc")
GRAPH = "GraphShortestPath-v0"

# Child process: hf_s4dm.training.train's main (what examples/train.py runs), then add the run's wall time and peak memory.
_CHILD = """
import json, resource, sys, time
from hf_s4dm.training import train
argv, out = json.loads(sys.argv[1]), sys.argv[2]
start = time.perf_counter()
metrics = train.main(argv)
json.dump({"metrics": metrics, "wall_s": time.perf_counter() - start,
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}, open(out, "w"))
"""




def dataset_episodes(T: int, args: argparse.Namespace) -> int:
    return DELAYED_CREDIT_EPISODES.get(T, 1000) if not args.quick else 40


# Training steps per horizon, the same for S4DM, DT K = 20 and BC. At T = 1000 with a one-step cue S4DM's
# answer loss sits at the chance floor for ~2500 steps (after 1000 steps: chance), then drops; with the cue shown
# for T / 10 steps it learns within ~450. The windowed DT at K = T is costlier per step (attention over 3T
# tokens) and gets fewer.
# At T = 10000 s4dm-n256-noln was still at chance after 3000 steps with a one-step cue (seeds 0, 1; ~6700 s each
# here), so the default there stays at 1000; pass --max-steps for longer runs. s4dm-n256-noln-stretch gets there
# from the T = 1000 checkpoint in WARM_STEPS (all 3 seeds right on every episode after 300 steps).
S4DM_STEPS = {100: 600, 1000: 3000, 10_000: 1000}
DTLONG_STEPS = {100: 600, 1000: 400}
# s4dm-n256-noln-warm and -stretch: steps at T after the T / 10 stage (which takes S4DM_STEPS[T / 10]).
CURRICULUM = ("s4dm-n256-noln-warm", "s4dm-n256-noln-stretch")
WARM_STEPS = {1000: 300, 10_000: 300}


def warm_source(T: int) -> int | None:
    """The horizon the curriculum's first stage trains at, or None where there is no shorter one."""
    return T // 10 if T // 10 in S4DM_STEPS else None


def train_steps(T: int, model: str, args: argparse.Namespace) -> int:
    if args.quick:
        return 30
    if args.max_steps:
        return args.max_steps
    if model.startswith("dtlong"):
        return DTLONG_STEPS.get(T, 400)
    if model in CURRICULUM:
        return WARM_STEPS.get(T, 300)
    return S4DM_STEPS.get(T, 1000)


def eval_episodes(T: int, model: str, args: argparse.Namespace) -> int:
    if model.startswith("dtlong") and T >= 1000:
        return min(args.eval_episodes, 20)  # T forwards over up to 3000 tokens each
    if T >= 10_000:
        return min(args.eval_episodes, 50)
    return args.eval_episodes


def run_argv(env_id: str, T: int, model: str, seed: int, dataset: str, out: Path, args) -> list[str]:
    """The examples/train.py arguments of one run (hidden 64, 2 layers for every model)."""
    common = [
        "--dataset", dataset, "--output_dir", str(out), "--overwrite_output_dir", "--seed", str(seed),
        "--hidden_size", "64", "--n_layer", "2", "--dropout", "0.0",
        "--eval_strategy", "no", "--save_strategy", "no", "--logging_steps", "50", "--report_to", "none",
        "--eval_episodes", str(eval_episodes(T, model, args)), "--eval_target_returns", str(args.target(env_id)),
        "--max_steps", str(train_steps(T, model, args)), "--lr_scheduler_type", "constant_with_warmup",
        "--warmup_steps", "0.05", "--validation_episodes", "0", "--disable_tqdm", "true",
    ]  # fmt: skip
    if model.startswith("s4dm"):
        raw = model.startswith("s4dm-n256-noln")
        # Whole episodes by FFT convolution; Δ down to 0.1 / T so the slowest channels span the episode.
        # lr 1e-2 for the dense layers (the SSM group stays at 1e-3): at 3e-3 the answer step had not moved
        # off chance after 600 steps at T = 1000.
        return common + [
            "--model_type", "s4dm", "--mode", "diag", "--init", "inv", "--d_state", "256" if raw else "64",
            "--token_layout", "fused",
            "--dt_min", f"{min(1e-3, 0.1 / T):g}", "--context_length", "0", "--eval_context", "recurrent",
            "--per_device_train_batch_size", "16" if T <= 1000 else "8", "--learning_rate", "1e-2",
        ] + (["--embed_layer_norm", "false", "--prenorm", "false"] if raw else [])  # fmt: skip
    if model.startswith(("dt20", "dtlong")):
        base, _, lr = model.partition("-lr")
        K = min(T, args.dt_long_max) if base == "dtlong" else 20
        lr = lr or "1e-3"
        return common + [
            "--model_type", "dt", "--context_length", str(K), "--eval_context", str(K), "--learning_rate", lr,
            "--per_device_train_batch_size", "64" if K <= 20 else "16" if K <= 100 else "8",
        ]  # fmt: skip
    return common + [
        "--model_type", "bc", "--context_length", "20", "--per_device_train_batch_size", "64", "--eval_context",
        "recurrent",
        "--learning_rate", "1e-3",
    ]  # fmt: skip


def _running_elsewhere(run_dir: Path) -> bool:
    """Whether another live sweep process holds `run_dir` (two sweeps may share one results file)."""
    lock = run_dir / "sweep.pid"
    if not lock.is_file():
        return False
    try:
        os.kill(int(lock.read_text()), 0)
    except (ValueError, ProcessLookupError, PermissionError):
        return False
    return int(lock.read_text()) != os.getpid()


def run_one(argv: list[str], out: Path) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    (out / "sweep.pid").write_text(str(os.getpid()))
    result = out / "cost.json"
    env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    with open(out / "train.log", "w") as log:
        proc = subprocess.run(
            [sys.executable, "-c", _CHILD, json.dumps(argv), str(result)],
            stdout=log, stderr=subprocess.STDOUT, env=env, cwd=ROOT,
        )  # fmt: skip
    if proc.returncode != 0:
        tail = (out / "train.log").read_text().splitlines()[-15:]
        raise RuntimeError(f"run in {out} failed (exit {proc.returncode}):\n" + "\n".join(tail))
    return json.loads(result.read_text())


def graph_yardsticks(seeds: list[int]) -> dict[int, dict]:
    """Per evaluation seed: the true shortest path and the random walk's path length (None if it never arrives)."""
    from hf_s4dm.envs import make_env

    env = make_env(GRAPH)
    walk = env.unwrapped.make_behavior_policy(seed=0)
    out = {}
    for seed in seeds:
        obs, info = env.reset(seed=seed)
        walk.reset(seed)
        steps, arrived = 0, False
        while True:
            obs, _, terminated, truncated, step_info = env.step(walk(obs))
            steps += 1
            if terminated or truncated:
                arrived = bool(terminated)
                break
        out[seed] = {"shortest": info["shortest_path"], "walk": steps if arrived else None}
    return out


def graph_metrics(run_dir: Path) -> dict:
    """Mean path length of the model's arriving episodes, against the random walk and the shortest path."""
    records = [json.loads(line) for line in (run_dir / "rollouts.jsonl").read_text().splitlines() if line]
    episodes = records[-1]["episodes"]
    yard = graph_yardsticks([e["seed"] for e in episodes])
    arrived = [e for e in episodes if e["success"]]
    walk = [yard[e["seed"]]["walk"] for e in episodes if yard[e["seed"]]["walk"] is not None]
    return {
        "path_length": float(sum(e["length"] for e in arrived) / len(arrived)) if arrived else math.nan,
        "shortest_path": float(sum(yard[e["seed"]]["shortest"] for e in arrived) / len(arrived))
        if arrived
        else math.nan,
        "walk_success": len(walk) / len(episodes),
        "walk_path_length": float(sum(walk) / len(walk)) if walk else math.nan,
    }


def result_row(env_id: str, T: int, model: str, seed: int, dataset: str, argv: list[str], run_dir: Path,
               cost: dict, wall_s: float) -> dict:
    m = json.loads((run_dir / "final_results.json").read_text())  # the Trainer's final metrics
    return {
        "env_id": env_id, "horizon": T, "model": model, "seed": seed, "dataset": dataset,
        "context": argv[argv.index("--eval_context") + 1],
        "success_rate": m.get("eval_success_rate"), "return_mean": m.get("eval_return_mean"),
        "eval_episodes": m.get("eval_episodes"), "train_steps": int(argv[argv.index("--max_steps") + 1]),
        "train_runtime_s": m.get("train_runtime"),
        "train_samples_per_second": m.get("train_samples_per_second"),
        "peak_rss_mb": cost["peak_rss_mb"], "wall_s": wall_s,
    }  # fmt: skip


def curriculum_flags(model: str, T: int, warm_dir: Path) -> list[str]:
    """examples/train.py flags of a curriculum model's run at T: start from the T / 10 checkpoint `warm_dir`;
    -stretch also divides its S4 step sizes Δ by T / (T / 10)."""
    flags = ["--init_from", str(warm_dir)]
    if model == "s4dm-n256-noln-stretch":
        flags += ["--init_time_scale", str(T // warm_source(T))]
    return flags


def warm_stage(T: int, seed: int, args: argparse.Namespace, results_path: Path, done: set) -> dict:
    """The curriculum's first stage for s4dm-n256-noln-warm or -stretch at T: the s4dm-n256-noln run at T / 10 of this
    seed, reused when runs/ holds its finished checkpoint at the default step count, trained (and recorded in
    results.jsonl, as that model's own row) otherwise. Returns its run folder, steps and training time."""
    from hf_s4dm.envs.delayed_credit import delayed_credit_id

    source = warm_source(T)
    if source is None:
        raise ValueError(f"the curriculum needs a shorter horizon to start from; T={T} has none")
    env_id = delayed_credit_id(source, long_cue=args.long_cue)
    steps = 30 if args.quick else S4DM_STEPS[source]
    run_dir = args.out / "runs" / f"{env_id}-s4dm-n256-noln-s{seed}"
    state = run_dir / "trainer_state.json"
    finished = (
        (run_dir / "model.safetensors").is_file()
        and state.is_file()
        and json.loads(state.read_text()).get("global_step") == steps
    )
    if not finished:
        dataset = behavior_dataset(env_id, dataset_episodes(source, args))
        stage_args = argparse.Namespace(**{**vars(args), "max_steps": steps})
        argv = run_argv(env_id, source, "s4dm-n256-noln", seed, dataset, run_dir, stage_args)
        print(f"warm start for T={T}: training {run_dir.name} first", flush=True)
        t0 = time.perf_counter()
        cost = run_one(argv, run_dir)
        if (env_id, "s4dm-n256-noln", seed, steps) not in done:
            row = result_row(env_id, source, "s4dm-n256-noln", seed, dataset, argv, run_dir, cost,
                             time.perf_counter() - t0)  # fmt: skip
            with open(results_path, "a") as f:
                f.write(json.dumps(row) + "\n")
            done.add((env_id, "s4dm-n256-noln", seed, steps))
    m = json.loads((run_dir / "final_results.json").read_text())
    return {"run_dir": run_dir, "train_steps": steps, "train_runtime_s": m.get("train_runtime")}


def sweep(args: argparse.Namespace) -> None:
    import hf_s4dm  # noqa: F401  (registers the environments)
    from hf_s4dm.envs.delayed_credit import delayed_credit_id

    results_path = args.out / "results.jsonl"
    done = set()
    if results_path.is_file():
        for line in results_path.read_text().splitlines():
            row = json.loads(line)
            done.add((row["env_id"], row["model"], row["seed"], row["train_steps"]))
    tasks = [(delayed_credit_id(T, long_cue=args.long_cue), T) for T in args.horizons]
    if args.graph:
        tasks.append((GRAPH, 20))
    for env_id, T in tasks:
        n_episodes = dataset_episodes(T, args) if env_id != GRAPH else (1000 if not args.quick else 100)
        dataset = behavior_dataset(env_id, n_episodes)
        for model in args.models:
            if env_id == GRAPH and model.startswith("dtlong"):
                continue  # 20-step episodes: dt20 already sees them whole
            if model in CURRICULUM and (env_id == GRAPH or warm_source(T) is None):
                continue  # no shorter horizon to start from
            if model.startswith("dtlong") and T > args.dt_long_max_horizon:
                print(f"skip dtlong at T={T}: see --dt-long-max-horizon", flush=True)
                continue
            seeds = args.seeds
            if model.startswith("dtlong") and T >= 1000:
                seeds = args.seeds[
                    : args.dt_long_seeds
                ]  # its training at 3000 tokens is ~20x S4DM's per step
            for seed in seeds:
                if (env_id, model, seed, train_steps(T, model, args)) in done:
                    continue
                run_dir = args.out / "runs" / f"{env_id}-{model}-s{seed}"
                if _running_elsewhere(run_dir):
                    print(f"skip {run_dir.name}: another sweep is running it", flush=True)
                    continue
                argv = run_argv(env_id, T, model, seed, dataset, run_dir, args)
                warm = None
                if model in CURRICULUM:
                    warm = warm_stage(T, seed, args, results_path, done)
                    argv += curriculum_flags(model, T, warm["run_dir"])
                t0 = time.perf_counter()
                cost = run_one(argv, run_dir)
                row = result_row(env_id, T, model, seed, dataset, argv, run_dir, cost, time.perf_counter() - t0)
                if warm is not None:
                    row.update(
                        warm_from=warm["run_dir"].name, warm_train_steps=warm["train_steps"],
                        warm_runtime_s=warm["train_runtime_s"],
                    )  # fmt: skip
                if env_id == GRAPH:
                    row.update(graph_metrics(run_dir))
                with open(results_path, "a") as f:
                    f.write(json.dumps(row) + "\n")
                print(
                    f"{env_id:24s} {model:6s} seed {seed}: success {row['success_rate']:.2f}  "
                    f"train {row['train_runtime_s']:.0f} s  peak {row['peak_rss_mb']:.0f} MB",
                    flush=True,
                )


def report(out: Path) -> None:
    """Tables (mean ± s.d. over seeds) and the success-vs-horizon plot from results.jsonl."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines() if line]
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["env_id"], r["horizon"], r["model"], r["train_steps"]), []).append(r)

    def ms(values: list[float], fmt: str = ".2f") -> str:
        v = np.array([x for x in values if x is not None and not math.isnan(x)], dtype=float)
        if not len(v):
            return "n/a"
        return f"{v.mean():{fmt}} ± {v.std():{fmt}}" if len(v) > 1 else f"{v.mean():{fmt}}"

    lines = [
        "# Long-horizon credit assignment: S4DM, Decision Transformer, BC",
        "",
        "Regenerate: `python benchmarks/long_horizon.py` (this file, `results.jsonl`, `long_horizon.png`).",
        "Mean ± s.d. over seeds; success at target return 1; chance on delayed credit is 1/4.",
        "",
        "## Delayed credit (DelayedCredit-T{T}-v0: cue at t = 0; DelayedCreditLongCue-T{T}-v0: cue for T / 10 steps)",
        "",
        "Peak RSS is the training process's, dataset included (T = 1000: 2M steps, T = 10000: 5M steps).",
        "",
        "| cue | T | model | context | seeds | success rate | train steps | train time (s) | peak RSS (MB) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]

    def order(kv):
        (env_id, T, model, steps), _ = kv
        return ("LongCue" in env_id, T, MODELS.index(model), steps)

    for (env_id, T, model, _), rs in sorted(groups.items(), key=order):
        if env_id == GRAPH:
            continue
        cue = "T / 10 steps" if "LongCue" in env_id else "t = 0"
        steps = str(rs[0]["train_steps"])
        if "warm_train_steps" in rs[0]:  # the curriculum: both stages' steps and time
            steps = f"{rs[0]['warm_train_steps']} at T = {T // 10}, then {steps}"
        times = [r["train_runtime_s"] + r.get("warm_runtime_s", 0.0) for r in rs]
        lines.append(
            f"| {cue} | {T} | {model} | {rs[0]['context']} | {len(rs)} | {ms([r['success_rate'] for r in rs])} | "
            f"{steps} | {ms(times, '.0f')} | {ms([r['peak_rss_mb'] for r in rs], '.0f')} |"
        )
    graph_rows = {k: v for k, v in groups.items() if k[0] == GRAPH}
    if graph_rows:
        lines += [
            "",
            "## Graph shortest path (GraphShortestPath-v0, 20 nodes, edge probability 0.1)",
            "",
            "Path length over the episodes that arrive; the random walk and the true shortest path on the same "
            "start/goal seeds.",
            "",
            "| model | seeds | success | path length | shortest path | random walk success | random walk length |",
            "|---|---|---|---|---|---|---|",
        ]
        for (_, _, model, _), rs in sorted(graph_rows.items(), key=lambda kv: MODELS.index(kv[0][2])):
            lines.append(
                f"| {model} | {len(rs)} | {ms([r['success_rate'] for r in rs])} | "
                f"{ms([r['path_length'] for r in rs])} | {ms([r['shortest_path'] for r in rs])} | "
                f"{ms([r['walk_success'] for r in rs])} | {ms([r['walk_path_length'] for r in rs])} |"
            )
    (out / "README.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))

    fig, ax = plt.subplots(figsize=(8.5, 4))
    for long_cue, style in ((False, "-"), (True, "--")):
        for i, model in enumerate(MODELS):
            # One point per T: the longest training run there (the table keeps every budget).
            longest = {}
            for (e, T, m, steps), rs in groups.items():
                if (
                    m == model
                    and e != GRAPH
                    and ("LongCue" in e) == long_cue
                    and steps >= longest.get(T, (0,))[0]
                ):
                    longest[T] = (steps, rs)
            pts = sorted((T, [r["success_rate"] for r in rs]) for T, (_, rs) in longest.items())
            if not pts:
                continue
            xs = [p[0] for p in pts]
            means = [float(np.mean(p[1])) for p in pts]
            stds = [float(np.std(p[1])) for p in pts]
            label = f"{model} (cue {'T/10 steps' if long_cue else 't = 0'})"
            marker = "s" if long_cue else "o"  # two runs at the same point stay visible: square behind circle
            ax.errorbar(
                xs, means, yerr=stds, marker=marker, ms=9 if long_cue else 5, capsize=3, ls=style, color=f"C{i}",
                label=label, zorder=2 if long_cue else 3,
            )
    ax.axhline(0.25, color="grey", ls="--", lw=1, label="chance")
    ax.axhline(0.5, color="grey", ls=":", lw=1, label="behaviour policy")
    ax.set_xscale("log")
    ax.set_ylim(0, 1.05)
    ax.set_xlabel("horizon T (steps)")
    ax.set_ylabel("success rate (target return 1)")
    ax.set_title("Delayed credit: carrying a cue across T steps")
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    fig.savefig(out / "long_horizon.png", dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--horizons", type=int, nargs="+", default=[100, 1000, 10_000])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--models", nargs="+", default=list(DEFAULT_MODELS), choices=MODELS)
    parser.add_argument("--no-graph", dest="graph", action="store_false", help="skip the graph task")
    parser.add_argument(
        "--long-cue", action="store_true", help="DelayedCreditLongCue-T{T}-v0: the cue shown for T / 10 steps"
    )
    parser.add_argument("--eval-episodes", type=int, default=100)
    parser.add_argument("--max-steps", type=int, default=None, help="training steps (default per horizon)")
    parser.add_argument("--dt-long-max", type=int, default=1000, help="longest DT window K (steps)")
    parser.add_argument(
        "--dt-long-max-horizon", type=int, default=1000,
        help="run dtlong only up to this T (its evaluation costs T forwards of 3K tokens)",
    )  # fmt: skip
    parser.add_argument(
        "--dt-long-seeds", type=int, default=3,
        help="seeds for dtlong at T >= 1000 (the first N of --seeds; each costs ~30 min here)",
    )
    parser.add_argument("--quick", action="store_true", help="tiny datasets and 30 training steps")
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "long_horizon")
    parser.add_argument("--report-only", action="store_true")
    args = parser.parse_args(argv)
    bad = [T for T in args.horizons if T < 2]
    if bad:
        parser.error(f"--horizons must be >= 2, got {bad}")
    if args.eval_episodes < 1:
        parser.error("--eval-episodes must be >= 1")
    args.target = lambda env_id: 0.0 if env_id == GRAPH else 1.0
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.report_only:
        sweep(args)
    if not (args.out / "results.jsonl").is_file():
        parser.error(f"{args.out / 'results.jsonl'} does not exist: run the sweep first")
    report(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
