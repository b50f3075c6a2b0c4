"""Evaluation: rollouts of untrained S4DM, DT and BC in real Hopper-v5 and FetchReach-v4, the D4RL-normalised
score, Fetch success at horizons 50 and 100, recurrent vs windowed S4DM, and faults inside the environment."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from transformers import AutoModel, DecisionTransformerConfig, DecisionTransformerModel

import hf_s4dm  # noqa: F401  (registers the Auto classes)
from hf_s4dm import (
    BehaviorCloningConfig,
    BehaviorCloningModel,
    DecisionPolicy,
    Normalization,
    S4DecisionConfig,
    S4DecisionModel,
)
from hf_s4dm.envs.experts import get_expert
from hf_s4dm.envs.make import make_env
from hf_s4dm.envs.specs import get_spec
from hf_s4dm.evaluation import EvaluationResult, evaluate

# D4RL reference returns for hopper (d4rl/infos.py), written out here so the test checks the specs too.
HOPPER_D4RL_RANDOM, HOPPER_D4RL_EXPERT = -20.272305, 3234.3
HOPPER_SEED_EXPERT = 3511.0


def unit_statistics(config, return_scale: float = 1000.0):
    """Mean 0, std 1 and `return_scale` saved in `config`, as training saves the data's statistics."""
    return Normalization([0.0] * config.state_dim, [1.0] * config.state_dim, return_scale).save_to(config)


def tiny_model(kind: str, env_id: str, statistics: bool = True):
    spec = get_spec(env_id)
    common = dict(state_dim=spec.state_dim, act_dim=spec.act_dim, max_ep_len=1000)
    if kind == "s4dm":
        config = S4DecisionConfig(**common, hidden_size=32, n_layer=1, d_state=16, max_length=64, env_id=spec.env_id)
        model = S4DecisionModel(config)
    elif kind == "dt":
        config = DecisionTransformerConfig(
            **common, hidden_size=32, n_layer=1, n_head=1, n_positions=192, env_id=spec.env_id
        )
        model = DecisionTransformerModel(config)
    else:
        config = BehaviorCloningConfig(**common, hidden_size=32, n_layer=1, env_id=spec.env_id)
        model = BehaviorCloningModel(config)
    if statistics:
        unit_statistics(model.config)
    return model


class RecordSteps(gym.Wrapper):
    """Keeps every action the evaluator sent and every `is_success` the env returned, for the test to recount."""

    def __init__(self, env: gym.Env, log: list) -> None:
        super().__init__(env)
        self.log = log

    def reset(self, **kwargs):
        self.episode = {"actions": [], "is_success": []}
        self.log.append(self.episode)
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.episode["actions"].append(np.array(action, dtype=np.float64))
        if "is_success" in info:
            self.episode["is_success"].append(bool(info["is_success"]))
        return obs, reward, terminated, truncated, info


@pytest.mark.parametrize("env_id", ["Hopper-v5", "FetchReach-v4"])
@pytest.mark.parametrize("kind", ["s4dm", "dt", "bc"])
def test_untrained_models_give_well_formed_records(tmp_path, kind, env_id):
    tiny_model(kind, env_id).save_pretrained(tmp_path)
    model = AutoModel.from_pretrained(tmp_path)  # what the CLI evaluates
    spec = get_spec(env_id)
    horizon = 100 if spec.family == "fetch" else 40
    result = evaluate(model, env_id=env_id, n_episodes=3, seed=7, max_episode_steps=horizon, progress=False)
    assert result.model_type == kind and result.env_id == spec.env_id
    assert [e.seed for e in result.episodes] == [7, 8, 9]
    for e in result.episodes:
        assert 1 <= e.length <= horizon and math.isfinite(e.episode_return) and e.fault is None
        if spec.family == "fetch":
            assert e.length == horizon  # Fetch never terminates early: only the time limit ends it
            assert isinstance(e.success, bool)
            assert e.first_success_step is None or 0 <= e.first_success_step < e.length
        else:
            assert e.success is None and e.first_success_step is None
    agg = result.aggregates()
    returns = np.array([e.episode_return for e in result.episodes])
    assert agg["episodes"] == 3 and agg["faults"] == 0
    assert agg["return_mean"] == pytest.approx(returns.mean())
    assert agg["return_sem"] == pytest.approx(returns.std(ddof=1) / math.sqrt(3))
    if spec.family == "fetch":
        assert agg["success_rate_50"] <= agg["success_rate_100"]
        assert "normalized_score" not in agg
    else:
        assert "success_rate" not in agg and "success_rate_50" not in agg
    d = result.to_dict()
    assert d["aggregates"] == agg and len(d["episodes"]) == 3 and d["max_episode_steps"] == horizon


