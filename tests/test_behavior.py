"""Behaviour policies: the plain-torch SAC actor against stable-baselines3, the shipped weights, noise, errors."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch

from hf_s4dm.envs.behavior import (
    WEIGHTS_DIR,
    BehaviorPolicy,
    evaluate_behavior_policy,
    export_sac_actor,
    list_snapshots,
    load_behavior_policy,
)
from hf_s4dm.envs.policies import Policy

ENV_ID = "Hopper-v5"


@pytest.fixture(scope="module")
def tiny_sac():
    """A stable-baselines3 SAC trained for 100 steps on Hopper-v5 (its actor is no longer the initial one)."""
    sb3 = pytest.importorskip("stable_baselines3")
    torch.set_num_threads(1)
    model = sb3.SAC("MlpPolicy", gym.make(ENV_ID), learning_starts=50, batch_size=32, seed=0, device="cpu")
    model.learn(100)
    return model


@pytest.fixture(scope="module")
def observations() -> np.ndarray:
    """(200, 11) real Hopper observations from random-action episodes."""
    env = gym.make(ENV_ID)
    env.action_space.seed(0)
    obs, _ = env.reset(seed=0)
    out = []
    for _ in range(200):
        out.append(obs)
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            obs, _ = env.reset()
    return np.asarray(out, dtype=np.float32)


@pytest.fixture(scope="module")
def weights_dir(tiny_sac, tmp_path_factory):
    """A weights folder with a medium actor and two snapshots exported from the tiny SAC."""
    root = tmp_path_factory.mktemp("weights")
    common = dict(env_id=ENV_ID, eval_return_std=1.0)
    export_sac_actor(
        tiny_sac,
        root / f"{ENV_ID}-medium.safetensors",
        step=100,
        eval_return_mean=30.0,
        level="medium",
        **common,
    )
    # Written out of step order: list_snapshots must sort by the step in the header.
    export_sac_actor(
        tiny_sac,
        root / f"{ENV_ID}-snapshot-90.safetensors",
        step=90,
        eval_return_mean=20.0,
        dtype=torch.float16,
        **common,
    )
    export_sac_actor(
        tiny_sac,
        root / f"{ENV_ID}-snapshot-10.safetensors",
        step=10,
        eval_return_mean=10.0,
        dtype=torch.float16,
        **common,
    )
    return root


def test_plain_torch_actor_matches_sb3(tiny_sac, weights_dir, observations):
    expected, _ = tiny_sac.predict(observations, deterministic=True)  # (200, 3)
    assert np.abs(expected).max() > 0.05, "the tiny SAC should not act all-zero, else the comparison is empty"
    policy = load_behavior_policy(ENV_ID, "medium", weights_dir)
    batched = policy(torch.from_numpy(observations)).numpy()  # (200, 3)
    one_by_one = np.stack([policy(o) for o in observations])
    np.testing.assert_allclose(batched, expected, atol=1e-5)
    np.testing.assert_allclose(one_by_one, expected, atol=1e-5)
    # float16 snapshots: the actions stay within 1e-2 of the float32 actor's.
    half = load_behavior_policy(ENV_ID, 0, weights_dir)
    assert np.abs(np.stack([half(o) for o in observations]) - expected).max() < 1e-2


def test_snapshots_are_listed_by_step_and_loaded_by_index(weights_dir):
    snapshots = list_snapshots(ENV_ID, weights_dir)
    assert [s.step for s in snapshots] == [10, 90]
    assert [s.eval_return_mean for s in snapshots] == [10.0, 20.0]
    assert load_behavior_policy(ENV_ID, -1, weights_dir).info.step == 90
    assert load_behavior_policy(ENV_ID, "medium", weights_dir).info.level == "medium"


def test_seeded_noise_repeats(weights_dir, observations):
    for kwargs in ({"stochastic": True}, {"action_noise": 0.1}):
        policy = load_behavior_policy(ENV_ID, "medium", weights_dir, **kwargs)
        runs = []
        for seed in (3, 3, 4):
            policy.reset(seed)
            runs.append(np.stack([policy(o) for o in observations[:20]]))
        np.testing.assert_array_equal(runs[0], runs[1])
        assert np.abs(runs[0] - runs[2]).max() > 1e-3, f"{kwargs}: another seed should give other actions"
        assert np.all(np.abs(runs[0]) <= 1.0)
        mean = policy(torch.from_numpy(observations[:20])).numpy()
        assert np.abs(runs[0] - mean).max() > 1e-3, f"{kwargs}: noise should change the deterministic action"


def test_evaluate_behavior_policy_runs_seeded_episodes(weights_dir):
    first = evaluate_behavior_policy(ENV_ID, episodes=2, seed=5, weights_dir=weights_dir)
    again = evaluate_behavior_policy(ENV_ID, episodes=2, seed=5, weights_dir=weights_dir)
    assert first["returns"] == again["returns"] and len(first["lengths"]) == 2
    assert first["return_mean"] == pytest.approx(np.mean(first["returns"]))
    assert first["step"] == 100 and first["train_eval_return_mean"] == 30.0


def test_bad_input_is_refused(weights_dir, tmp_path):
    with pytest.raises(FileNotFoundError, match="train_behavior_policy"):
        load_behavior_policy(ENV_ID, "medium", tmp_path)
    with pytest.raises(FileNotFoundError, match="no snapshots"):
        load_behavior_policy(ENV_ID, 0, tmp_path)
    with pytest.raises(ValueError, match="out of range"):
        load_behavior_policy(ENV_ID, 2, weights_dir)
    with pytest.raises(ValueError, match="level must be"):
        load_behavior_policy(ENV_ID, "expert", weights_dir)
    corrupt = tmp_path / f"{ENV_ID}-medium.safetensors"
    corrupt.write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="not a readable safetensors"):
        load_behavior_policy(ENV_ID, "medium", tmp_path)
    policy = load_behavior_policy(ENV_ID, "medium", weights_dir)
    with pytest.raises(ValueError, match=r"shape \(17,\)"):
        policy(np.zeros(17, dtype=np.float32))
    with pytest.raises(ValueError, match="NaN"):
        policy(np.full(11, np.nan, dtype=np.float32))
    with pytest.raises(ValueError, match="SAC model"):
        export_sac_actor(
            object(), tmp_path / "x.safetensors", env_id=ENV_ID, step=0, eval_return_mean=0, eval_return_std=0
        )
    with pytest.raises(ValueError, match="not both"):
        BehaviorPolicy(11, 3, stochastic=True, action_noise=0.1)


SHIPPED = sorted(p.name.removesuffix("-medium.safetensors") for p in WEIGHTS_DIR.glob("*-medium.safetensors"))


def test_hopper_medium_is_shipped():
    assert "Hopper-v5" in SHIPPED, f"no Hopper-v5-medium.safetensors in {WEIGHTS_DIR}"


def test_shipped_actors_act_without_sb3():
    # One fresh interpreter in which importing stable_baselines3 fails: using the weights must not need it.
    code = f"""
