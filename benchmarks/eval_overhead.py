"""Evaluation overhead: 10 vectorised Hopper-v5 episodes driven by S4DM (recurrent `step`) beside the same
number of pure simulator steps with random actions.

    python benchmarks/eval_overhead.py [--episodes 10] [--checkpoint DIR] [--hidden-size 128 --n-layer 3]

The evaluation runs `hf_s4dm.evaluation.evaluate` (`--episodes` copies, one batched model call per step, each
copy stepped only while its episode lasts). The baselines step Hopper-v5 with uniformly random actions, with no
model: (a) one env for as many steps as the evaluation's episodes took in total (the target's reference), (b) a
SyncVectorEnv of as many copies for as many vector steps as the longest episode: every copy steps every time,
as the evaluator did up to session 11 (a finished copy auto-resets and plays on, unread).
Without `--checkpoint` the model is an untrained DT-sized S4DM, whose episodes end early (the hopper falls).
Each side runs `--repeats` times in interleaved rounds and the minimum is shown; a last row times the model's
`step` calls alone (same batch, same number of calls) to show its share of the evaluation.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import torch

from hf_s4dm import S4DecisionConfig, S4DecisionModel
from hf_s4dm.envs.make import make_env
from hf_s4dm.evaluation import evaluate

ENV_ID = "Hopper-v5"


def single_env_steps(n_steps: int, seed: int) -> float:
    """Seconds for `n_steps` random-action steps of one Hopper-v5, resetting when an episode ends."""
    env = make_env(ENV_ID)
    env.action_space.seed(seed)
    env.reset(seed=seed)
    start = time.perf_counter()
    for _ in range(n_steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    elapsed = time.perf_counter() - start
    env.close()
    return elapsed


def vector_env_steps(n_envs: int, n_vector_steps: int, seed: int) -> float:
    """Seconds for `n_vector_steps` random-action steps of a SyncVectorEnv of `n_envs` Hopper-v5 copies."""
    venv = gym.vector.SyncVectorEnv([lambda: make_env(ENV_ID)] * n_envs)
    venv.action_space.seed(seed)
    venv.reset(seed=[seed + i for i in range(n_envs)])
    start = time.perf_counter()
    for _ in range(n_vector_steps):
        venv.step(venv.action_space.sample())
    elapsed = time.perf_counter() - start
    venv.close()
    return elapsed


@torch.inference_mode()
def model_steps(model: S4DecisionModel, batch: int, n_calls: int) -> float:
    """Seconds for `n_calls` recurrent `step` calls at batch `batch` with random inputs: the model's share."""
    cfg = model.config
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as `evaluate` (num_threads=1)
    states, rtg = torch.randn(batch, cfg.state_dim), torch.randn(batch, 1)
    action, cache = None, None
    start = time.perf_counter()
    for t in range(n_calls):
        action, cache = model.step(states, rtg, torch.full((batch,), t), prev_actions=action, cache=cache)
    elapsed = time.perf_counter() - start
    torch.set_num_threads(threads)
    return elapsed


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--checkpoint", default=None, help="a saved S4DM (default: an untrained one)")
    parser.add_argument("--hidden-size", type=int, default=128)
    parser.add_argument("--n-layer", type=int, default=3)
    parser.add_argument("--d-state", type=int, default=64)
    parser.add_argument("--mode", default="dplr", help="dplr | diag")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--repeats", type=int, default=5, help="interleaved rounds; the minimum of each is shown"
    )
    args = parser.parse_args(argv)
    torch.manual_seed(args.seed)
    if args.checkpoint:
        from hf_s4dm.evaluation import load_checkpoint

        model = load_checkpoint(args.checkpoint)
    else:
        init = "legs" if args.mode == "dplr" else "lin"
        model = S4DecisionModel(
            S4DecisionConfig(
                state_dim=11,
                act_dim=3,
                hidden_size=args.hidden_size,
                n_layer=args.n_layer,
                d_state=args.d_state,
                mode=args.mode,
                init=init,
                env_id=ENV_ID,
                state_mean=[0.0] * 11,  # untrained: the states go in as they are
                state_std=[1.0] * 11,
            )
        )
    evaluate(model, env_id=ENV_ID, n_episodes=2, max_episode_steps=5, progress=False)  # warm-up
    # Rounds of (evaluation, 1 env, vector env, model alone), the minimum of each: the load of a shared machine
    # drifts over seconds, and the minimum is the least disturbed run of each side.
    times: dict[str, list[float]] = {"eval": [], "single": [], "vector": [], "model": []}
    for _ in range(args.repeats):
        result = evaluate(
            model,
            env_id=ENV_ID,
            n_episodes=args.episodes,
            seed=args.seed,
            context="recurrent",
            progress=False,
        )
        lengths = np.array([e.length for e in result.episodes])
        n_steps, n_vector_steps = int(lengths.sum()), int(lengths.max())
        times["eval"].append(result.wall_time_s)
        times["single"].append(single_env_steps(n_steps, args.seed))
        times["vector"].append(vector_env_steps(args.episodes, n_vector_steps, args.seed))
        times["model"].append(model_steps(model, args.episodes, n_vector_steps))
    evaluation, single, vector, alone = (min(times[k]) for k in ("eval", "single", "vector", "model"))
    rows = [
        (f"S4DM evaluation ({args.episodes} episodes, recurrent)", evaluation, n_steps),
        (f"Hopper-v5, 1 env, {n_steps} random steps", single, n_steps),
        (f"Hopper-v5, SyncVectorEnv x{args.episodes}, {n_vector_steps} random steps", vector, n_vector_steps),
        (
            f"S4DM step alone, batch {args.episodes}, {n_vector_steps} calls (no simulator)",
            alone,
            n_vector_steps,
        ),
    ]
    print(f"episode lengths: {lengths.tolist()} (mean return {result.returns.mean():.1f})")
    print(f"{'what':<62} {'wall s':>8} {'steps':>7} {'ratio':>7}")
    for name, seconds, steps in rows:
        print(f"{name:<62} {seconds:>8.3f} {steps:>7d} {evaluation / seconds:>7.1f}")
    print(
        f"ratio = evaluation wall time / this row's wall time; minimum of {args.repeats} interleaved rounds"
    )
    return {"evaluation_s": evaluation, "single_env_s": single, "vector_env_s": vector, "model_s": alone}


if __name__ == "__main__":
    main()