def test_normalized_score_uses_the_d4rl_reference_returns():
    result = evaluate(tiny_model("bc", "Hopper-v5"), n_episodes=3, max_episode_steps=30, progress=False)
    r = result.returns
    scores = 100 * (r - HOPPER_D4RL_RANDOM) / (HOPPER_D4RL_EXPERT - HOPPER_D4RL_RANDOM)
    agg = result.aggregates()
    assert agg["normalized_score"] == pytest.approx(scores.mean())
    assert agg["normalized_score_sem"] == pytest.approx(scores.std(ddof=1) / math.sqrt(3))
    seed_scores = 100 * (r - HOPPER_D4RL_RANDOM) / (HOPPER_SEED_EXPERT - HOPPER_D4RL_RANDOM)
    assert agg["seed_normalized_score"] == pytest.approx(seed_scores.mean())
    # a return equal to the D4RL expert return scores 100, the random one 0
    fake = EvaluationResult("Hopper-v5", "bc", 3600.0, "recurrent")
    fake.episodes = [type(result.episodes[0])(seed=0, episode_return=HOPPER_D4RL_EXPERT, length=1000)]
    assert fake.aggregates()["normalized_score"] == pytest.approx(100.0)


class SteerToGoal(gym.Wrapper):
    """Replaces the model's action by the scripted Reach expert's, scaled by `gain`: with a small gain the
    gripper crawls, so episodes reach the goal early, late (between steps 50 and 100) or never."""

    def __init__(self, env: gym.Env, gain: float) -> None:
        super().__init__(env)
        self.gain, self.expert, self.obs = gain, get_expert("FetchReach-v4"), None

    def reset(self, **kwargs):
        self.obs, info = self.env.reset(**kwargs)
        return self.obs, info

    def step(self, action):
        self.obs, *rest = self.env.step(self.gain * self.expert(self.obs))
        return (self.obs, *rest)


def test_success_at_50_and_100_are_recounted_from_the_steps():
    gains = iter([1.0, 0.05, 0.03, 0.025, 0.0])
    log: list = []

    def env_fn():
        env = make_env("FetchReach-v4", max_episode_steps=100)
        return SteerToGoal(RecordSteps(env, log), next(gains))

    result = evaluate(
        tiny_model("s4dm", "FetchReach-v4"),
        n_episodes=5,
        max_episode_steps=100,
        env_fn=env_fn,
        progress=False,
    )
    per_episode = [ep["is_success"] for ep in log[:5]]  # the first reset of each copy = its episode
    assert all(len(s) == 100 for s in per_episode)
    agg = result.aggregates()
    for h in (50, 100):
        assert agg[f"success_rate_{h}"] == pytest.approx(np.mean([any(s[:h]) for s in per_episode]))
    assert agg["success_rate"] == pytest.approx(np.mean([s[-1] for s in per_episode]))
    assert agg["success_rate_50"] <= agg["success_rate_100"]
    assert 0 < agg["success_rate_50"] < agg["success_rate_100"] < 1  # the gains spread the episodes out
    for e, s in zip(result.episodes, per_episode):
        assert e.first_success_step == (s.index(True) if any(s) else None)
    # the 50-step protocol has no success at 100
    short = evaluate(tiny_model("bc", "FetchReach-v4"), n_episodes=2, progress=False).aggregates()
    assert "success_rate_50" in short and "success_rate_100" not in short


def test_recurrent_and_window_choose_the_same_first_k_actions():
    K = 8
    model = tiny_model("s4dm", "Hopper-v5")
    actions = {}
    for context in ("recurrent", K):
        log: list = []
        evaluate(
            model,
            n_episodes=3,
            seed=3,
            context=context,
            max_episode_steps=K,
            env_fn=lambda log=log: RecordSteps(make_env("Hopper-v5", max_episode_steps=K), log),
            progress=False,
        )
        actions[context] = [np.stack(ep["actions"]) for ep in log[:3]]
    for rec, win in zip(actions["recurrent"], actions[K]):
        assert rec.shape == win.shape == (K, 3)
        np.testing.assert_allclose(rec, win, atol=1e-4)
    assert not np.allclose(actions["recurrent"][0][0], actions["recurrent"][0][1])  # the actions do change