import sys
sys.modules["stable_baselines3"] = None
import gymnasium as gym, numpy as np
from hf_s4dm.envs.behavior import load_behavior_policy, list_snapshots
for env_id in {SHIPPED!r}:
    policy = load_behavior_policy(env_id)
    env = gym.make(env_id)
    obs, _ = env.reset(seed=0)
    policy.reset(0)
    for _ in range(20):
        action = policy(obs)
        assert action.shape == env.action_space.shape and action.dtype == np.float32, (env_id, action)
        assert env.action_space.contains(action), (env_id, action)
        obs, reward, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            break
    snapshots = list_snapshots(env_id)
    assert 1 <= len(snapshots) <= 8 and all(s.step < policy.info.step for s in snapshots), (env_id, snapshots)
    print(env_id, policy.info.step, len(snapshots))
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert [line.split()[0] for line in done.stdout.splitlines()] == SHIPPED
    for env_id in SHIPPED:
        assert isinstance(load_behavior_policy(env_id), Policy)


def test_behavior_command_prints_the_shipped_policies_returns(capsys):
    from hf_s4dm.cli import main

    assert main(["behavior", "--env", "hopper", "walker2d", "--episodes", "2", "--seed", "5"]) == 0
    out = capsys.readouterr().out
    expected = evaluate_behavior_policy("Hopper-v5", episodes=2, seed=5)
    hopper = next(line for line in out.splitlines() if line.startswith("Hopper-v5"))
    assert f"{expected['return_mean']:.1f} ± {expected['return_std']:.1f}" in hopper
    walker = next(line for line in out.splitlines() if line.startswith("Walker2d-v5"))
    assert ("not trained" in walker) != (WEIGHTS_DIR / "Walker2d-v5-medium.safetensors").is_file()
