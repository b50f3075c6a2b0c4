"""hf_s4dm.envs: specs against the real simulators, score arithmetic, env builders, scripted experts, policies."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from hf_s4dm.cli import main
from hf_s4dm.envs import (
    MixturePolicy,
    Policy,
    RandomPolicy,
    all_specs,
    get_expert,
    get_spec,
    make_env,
    make_vector_env,
    normalized_score,
    rollout_expert,
    seed_normalized_score,
)

FETCH = ["FetchReach-v4", "FetchPush-v4", "FetchPickAndPlace-v4", "FetchSlide-v4"]


@pytest.mark.parametrize("spec", all_specs(), ids=lambda s: s.env_id)
def test_spec_matches_real_env(spec):
    env = make_env(spec.env_id)
    try:
        assert env.observation_space.shape == (spec.state_dim,)
        assert env.action_space.shape == (spec.act_dim,)
        # DelayedCredit ends itself after its horizon (no TimeLimit); every other env has a TimeLimit
        horizon = env.spec.max_episode_steps or getattr(env.unwrapped, "horizon", None)
        assert horizon == spec.max_episode_steps
        obs, _ = env.reset(seed=0)
        assert obs.shape == (spec.state_dim,)
    finally:
        env.close()
    if spec.family == "fetch":
        raw = make_env(spec.env_id, flatten=False)
        obs, _ = raw.reset(seed=0)
        raw.close()
        assert obs["observation"].shape == (spec.observation_dim,)
        assert obs["desired_goal"].shape == (spec.goal_dim,)


def test_short_names_and_unknown_id():
    assert get_spec("hopper").env_id == "Hopper-v5"
    assert get_spec("Walker2d-v5").env_id == "Walker2d-v5"
    assert get_spec("push").env_id == "FetchPush-v4"
    assert get_spec("pick_and_place").env_id == "FetchPickAndPlace-v4"
    with pytest.raises(ValueError, match=r"unknown environment 'Humanoid-v5'.*Hopper-v5.*FetchSlide-v4"):
        get_spec("Humanoid-v5")
    with pytest.raises(ValueError, match="unknown environment"):
        make_env("Humanoid-v5")


def test_sparse_spec_has_its_own_scale_and_targets():
    dense, sparse = get_spec("FetchPush-v4"), get_spec("FetchPush-v4", reward_type="sparse")
    assert sparse.reward_type == "sparse" and dense.reward_type == "dense"
    assert sparse.return_scale != dense.return_scale
    assert sparse.target_returns == dense.sparse_target_returns
    assert -50 <= sparse.target_returns[1] < sparse.target_returns[0] <= 0
    with pytest.raises(ValueError, match="Fetch environments only"):
        get_spec("hopper", reward_type="sparse")


def test_normalized_score_d4rl_reference():
    # D4RL reference returns (random, expert): random -> 0, expert -> 100.
    for env_id, random, expert in [
        ("hopper", -20.272305, 3234.3),
        ("halfcheetah", -280.178953, 12135.0),
        ("walker2d", 1.629008, 4592.3),
    ]:
        assert normalized_score(env_id, random) == pytest.approx(0.0, abs=1e-9)
        assert normalized_score(env_id, expert) == pytest.approx(100.0)
    # By hand: 100 * (1000 + 280.178953) / (12135 + 280.178953) = 100 * 1280.178953 / 12415.178953.
    assert normalized_score("HalfCheetah-v5", 1000.0) == pytest.approx(10.3114015, rel=1e-6)
    # By hand: hopper midpoint (3234.3 - 20.272305) / 2 = 1607.0138475 -> 50.
    assert normalized_score("Hopper-v5", 1607.0138475) == pytest.approx(50.0)
    scores = normalized_score("walker2d", np.array([[1.629008, 4592.3], [2296.964504, 0.0]]))
    assert isinstance(scores, np.ndarray) and scores.shape == (2, 2)
    np.testing.assert_allclose(scores, [[0.0, 100.0], [50.0, -100 * 1.629008 / 4590.670992]], atol=1e-9)


def test_seed_normalized_score_uses_seed_000_experts():
    assert seed_normalized_score("hopper", 3511.0) == pytest.approx(100.0)
    assert seed_normalized_score("halfcheetah", 10656.0) == pytest.approx(100.0)
    assert seed_normalized_score("walker2d", 4920.0) == pytest.approx(100.0)
    assert seed_normalized_score("hopper", -20.272305) == pytest.approx(0.0, abs=1e-9)
    # The two normalisations differ where the expert returns differ (3234.3 vs 3511 for hopper).
    assert seed_normalized_score("hopper", 3234.3) < normalized_score("hopper", 3234.3)
    np.testing.assert_allclose(seed_normalized_score("walker2d", np.array([1.629008, 4920.0])), [0.0, 100.0])


def test_normalized_score_bad_input():
    with pytest.raises(ValueError, match="FetchPush-v4 has no D4RL reference scores"):
        normalized_score("FetchPush-v4", -3.0)
    with pytest.raises(ValueError, match="finite"):
        normalized_score("hopper", np.array([1.0, np.nan]))


def test_fetch_dense_reward_is_minus_distance():
    env = make_env("FetchPush-v4", reward_type="dense")
    obs, _ = env.reset(seed=3)
    assert obs.shape == (31,) and isinstance(env.observation_space, gym.spaces.Box)
    rng = np.random.default_rng(0)
    for _ in range(5):
        obs, reward, _, _, info = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        raw = info["goal_observation"]
        # The flat state's last 6 entries are the goals, and the reward is minus their distance.
        np.testing.assert_allclose(obs[-6:-3], raw["achieved_goal"], rtol=1e-6)
        np.testing.assert_allclose(obs[-3:], raw["desired_goal"], rtol=1e-6)
        distance = np.linalg.norm(raw["achieved_goal"] - raw["desired_goal"])
        assert reward == pytest.approx(-distance, rel=1e-5)
        # gymnasium-robotics' own dense reward agrees.
        own = env.unwrapped.compute_reward(raw["achieved_goal"], raw["desired_goal"], {})
        assert reward == pytest.approx(float(own), rel=1e-5)
    env.close()

    sparse = make_env("FetchReach-v4", reward_type="sparse")
    obs, _ = sparse.reset(seed=0)
    assert obs.shape == (16,)
    _, reward, _, _, info = sparse.step(np.zeros(4, dtype=np.float32))
    assert reward in (-1.0, 0.0) and reward == -(1.0 - float(info["is_success"]))
    sparse.close()


def test_make_env_arguments():
    env = make_env("reach", max_episode_steps=100)
    assert env.spec.max_episode_steps == 100
    env.close()
    with pytest.raises(ValueError, match="FetchReach-v4: reward_type"):
        make_env("FetchReach-v4", reward_type="shaped")
    with pytest.raises(ValueError, match="Hopper-v5: reward_type 'sparse' applies to Fetch only"):
        make_env("Hopper-v5", reward_type="sparse")
    with pytest.raises(ValueError, match="FetchPush-v4: max_episode_steps"):
        make_env("push", max_episode_steps=0)


def test_make_vector_env():
    envs = make_vector_env("FetchReach-v4", 2)
    obs, _ = envs.reset(seed=[0, 1])
    assert obs.shape == (2, 16)
    assert not np.allclose(obs[0, -3:], obs[1, -3:])  # different seeds, different goals
    obs, rewards, _, _, _ = envs.step(np.zeros((2, 4), dtype=np.float32))
    assert rewards.shape == (2,) and np.all(rewards <= 0)
    envs.close()
    with pytest.raises(ValueError, match="n must be a positive integer"):
        make_vector_env("hopper", 0)


@pytest.mark.parametrize(("env_id", "needed"), [(FETCH[0], 4), (FETCH[1], 4), (FETCH[2], 4), (FETCH[3], 2)])
def test_expert_succeeds_on_seeded_episodes(env_id, needed):
    result = rollout_expert(env_id, episodes=5)
    assert result.seeds == [0, 1, 2, 3, 4]
    assert int(result.successes.sum()) >= needed, f"{env_id}: {result.successes}"
    assert np.all(result.returns < 0) and np.all(result.returns > -25)
    # Reproducible: the same seeds give the same returns.
    if env_id == FETCH[0]:
        np.testing.assert_allclose(rollout_expert(env_id, episodes=2).returns, result.returns[:2])


def test_expert_accepts_dict_and_flat_observation():
    expert = get_expert("push")
    assert isinstance(expert, Policy)
    env = make_env("FetchPush-v4")
    obs, _ = env.reset(seed=1)
    raw = env.unwrapped._get_obs()
    np.testing.assert_allclose(expert(obs), expert(raw), atol=1e-5)
    for _ in range(10):
        obs, _, _, _, info = env.step(expert(obs))
        np.testing.assert_allclose(expert(obs), expert(info["goal_observation"]), atol=1e-5)
    env.close()
    action = expert(obs)
    assert action.shape == (4,) and action.dtype == np.float32 and np.all(np.abs(action) <= 1)
    with pytest.raises(ValueError, match=r"FetchPush-v4 expert: .*shape \(31,\).*got shape \(16,\)"):
        expert(np.zeros(16))
    with pytest.raises(ValueError, match="NaN"):
        expert(np.full(31, np.nan))
    with pytest.raises(ValueError, match="lacks"):
        expert({"observation": np.zeros(25)})
    with pytest.raises(ValueError, match="no scripted expert for Hopper-v5"):
        get_expert("hopper")


def test_random_policy_is_seeded():
    space = gym.spaces.Box(-1, 1, (3,), np.float32)
    policy = RandomPolicy(space)
    policy.reset(seed=7)
    first = [policy(None) for _ in range(4)]
    policy.reset(seed=7)
    second = [policy(None) for _ in range(4)]
    policy.reset(seed=8)
    other = [policy(None) for _ in range(4)]
    np.testing.assert_array_equal(first, second)
    assert not np.allclose(first, other)
    assert all(space.contains(a) for a in first)


class _Constant:
    def __init__(self, name: str, value: float) -> None:
        self.name, self.value, self.resets = name, value, 0

    def reset(self, seed=None) -> None:
        self.resets += 1

    def __call__(self, observation):
        return np.full(4, self.value, dtype=np.float32)


def test_mixture_policy_picks_per_episode_and_rejects_bad_weights():
    a, b = _Constant("a", 0.0), _Constant("b", 1.0)
    mix = MixturePolicy([a, b], [0.9, 0.1], seed=0)
    picks = []
    for episode in range(200):
        mix.reset(seed=None if episode else 0)
        picks.append(mix.current.name)
        assert mix(None)[0] == (0.0 if mix.current is a else 1.0)
    share_b = picks.count("b") / len(picks)
    assert 0.03 < share_b < 0.2  # about 10 %, both components used
    assert a.resets + b.resets == 200
    # Reseeding replays the same sequence of components.
    again = MixturePolicy([a, b], [0.9, 0.1], seed=0)
    replay = []
    for episode in range(200):
        again.reset(seed=None if episode else 0)
        replay.append(again.current.name)
    assert replay == picks
    only_b = MixturePolicy([a, b], [0.0, 2.0], seed=1)
    only_b.reset()
    assert only_b.current is b and "b:1.00" in only_b.name
    for weights in ([0.5], [-1.0, 2.0], [0.0, 0.0], [np.nan, 1.0]):
        with pytest.raises(ValueError, match="MixturePolicy"):
            MixturePolicy([a, b], weights)


def test_cli_envs_and_experts(capsys):
    assert main(["envs"]) == 0
    table = capsys.readouterr().out
    for spec in all_specs():
        assert spec.env_id in table
    assert main(["experts", "--env", "reach", "--episodes", "2"]) == 0
    out = capsys.readouterr().out
    assert "FetchReach-v4" in out and "100.0%" in out
    with pytest.raises(SystemExit) as exit_:
        main(["experts", "--env", "nope"])
    assert exit_.value.code == 2 and "hf-s4dm experts: unknown environment 'nope'" in capsys.readouterr().err