class Breaks(gym.Wrapper):
    """Raises inside `step` (how="raise") or returns a NaN state (how="nan") at step `at` of each episode."""

    def __init__(self, env: gym.Env, how: str | None, at: int = 3) -> None:
        super().__init__(env)
        self.how, self.at, self.t = how, at, 0

    def reset(self, **kwargs):
        self.t = 0
        return self.env.reset(**kwargs)

    def step(self, action):
        self.t += 1
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self.t == self.at and self.how == "raise":
            raise RuntimeError("mujoco: simulation became unstable (test fault)")
        if self.t == self.at and self.how == "nan":
            obs = np.full_like(obs, np.nan)
        return obs, reward, terminated, truncated, info


def test_a_fault_ends_its_episode_only():
    hows = iter([None, "raise", None, "nan"])

    def env_fn():
        return Breaks(make_env("FetchReach-v4", max_episode_steps=20), next(hows))

    result = evaluate(tiny_model("dt", "FetchReach-v4"), n_episodes=4, env_fn=env_fn, progress=False)
    ok0, raised, ok2, nan = result.episodes
    assert raised.length == 3 and "RuntimeError" in raised.fault and "test fault" in raised.fault
    assert nan.length == 3 and "non-finite" in nan.fault
    assert ok0.fault is None and ok2.fault is None and ok0.length == ok2.length == 20
    assert all(math.isfinite(e.episode_return) for e in result.episodes)
    assert result.aggregates()["faults"] == 2


def test_a_finished_copy_is_not_stepped_again():
    """Each copy plays its own episode and stops: no auto-reset episodes in copies that ended early."""
    log: list = []
    limits = iter([3, 6, 9, 12])  # each copy's own time limit, so the episodes end at different steps

    def env_fn():
        return RecordSteps(make_env("Hopper-v5", max_episode_steps=next(limits)), log)

    result = evaluate(tiny_model("s4dm", "Hopper-v5"), n_episodes=4, env_fn=env_fn, progress=False)
    assert [e.length for e in result.episodes] == [3, 6, 9, 12]
    assert [len(ep["actions"]) for ep in log] == [3, 6, 9, 12]  # one reset per copy, and only its own steps


def test_bad_arguments_say_what_is_wrong():
    fetch = tiny_model("bc", "FetchReach-v4")
    with pytest.raises(ValueError, match="state_dim=16.*Hopper-v5"):
        evaluate(fetch, env_id="Hopper-v5", n_episodes=1, progress=False)
    with pytest.raises(ValueError, match="n_episodes"):
        evaluate(fetch, n_episodes=0, progress=False)
    with pytest.raises(ValueError, match="max_episode_steps"):
        evaluate(fetch, n_episodes=1, max_episode_steps=-5, progress=False)
    with pytest.raises(ValueError, match="context"):
        evaluate(fetch, n_episodes=1, context="window", progress=False)
    with pytest.raises(ValueError, match="no recurrent mode"):
        evaluate(tiny_model("dt", "Hopper-v5"), env_id="Hopper-v5", context="recurrent", progress=False)
    with pytest.raises(ValueError, match="unknown environment"):
        evaluate(fetch, env_id="Pong-v5", progress=False)


@pytest.mark.parametrize("how", ["load_state_dict", "param_data_copy"])
def test_evaluate_acts_with_weights_written_in_place(how):
    """The evaluator after `load_state_dict` or `param.data.copy_` (which no version counter sees) plays the
    episodes of the model whose weights were written, not those of the weights its step caches were built from."""
    import torch

    torch.manual_seed(0)
    model = tiny_model("s4dm", "Hopper-v5")
    torch.manual_seed(1)
    other = tiny_model("s4dm", "Hopper-v5")
    kwargs = dict(n_episodes=2, target_return=3600, seed=5, progress=False)
    first = [e.episode_return for e in evaluate(model, **kwargs).episodes]  # builds the step caches
    expected = [e.episode_return for e in evaluate(other, **kwargs).episodes]
    assert first != expected
    if how == "load_state_dict":
        model.load_state_dict(other.state_dict())
    else:
        with torch.no_grad():
            for p, q in zip(model.parameters(), other.parameters()):
                p.data.copy_(q.data)
    assert [e.episode_return for e in evaluate(model, **kwargs).episodes] == expected


