"""`hf-s4dm demo`: build an (untrained) S4DM and drive a real MuJoCo episode with its `DecisionPolicy`, one
recurrent `step` call per environment step."""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import torch
from tqdm.auto import tqdm


def run_demo(env_id: str = "Hopper-v5", max_steps: int = 1000, seed: int = 0, mode: str = "dplr") -> dict:
    """One episode; returns steps, episode return, mean milliseconds per `step` call after the first, and the
    first call's seconds (it sets the step up and compiles it). Raises ValueError for an env id that is not a
    MuJoCo locomotion env or a `max_steps` below 1."""
    from ..envs.specs import get_spec
    from ..models import S4DecisionConfig, S4DecisionModel
    from .policy import DecisionPolicy

    spec = get_spec(env_id)  # unknown id -> ValueError listing the known ones
    if spec.family != "mujoco":
        raise ValueError(
            f"--env {env_id}: the demo drives the MuJoCo locomotion envs (Hopper-v5, HalfCheetah-v5, Walker2d-v5)"
        )
    if max_steps < 1:
        raise ValueError(f"--max-steps must be at least 1, got {max_steps}")
    env_id = spec.env_id
    env = gym.make(env_id, max_episode_steps=max_steps)
    state_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    torch.manual_seed(seed)
    config = S4DecisionConfig(state_dim=state_dim, act_dim=act_dim, mode=mode, init="legs")
    # untrained, so no data statistics: the states go in as they are, returns-to-go in thousands
    policy = DecisionPolicy(
        S4DecisionModel(config), target_return=3600.0, state_mean=[0.0] * state_dim, state_std=[1.0] * state_dim,
        return_scale=1000.0, context="recurrent",
    )  # fmt: skip
    obs, _ = env.reset(seed=seed)
    policy.reset(seed=seed)
    reward, total, t, elapsed, first = None, 0.0, 0, 0.0, 0.0
    with tqdm(total=max_steps, desc=f"S4DM step() in {env_id}", unit="step") as bar:
        while True:
            start = time.perf_counter()
            action = policy.act(obs, reward)  # one recurrent `step` call of the model
            if t == 0:  # the first call discretises the S4 layers and compiles the step (models/s4dm/ssm/ssm_compile.py)
                first = time.perf_counter() - start
            else:
                elapsed += time.perf_counter() - start
            obs, reward, terminated, truncated, _ = env.step(action.astype(np.float64))
            total += float(reward)
            t += 1
            bar.update(1)
            if terminated or truncated:
                break
    env.close()
    return {
        "env_id": env_id,
        "steps": t,
        "return": total,
        "ms_per_step": 1000.0 * (elapsed / (t - 1) if t > 1 else first),  # the calls after the first
        "first_call_s": first,
    }


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "demo", help="drive a real MuJoCo episode with an untrained S4DM's recurrent step()"
    )
    p.add_argument("--env", default="Hopper-v5")
    p.add_argument("--max-steps", type=int, default=1000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mode", choices=("dplr", "diag"), default="dplr")
    p.set_defaults(func=_main)


def _main(args: argparse.Namespace) -> int:
    r = run_demo(args.env, args.max_steps, args.seed, args.mode)
    print(
        f"{r['env_id']}: {r['steps']} steps, return {r['return']:.1f}, {r['ms_per_step']:.3f} ms per step() call "
        f"after the first (the first call, which sets the step up and compiles it: {r['first_call_s']:.1f} s)"
    )
    return 0
