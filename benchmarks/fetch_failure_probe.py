"""How a Fetch run fails: each trial's outcome class, and how far the run's actions are from the scripted expert's
on the run's own states.

    python benchmarks/fetch_failure_probe.py fetchpickandplace-expert-s4dm-s0 fetchpickandplace-expert-dt-s0 --target -3

Each finished quality-sweep run (`results/quality/runs/NAME`) plays the sweep's evaluation trials (seeds 10000+,
50 steps each, so its success equals the sweep's at that target) one at a time with `DecisionPolicy`. At every step
the project's scripted expert (`hf_s4dm.envs.experts`, the policy that wrote the expert datasets) is asked what it
would do in the same state. That measures the covariate shift a held-out loss cannot see: the loss is taken on
the expert's own states, this on the states the model drives itself into.

Printed per run:
- the outcome of each trial: success, the object never moved, held at the end but short of the goal (a stalled
  carry), moved but not held and short of the goal (for Reach only success / missed);
- the mean |action − expert action| over the position part, on steps where the gripper holds the object (the
  expert's own test: object within 2 cm, fingers closed on it) and on the other steps, for successful and failed trials;
- the ratio of the run's to the expert's position-action size on those holding steps (1 = the expert's speed);
- for the object tasks, where the failed trials left the object (medians): the way it went along the line from its
  start to the goal, as a fraction of that line (1 = at the goal's distance; below 1 short of it, above 1 past
  it), and its distance off that line, in cm. Push and Slide fail without holding; these say whether the object
  stopped short, went past, or went the wrong way;
- for Slide, the launch: the puck's fastest speed in the trial over the speed a free slide from its start needs to
  end at the goal (`launch_velocity`, the scripted expert's own model of the table), medians for successful and
  failed trials (1 = the speed the goal needs; the expert's own trials are near 1);
- with `--teacher-forced`, the same model on the data's own windows (the run's dataset, every 5th start of its last
  100 episodes, the expert's actions as the action history): its mean action, sign-aligned, where the expert's
  position action is saturated (at ±1), also split into steady steps (the expert's previous action was the same
  ±1) and switches (it was not: a phase change, e.g. the start of an approach), and its size over the expert's
  where that is between 0.3 and 1. Near 1 there and short in the trials, the shortfall builds up in closed loop,
  not in what the model fits.
Writes nothing.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.quality import OUT  # noqa: E402

OUTCOMES = (
    "success",
    "never moved the object",
    "held, short of the goal",
    "moved, not held, short",
    "missed",
)
HORIZON = 50  # the Fetch tasks' own episode length: the sweep's "success within 50 steps"


def play(policy, expert, env, seed: int) -> dict:
    """One trial: its outcome and, per step, the position-action error against the expert, the two action sizes
    and whether the gripper held the object."""
    from hf_s4dm.envs.experts import SlideExpert, launch_velocity, split_observation

    obs, _ = env.reset(seed=seed)
    policy.reset()
    has_object = expert.spec.env_id != "FetchReach-v4"
    start = split_observation(obs, expert.spec)
    reward, success, moved, steps, o = None, False, 0.0, [], start
    slide = expert.spec.env_id == "FetchSlide-v4"
    needed = (
        float(
            np.linalg.norm(launch_velocity(start.desired_goal[:2] - start.object_pos[:2], SlideExpert.decel))
        )
        if slide
        else float("nan")
    )
    fastest = 0.0
    for _ in range(HORIZON):
        o = split_observation(obs, expert.spec)
        action = policy.act(obs, reward)
        want = expert.act(o)
        holding = has_object and bool(
            np.linalg.norm(o.object_pos - o.grip_pos) < 0.02 and o.gripper_width < 0.06
        )
        steps.append(
            (
                np.abs(action[:3] - want[:3]).mean(),
                np.abs(action[:3]).mean(),
                np.abs(want[:3]).mean(),
                holding,
            )
        )
        obs, reward, _, _, info = env.step(action)
        success = success or bool(info.get("is_success"))
        o = split_observation(obs, expert.spec)
        if has_object:
            moved = max(moved, float(np.linalg.norm(o.object_pos - start.object_pos)))
            fastest = max(fastest, float(np.linalg.norm(o.object_velp[:2])))
    way = off = float("nan")
    if has_object:  # where the object ended, in the frame of its start -> goal line
        line = start.desired_goal - start.object_pos
        length = float(np.linalg.norm(line))
        went = o.object_pos - start.object_pos
        if length > 1e-6:
            way = float(went @ line) / length**2
            off = float(np.linalg.norm(went - way * line))
    if success:
        outcome = "success"
    elif not has_object:
        outcome = "missed"
    elif moved < 0.01:
        outcome = "never moved the object"
    else:
        outcome = "held, short of the goal" if steps[-1][3] else "moved, not held, short"
    launch = fastest / needed if slide and needed > 1e-9 else float("nan")
    return {
        "outcome": outcome, "steps": np.array(steps, dtype=np.float64), "way": way, "off": off, "launch": launch,
    }  # fmt: skip


def _mean(trials: list[dict], holding: bool, column: int) -> float:
    rows = [t["steps"][t["steps"][:, 3] == holding, column] for t in trials]
    rows = [r for r in rows if len(r)]
    return float(np.concatenate(rows).mean()) if rows else float("nan")


def probe(run: Path, env_id: str, target: float | None, episodes: int, seed: int) -> dict:
    """Play `episodes` trials (seeds `seed`+) of the checkpoint in `run`: the outcome counts, the mean position-action
    error against the expert while holding and otherwise (successful / failed trials) and the holding speed ratio."""
    import torch

    from hf_s4dm.envs.experts import get_expert
    from hf_s4dm.envs.make import make_env
    from hf_s4dm.evaluation import DecisionPolicy, load_checkpoint

    torch.set_num_threads(1)
    policy = DecisionPolicy(load_checkpoint(str(run)), target)
    expert, env = get_expert(env_id), make_env(env_id, flatten=False)
    try:
        trials = [play(policy, expert, env, seed + i) for i in range(episodes)]
    finally:
        env.close()
    counts = Counter(t["outcome"] for t in trials)
    won = [t for t in trials if t["outcome"] == "success"]
    lost = [t for t in trials if t["outcome"] != "success"]
    return {
        "target": policy.target_return,
        "counts": {k: counts.get(k, 0) for k in OUTCOMES},
        "error_holding": (_mean(won, True, 0), _mean(lost, True, 0)),
        "error_other": (_mean(won, False, 0), _mean(lost, False, 0)),
        "speed_holding": _mean(trials, True, 1) / _mean(trials, True, 2),
        "failed_way": float(np.median([t["way"] for t in lost])) if lost else float("nan"),
        "failed_off_cm": 100 * float(np.median([t["off"] for t in lost])) if lost else float("nan"),
        "launch": (_median(won, "launch"), _median(lost, "launch")),
    }


def teacher_forced(run: Path, episodes: int = 100, every: int = 5) -> dict:
    """The run's model on its dataset's own windows (its last `episodes` episodes, a window starting at every
    `every`-th step, the data's actions as history): the sign-aligned mean of its position action where the
    expert's is saturated, and |model| / |expert| where 0.3 < |expert| < 1 (see the module docstring)."""
    import torch

    from hf_s4dm.data import DecisionTrajectoryCollator, load_episodes
    from hf_s4dm.evaluation import load_checkpoint
    from hf_s4dm.evaluation.policy import bounded
    from hf_s4dm.models.normalization import Normalization

    torch.set_num_threads(1)
    identity = json.loads((run / "run.json").read_text())["dataset"]
    model = load_checkpoint(str(run)).eval()
    cfg = model.config
    norm = Normalization.from_config(cfg)
    data = load_episodes(identity["id"], identity.get("config"), progress=False)
    data = data.select(range(max(len(data) - episodes, 0), len(data)))
    collator = DecisionTrajectoryCollator(
        data, context_length=getattr(cfg, "context_length", None) or 20, return_scale=norm.return_scale,
        state_mean=norm.state_mean, state_std=norm.state_std, max_ep_len=cfg.max_ep_len, env_id=cfg.env_id,
    )  # fmt: skip
    rows = [
        {"episode": e, "start": t} for e, n in enumerate(collator.lengths) for t in range(0, int(n), every)
    ]
    predicted, wanted, before = [], [], []
    with torch.inference_mode():
        for i in range(0, len(rows), 64):
            batch = collator(rows[i : i + 64])
            out = model(**{k: batch[k] for k in ("states", "actions", "rewards", "returns_to_go", "timesteps",
                                                 "attention_mask")})  # fmt: skip
            mask = batch["attention_mask"].bool()
            predicted.append(bounded(out.action_preds, model)[mask][:, :3].float().numpy())  # as it would act
            wanted.append(batch["actions"][mask][:, :3].float().numpy())
            # the expert's previous action, NaN at a window's first real step (its previous step is not shown)
            prev = torch.full_like(batch["actions"][..., :3], float("nan"))
            prev[:, 1:] = torch.where(mask[:, :-1, None], batch["actions"][:, :-1, :3], prev[:, 1:])
            before.append(prev[mask].float().numpy())
    a, want, prev = np.concatenate(predicted), np.concatenate(wanted), np.concatenate(before)
    saturated = np.abs(want) >= 0.999
    middle = (np.abs(want) > 0.3) & ~saturated
    known = ~np.isnan(prev)
    steady = saturated & known & (np.abs(prev - want) < 1e-3)
    switch = saturated & known & ~(np.abs(prev - want) < 1e-3)

    def aligned(where: np.ndarray) -> float:
        return float(np.mean((a * np.sign(want))[where])) if where.any() else float("nan")

    return {
        "saturated": aligned(saturated),
        "steady": aligned(steady),
        "switch": aligned(switch),
        "middle": float(np.abs(a)[middle].sum() / np.abs(want)[middle].sum())
        if middle.any()
        else float("nan"),
    }


def _median(trials: list[dict], key: str) -> float:
    return float(np.median([t[key] for t in trials])) if trials else float("nan")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="finished Fetch runs (folders under --out/runs)")
    p.add_argument("--target", type=float, help="the return asked for (default: each run's high target)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument(
        "--seed", type=int, default=10000, help="first trial seed (10000: the sweep's evaluations)"
    )
    p.add_argument("--out", type=Path, default=OUT)
    p.add_argument(
        "--teacher-forced", action="store_true", help="also the model's actions on the data's own windows"
    )
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error(f"--episodes must be at least 1, got {args.episodes}")
    configs = {}
    for name in args.runs:
        path = args.out / "runs" / name / "config.json"
        if not path.is_file():
            p.error(
                f"{name}: no {path}; name a finished run (python benchmarks/quality.py rebuilds a missing one)"
            )
        configs[name] = json.loads(path.read_text())
        if not configs[name].get("env_id", "").startswith("Fetch"):
            p.error(f"{name}: trained for {configs[name].get('env_id')!r}, not a Fetch task")

    print(
        "| run | target | "
        + " | ".join(OUTCOMES)
        + " | error holding (success / failed) | error other (success / failed)"
        " | speed holding, run / expert | failed: way to the goal | failed: off the line, cm"
        " | Slide launch / needed (success / failed) |"
        + (
            " on the data: saturated action (steady / switch) | on the data: size / expert's |"
            if args.teacher_forced
            else ""
        )
    )
    print("|---|---:|" + "---:|" * (len(OUTCOMES) + 6 + 2 * args.teacher_forced))
    for name in args.runs:
        r = probe(args.out / "runs" / name, configs[name]["env_id"], args.target, args.episodes, args.seed)
        print(
            f"| {name} | {r['target']:g} | "
            + " | ".join(str(r["counts"][k]) for k in OUTCOMES)
            + f" | {r['error_holding'][0]:.3f} / {r['error_holding'][1]:.3f}"
            f" | {r['error_other'][0]:.3f} / {r['error_other'][1]:.3f} | {r['speed_holding']:.2f}"
            f" | {r['failed_way']:.2f} | {r['failed_off_cm']:.1f}"
            f" | {r['launch'][0]:.2f} / {r['launch'][1]:.2f} |"
            + (
                " {saturated:.2f} ({steady:.2f} / {switch:.2f}) | {middle:.2f} |".format(
                    **teacher_forced(args.out / "runs" / name)
                )
                if args.teacher_forced
                else ""
            ),
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