def test_an_evaluation_during_training_shows_one_progress_bar(tmp_path, capsys):
    """DecisionTrainer.evaluate: one bar for the whole evaluation (both targets), on the main process, over
    targets x horizon steps; the per-rollout bars of `evaluate` do not appear."""
    from transformers import TrainingArguments

    from hf_s4dm.training import DecisionTrainer

    model = BehaviorCloningModel(BehaviorCloningConfig(state_dim=11, act_dim=3, hidden_size=8, env_id="Hopper-v5"))
    unit_statistics(model.config)
    rollout_kwargs = dict(env_id="Hopper-v5", n_episodes=2, target_returns=[3600.0, 1800.0], seed=0,
                          context="recurrent", max_episode_steps=15)  # fmt: skip
    args = TrainingArguments(output_dir=str(tmp_path), report_to="none", use_cpu=True, disable_tqdm=False)
    trainer = DecisionTrainer(model=model, args=args, rollout_kwargs=rollout_kwargs)
    capsys.readouterr()
    metrics = trainer.evaluate()
    err = capsys.readouterr().err
    assert metrics["eval_episodes"] == 2 and "eval_return_mean_target1" in metrics
    bars = {line.split(":")[0].strip() for line in err.replace("\r", "\n").splitlines() if "%|" in line}
    assert bars == {"rollouts at step 0"}, err  # one bar; the per-rollout ("eval bc Hopper-v5") bars stay off
    assert "/30 [" in err  # its total: 2 targets x 15 steps


def test_auto_context_is_the_training_context():
    """S4DM trained on K-step segments (config.context_length = K, as the collator writes it) acts over a K-step
    window by default, not as a whole-episode recurrence; trained on whole episodes (0) it acts recurrently."""
    import torch

    torch.manual_seed(0)
    model = tiny_model("s4dm", "Hopper-v5")
    kwargs = dict(n_episodes=2, target_return=3600, seed=3, progress=False)
    window = [e.episode_return for e in evaluate(model, context=5, **kwargs).episodes]
    recurrent = [e.episode_return for e in evaluate(model, context="recurrent", **kwargs).episodes]
    assert window != recurrent
    model.config.context_length = 5
    auto = evaluate(model, **kwargs)
    assert auto.context == "5" and [e.episode_return for e in auto.episodes] == window
    model.config.context_length = 0
    assert [e.episode_return for e in evaluate(model, **kwargs).episodes] == recurrent


# ------------------------------------------------------------------ DecisionPolicy, the public policy


@pytest.mark.parametrize("kind", ["s4dm", "dt", "bc"])
def test_policy_plays_the_episodes_the_evaluator_plays(tmp_path, kind):
    """`DecisionPolicy.from_pretrained(folder)` driving one real Hopper-v5 env at a time, with the reward of each
    step handed back, chooses the actions `evaluate` chose for the same seeds (a batch of envs), and so earns
    the same returns."""
    import torch

    torch.manual_seed(0)
    model = tiny_model(kind, "Hopper-v5")
    model.config.state_mean = [0.1 * i for i in range(11)]  # statistics that change the inputs
    model.config.state_std = [1.0 + 0.05 * i for i in range(11)]
    model.config.target_returns = [3600.0, 1800.0]
    model.config.context_length = 5
    model.save_pretrained(tmp_path)
    log: list = []
    result = evaluate(
        AutoModel.from_pretrained(tmp_path), n_episodes=2, seed=11, max_episode_steps=30, progress=False,
        env_fn=lambda: RecordSteps(make_env("Hopper-v5", max_episode_steps=30), log),
    )  # fmt: skip
    policy = DecisionPolicy.from_pretrained(str(tmp_path))
    assert policy.target_return == 3600.0 and policy.context == ("recurrent" if kind == "bc" else 5)
    for i, episode in enumerate(result.episodes):
        env = make_env("Hopper-v5", max_episode_steps=30)
        obs, _ = env.reset(seed=11 + i)
        policy.reset()
        reward, total, actions = None, 0.0, []
        for _ in range(30):
            action = policy.act(obs, reward)
            assert action.shape == (3,) and action.dtype == np.float32
            actions.append(action.astype(np.float64))
            obs, reward, terminated, truncated, _ = env.step(action.astype(np.float64))
            total += float(reward)
            if terminated or truncated:
                break
        env.close()
        np.testing.assert_allclose(np.stack(actions), np.stack(log[i]["actions"]), rtol=0, atol=1e-6)
        assert total == pytest.approx(episode.episode_return, abs=1e-6)


def test_policy_without_statistics_says_what_to_pass(tmp_path):
    """A checkpoint whose config has no state statistics (a stock DT from elsewhere) is refused, naming the
    three fields, unless the caller passes them; then it acts."""
    model = tiny_model("dt", "Hopper-v5", statistics=False)
    model.save_pretrained(tmp_path)
    with pytest.raises(ValueError, match="state_mean=..., state_std=..., return_scale=..."):
        DecisionPolicy.from_pretrained(str(tmp_path), target_return=3600)
    with pytest.raises(ValueError, match="state_mean"):
        evaluate(AutoModel.from_pretrained(tmp_path), n_episodes=1, progress=False)
    with pytest.raises(ValueError, match="target_return"):
        DecisionPolicy.from_pretrained(str(tmp_path), state_mean=[0.0] * 11, state_std=[1.0] * 11, return_scale=1000)
    policy = DecisionPolicy.from_pretrained(
        str(tmp_path), target_return=3600, state_mean=[0.0] * 11, state_std=[1.0] * 11, return_scale=1000
    )
    obs, _ = make_env("Hopper-v5").reset(seed=0)
    assert policy.act(obs).shape == (3,)
    policy.reset(seed=0)
    assert policy.act(np.stack([obs, obs])).shape == (2, 3)  # a batch of observations: a batch of actions
    with pytest.raises(ValueError, match="11 entries|state_dim"):
        DecisionPolicy(model, target_return=1.0, state_mean=[0.0] * 3, state_std=[1.0] * 3, return_scale=1.0)


def test_policy_flattens_a_fetch_goal_observation():
    """A raw Fetch dict observation acts as its flattened state (observation ⊕ achieved_goal ⊕ desired_goal)."""
    from hf_s4dm.envs.fetch import flatten_goal_observation

    model = tiny_model("bc", "FetchReach-v4")
    env = gym.make("FetchReach-v4")
    raw, _ = env.reset(seed=0)
    env.close()
    as_dict = DecisionPolicy(model, target_return=0.0).act(raw)
    flat = DecisionPolicy(model, target_return=0.0).act(flatten_goal_observation(raw))
    assert as_dict.shape == (4,)
    np.testing.assert_array_equal(as_dict, flat)


def test_start_targets_are_the_quantile_of_the_nearest_starts():
    """At each grid point the table holds the quantile of the returns of the k starts nearest to it, and reads
    between grid points by interpolation, flat beyond the data's range."""
    from hf_s4dm.evaluation import StartTargets

    rng = np.random.default_rng(0)
    d = rng.uniform(0.0, 0.4, 300)
    r = -15.0 * d + rng.normal(0.0, 0.3, 300)  # returns fall with the start distance, as in Fetch
    t = StartTargets.from_starts(d, r, quantile=0.9, neighbours=20)
    for g, got in zip(t.distances[::7], t.returns[::7]):
        nearest = sorted(range(300), key=lambda i: (abs(d[i] - g), i))[:20]
        assert got == pytest.approx(np.quantile(r[nearest], 0.9))
    assert t.distances[0] == d.min() and t.distances[-1] == d.max()
    # a near start is asked for more than a far one, and more than the data's mean there
    near, far = t(np.array([[0.0] * 4 + [0.05, 0, 0], [0.0] * 4 + [0.35, 0, 0]]))
    assert near > far
    assert near > np.mean(r[np.abs(d - 0.05) < 0.02])
    beyond = t(np.array([[0.0] * 3 + [9.0, 0, 0]]))[0]
    assert beyond == pytest.approx(t.returns[-1])
    with pytest.raises(ValueError, match="300 start distances but 299"):
        StartTargets.from_starts(d, r[:-1])
    with pytest.raises(ValueError, match="finite"):
        StartTargets.from_starts(np.r_[d[:-1], np.nan], r)
    with pytest.raises(ValueError, match="quantile"):
        StartTargets.from_starts(d, r, quantile=1.5)
    with pytest.raises(ValueError, match="fewer than neighbours"):
        StartTargets.from_starts(d[:5], r[:5], neighbours=10)
    with pytest.raises(ValueError, match="flattened goal observations"):
        t(np.zeros((2, 5)))


def test_each_fetch_copy_is_asked_for_its_own_start_target(tmp_path, monkeypatch):
    """A table read from a real Minari Fetch dataset gives every evaluated copy the target of its own first
    observation (recomputed here from a fresh reset with the same seed); the policy starts each copy's
    returns-to-go there and lowers them by its rewards."""
    import minari

    from hf_s4dm.data.collect import collect
    from hf_s4dm.envs.fetch import goal_distance
    from hf_s4dm.evaluation import StartTargets

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    collect("FetchReach-v4", "random", n_episodes=12, dataset_id="hf_s4dm/fetchreach/starts-v0", seed=5,
            max_episode_steps=10, progress=False)  # fmt: skip
    # recorded with Minari's sparse reward, relabelled dense (−distance) as training would
    targets = StartTargets.from_dataset(
        "hf_s4dm/fetchreach/starts-v0", quantile=0.5, neighbours=3, reward_type="dense"
    )
    # the same table from Minari's own episodes (dict observations), dense returns recomputed from the goals
    starts, returns = [], []
    for ep in minari.load_dataset("hf_s4dm/fetchreach/starts-v0").iterate_episodes():
        o = ep.observations
        starts.append(goal_distance(o["achieved_goal"][0], o["desired_goal"][0]))
        returns.append(-goal_distance(o["achieved_goal"][1:], o["desired_goal"][1:]).sum())
    again = StartTargets.from_starts(np.array(starts), np.array(returns), quantile=0.5, neighbours=3)
    np.testing.assert_allclose(targets.returns, again.returns, rtol=1e-5)
    np.testing.assert_allclose(targets.distances, again.distances, rtol=1e-6)

    model = tiny_model("s4dm", "FetchReach-v4")
    result = evaluate(model, n_episodes=3, seed=40, target_return=targets, max_episode_steps=5, progress=False)
    env = make_env("FetchReach-v4")
    firsts = np.stack([env.reset(seed=40 + i)[0] for i in range(3)])
    env.close()
    expected = targets(firsts)
    assert len(set(expected.round(6))) == 3  # three different starts, three different targets
    np.testing.assert_allclose([e.target_return for e in result.episodes], expected)
    assert result.target_return == pytest.approx(expected.mean())
    assert result.target_rule == "start q0.5 of 3 nearest"
    policy = DecisionPolicy(model, target_return=targets)
    policy.act(firsts)
    np.testing.assert_allclose(policy._rtg[:, 0], expected / model.config.return_scale, rtol=1e-6)
    policy.act(firsts, reward=np.array([-0.1, -0.2, -0.3]))
    np.testing.assert_allclose(
        policy._rtg[:, 0], (expected - [-0.1, -0.2, -0.3]) / model.config.return_scale, rtol=1e-5
    )
    with pytest.raises(ValueError, match="must return 3 finite targets"):
        DecisionPolicy(model, target_return=lambda obs: np.zeros(2)).act(firsts)


@pytest.mark.parametrize("kind", ["s4dm", "dt", "bc"])
def test_a_linear_action_head_acts_inside_the_action_box(kind):
    """`--action_tanh false` builds each model with a linear action head; the policy clips its output to
    [-1, 1] before playing it and before feeding it back as the next step's action token."""
    from hf_s4dm.training.arguments import build_model, parse_args

    model_args = parse_args(["--model_type", kind, "--action_tanh", "false", "--hidden_size", "32", "--n_layer", "1"])[0]
    model = build_model(model_args, state_dim=11, act_dim=3, max_ep_len=1000, max_length=20)
    assert model.config.action_tanh is False
    assert not any(isinstance(m, torch.nn.Tanh) for m in model.predict_action.modules())
    with torch.no_grad():  # the head asks for +4 on the first joint, far outside the box
        model.predict_action[0].bias.copy_(torch.tensor([4.0, 0.0, 0.0]))
    model.config.env_id = "Hopper-v5"
    unit_statistics(model.config)
    model.eval()
    env = make_env("Hopper-v5")
    obs, _ = env.reset(seed=0)
    policy = DecisionPolicy(model, target_return=3600.0, context="recurrent" if kind != "dt" else 20)
    policy.reset()
    raw = model.predict_action[0](torch.zeros(1, 32))[0]
    assert raw[0] > 1.0  # so the clip below is what keeps the action inside
    for _ in range(3):
        action = policy.act(obs)
        assert np.all(np.abs(action) <= 1.0) and action[0] == 1.0
        fed = policy._actor.prev if kind != "dt" else policy._actor.actions[-1]
        assert float(fed.abs().max()) <= 1.0
        obs, reward, *_ = env.step(action)
    env.close()
