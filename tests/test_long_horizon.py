"""The long-horizon environments: graph shortest path and delayed credit, their data and their evaluation."""

from __future__ import annotations

import itertools

import gymnasium as gym
import numpy as np
import pytest
import torch

import hf_s4dm  # noqa: F401  (registers the environments)
from hf_s4dm import S4DecisionConfig, S4DecisionModel
from hf_s4dm.data import DecisionTrajectoryCollator, collect, from_minari, summarize
from hf_s4dm.envs import get_spec, make_env
from hf_s4dm.envs.delayed_credit import HORIZONS, DelayedCreditEnv, delayed_credit_id
from hf_s4dm.envs.graph import GRAPH_ENV_ID, GraphShortestPathEnv, shortest_path_lengths
from hf_s4dm.evaluation import evaluate


def _run(env: gym.Env, policy, seed: int):
    obs, info = env.reset(seed=seed)
    policy.reset(seed)
    observations, rewards, infos = [obs], [], [info]
    while True:
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        observations.append(obs)
        rewards.append(reward)
        infos.append(info)
        if terminated or truncated:
            return np.stack(observations), np.array(rewards), terminated, truncated, infos


def test_registered_on_import_and_match_their_specs():
    for env_id in [GRAPH_ENV_ID, *(delayed_credit_id(T) for T in HORIZONS)]:
        assert env_id in gym.registry
        spec = get_spec(env_id)
        env = make_env(env_id)
        assert env.observation_space.shape == (spec.state_dim,)
        assert env.action_space.shape == (spec.act_dim,)
        env.close()


@pytest.mark.parametrize("horizon", [100, 1000])
def test_delayed_credit_episode_structure(horizon):
    env = make_env(delayed_credit_id(horizon))
    policy = env.unwrapped.make_behavior_policy(seed=0)
    obs, rewards, terminated, truncated, infos = _run(env, policy, seed=3)
    n = env.unwrapped.n_cues
    cue = infos[0]["cue"]
    assert len(rewards) == horizon and terminated and not truncated  # ends itself, no TimeLimit flag
    assert obs[0, :n].argmax() == cue and obs[0, :n].sum() == 1
    assert not obs[1:, :n].any()  # the cue is seen at t = 0 only
    assert obs[horizon - 1, -1] == 1 and not obs[: horizon - 1, -1].any()  # answer flag at the last step only
    distractors = obs[1 : horizon - 1, n : 2 * n]
    assert (distractors.sum(1) == 1).all() and len(np.unique(distractors.argmax(1))) == n
    assert set(rewards[:-1]) == {0.0} and infos[-1]["is_success"] == bool(rewards[-1] == 1.0)


def test_delayed_credit_judges_only_the_final_argmax():
    env = DelayedCreditEnv(horizon=5)
    obs, info = env.reset(seed=0)
    cue = info["cue"]
    wrong = (cue + 1) % env.n_cues
    for _ in range(4):  # intermediate actions, even "right" ones, earn nothing
        one_hot = np.eye(env.n_cues)[cue]
        obs, reward, terminated, _, _ = env.step(one_hot)
        assert reward == 0.0 and not terminated
    _, reward, terminated, _, info = env.step(np.eye(env.n_cues)[wrong] * 0.3)
    assert terminated and reward == 0.0 and info["is_success"] is False
    env.reset(seed=0)
    for _ in range(4):
        env.step(np.zeros(env.n_cues))
    _, reward, _, _, info = env.step(np.eye(env.n_cues)[cue] - 0.5)
    assert reward == 1.0 and info["is_success"] is True
    with pytest.raises(RuntimeError, match="after the episode ended"):
        env.step(np.zeros(env.n_cues))


def test_delayed_credit_behaviour_succeeds_about_half_the_time():
    env = DelayedCreditEnv(horizon=10)
    policy = env.make_behavior_policy(seed=0)
    success = [_run(env, policy, seed)[1][-1] for seed in range(400)]
    assert 0.43 < np.mean(success) < 0.57
    # answers are ±1 one-hots, the waiting action is zero
    obs, _ = env.reset(seed=1)
    policy.reset(1)
    assert not policy(obs).any()


@pytest.mark.parametrize(
    "kwargs, match",
    [({"horizon": 1}, "horizon"), ({"n_cues": 1}, "n_cues"), ({"cue_steps": 0}, "cue_steps")],
)
def test_delayed_credit_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DelayedCreditEnv(**kwargs)
    env = DelayedCreditEnv(horizon=10)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="4 finite numbers"):
        env.step(np.array([np.nan, 0, 0, 0]))


def _floyd_warshall(adjacency: np.ndarray) -> np.ndarray:
    n = len(adjacency)
    d = np.where(adjacency, 1.0, np.inf)
    np.fill_diagonal(d, 0.0)
    for k, i, j in itertools.product(range(n), repeat=3):
        d[i, j] = min(d[i, j], d[i, k] + d[k, j])
    return d


def test_graph_distances_and_a_shortest_path_walker():
    env = GraphShortestPathEnv()
    dist = _floyd_warshall(env.adjacency)
    for goal in range(env.n_nodes):
        bfs = shortest_path_lengths(env.adjacency, goal).astype(float)
        bfs[bfs < 0] = np.inf
        np.testing.assert_array_equal(bfs, dist[:, goal])
    # the graph of the paper's size: 20 nodes, about 0.1 * 19 out-edges per node
    assert env.n_nodes == 20 and 0.05 < env.adjacency.mean() < 0.15
    wrapped = make_env(GRAPH_ENV_ID)
    for seed in range(20):
        obs, info = wrapped.reset(seed=seed)
        start, goal = int(obs[:20].argmax()), int(obs[20:].argmax())
        assert info["shortest_path"] == dist[start, goal] >= 1
        steps, ret = 0, 0.0
        while True:
            node = int(obs[:20].argmax())
            nxt = min(np.flatnonzero(env.adjacency[node]), key=lambda m: dist[m, goal])
            obs, reward, terminated, truncated, step_info = wrapped.step(np.eye(20)[nxt])
            steps, ret = steps + 1, ret + reward
            if terminated or truncated:
                break
        assert terminated and step_info["is_success"] and steps == info["shortest_path"]
        assert ret == -(steps - 1)


def test_graph_random_walk_and_invalid_moves():
    env = make_env(GRAPH_ENV_ID)
    policy = env.unwrapped.make_behavior_policy(seed=0)
    lengths, shortest, arrived = [], [], []
    for seed in range(200):
        obs, rewards, terminated, truncated, infos = _run(env, policy, seed)
        assert terminated != truncated and len(rewards) <= 20
        arrived.append(terminated)
        lengths.append(len(rewards))
        shortest.append(infos[0]["shortest_path"])
        moves = obs[1:, :20].argmax(1)
        prev = obs[:-1, :20].argmax(1)
        adjacency = env.unwrapped.adjacency
        assert all(adjacency[a, b] or a == b for a, b in zip(prev, moves))  # only along edges
    lengths, shortest, arrived = map(np.array, (lengths, shortest, arrived))
    assert (lengths[arrived] >= shortest[arrived]).all()
    assert 0.2 < arrived.mean() < 0.9 and lengths[arrived].mean() > shortest[arrived].mean()
    # a move that is not an edge stays put and costs -1
    inner = env.unwrapped
    obs, _ = env.reset(seed=0)
    node = int(obs[:20].argmax())
    non_edge = next(m for m in range(20) if not inner.adjacency[node, m] and m != node and m != inner.goal)
    obs, reward, terminated, _, _ = env.step(np.eye(20)[non_edge])
    assert int(obs[:20].argmax()) == node and reward == -1.0 and not terminated


def test_collect_behavior_data_trains_through_the_collator(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    dataset = collect(
        delayed_credit_id(100), "behavior", n_episodes=12, dataset_id="test/dc100/behavior-v0", progress=False
    )
    episodes = from_minari(dataset, progress=False)
    summary = summarize(episodes)
    assert summary.n_episodes == 12 and summary.n_steps == 1200 and summary.return_max <= 1.0
    assert all(len(r) == 100 and r[-1] in (0.0, 1.0) for r in episodes["rewards"])
    with pytest.raises(ValueError, match="make_behavior_policy"):
        collect("Hopper-v5", "behavior", n_episodes=1, dataset_id="test/hopper/behavior-v0", progress=False)
    collator = DecisionTrajectoryCollator(episodes, context_length=None, return_scale=1.0, max_ep_len=100)
    config = S4DecisionConfig(
        state_dim=9,
        act_dim=4,
        hidden_size=16,
        n_layer=1,
        d_state=8,
        mode="diag",
        token_layout="fused",
        max_ep_len=100,
        max_length=100,
    )
    collator.write_to_config(config)
    batch = collator([{"episode": i, "start": 0} for i in range(4)])
    out = S4DecisionModel(config)(**{k: v for k, v in batch.items() if k != "labels"})
    assert out.action_preds.shape == (4, 100, 4)
    # the answer step's label is a ±1 one-hot, every other label the zero "wait" action
    labels = batch["labels"]
    assert torch.all(labels[:, :-1] == 0) and torch.all(labels[:, -1].abs() == 1)


def test_evaluate_reports_success_on_delayed_credit():
    config = S4DecisionConfig(
        state_dim=9,
        act_dim=4,
        hidden_size=16,
        n_layer=1,
        d_state=8,
        mode="diag",
        token_layout="fused",
        max_ep_len=100,
        env_id=delayed_credit_id(100),
    )
    torch.manual_seed(0)
    result = evaluate(  # an untrained model: no data statistics, so the states go in as they are
        S4DecisionModel(config), n_episodes=8, target_return=1.0, progress=False, state_mean=[0.0] * 9,
        state_std=[1.0] * 9,
    )  # fmt: skip
    aggregates = result.aggregates()
    assert aggregates["episodes"] == 8 and aggregates["length_mean"] == 100
    successes = [e.success for e in result.episodes]
    assert all(s is not None for s in successes)
    assert aggregates["success_rate"] == pytest.approx(np.mean(successes))
    assert aggregates["return_mean"] == pytest.approx(aggregates["success_rate"])  # return 1 = success


def test_long_horizon_sweep_records_what_its_runs_measured(tmp_path, monkeypatch):
    """One tiny real run of benchmarks/long_horizon.py: the table's cell is the success recounted from the
    run's own rollouts.jsonl, and a second invocation resumes instead of re-training. The sweep runs in this
    process through its command-line entry point; its training is a subprocess, as for a user."""
    import json

    from benchmarks import long_horizon

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    argv = ["--horizons", "100", "--seeds", "0", "--models", "s4dm", "--no-graph", "--quick", "--eval-episodes",
            "6", "--out", str(tmp_path / "out")]  # fmt: skip
    assert long_horizon.main(argv) == 0
    rows = [json.loads(x) for x in (tmp_path / "out" / "results.jsonl").read_text().splitlines()]
    assert len(rows) == 1 and rows[0]["model"] == "s4dm" and rows[0]["horizon"] == 100
    run_dir = tmp_path / "out" / "runs" / "DelayedCredit-T100-v0-s4dm-s0"
    episodes = json.loads((run_dir / "rollouts.jsonl").read_text().splitlines()[-1])["episodes"]
    assert len(episodes) == 6 and all(e["length"] == 100 for e in episodes)
    success = np.mean([bool(e["success"]) for e in episodes])
    assert rows[0]["success_rate"] == pytest.approx(success) and rows[0]["peak_rss_mb"] > 100
    table = (tmp_path / "out" / "README.md").read_text()
    assert f"| t = 0 | 100 | s4dm | recurrent | 1 | {success:.2f} | 30 |" in table
    assert (tmp_path / "out" / "long_horizon.png").stat().st_size > 1000
    long_horizon.main(argv)
    assert len((tmp_path / "out" / "results.jsonl").read_text().splitlines()) == 1


def test_plateau_probe_trains_each_cell_and_tabulates(tmp_path, monkeypatch, capsys):
    """benchmarks/long_horizon_probe.py on a real 40-episode T = 100 dataset: both loss kinds and both
    normalisations train, accuracies are fractions of the 64 fresh episodes, and the table has a row per cell."""

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    from benchmarks import long_horizon_probe
    argv = ["--horizon", "100", "--steps", "20", "--eval-every", "10", "--episodes", "40", "--seed", "0"]
    results = long_horizon_probe.main(argv + ["--cells", "ln-all", "noln-answer"])
    assert [r["cell"] for r in results] == ["ln-all", "noln-answer"]
    for r in results:
        assert [s for s, _ in r["curve"]] == [10, 20]
        assert all(0.0 <= acc <= 1.0 and (acc * 64).is_integer() for _, acc in r["curve"])
    table = capsys.readouterr().out
    assert "| ln-all |" in table and "| noln-answer |" in table
    with pytest.raises(SystemExit):
        long_horizon_probe.parse_args(["--steps", "0"])


def test_long_horizon_s4dm_variants_reach_the_model_config(tmp_path):
    """The sweep's S4DM arguments, parsed by hf-s4dm train: the default keeps the layer norms and 64 states,
    s4dm-n256-noln turns both layer norms off and uses 256 states; both build a model with those settings."""
    import argparse

    from benchmarks import long_horizon
    from hf_s4dm.training import arguments as train

    args = argparse.Namespace(quick=True, max_steps=None, eval_episodes=5, dt_long_max=1000, target=lambda e: 1.0)
    built = {}
    for model in ("s4dm", "s4dm-n256-noln"):
        argv = long_horizon.run_argv("DelayedCredit-T100-v0", 100, model, 0, "unused", tmp_path / model, args)
        model_args = train.parse_args(argv)[0]
        built[model] = train.build_model(model_args, state_dim=9, act_dim=4, max_ep_len=100, max_length=100)
    plain, raw = built["s4dm"].config, built["s4dm-n256-noln"].config
    assert (plain.d_state, plain.embed_layer_norm, plain.prenorm) == (64, True, True)
    assert (raw.d_state, raw.embed_layer_norm, raw.prenorm) == (256, False, False)
    assert isinstance(built["s4dm"].embed_ln, torch.nn.LayerNorm)
    assert not isinstance(built["s4dm-n256-noln"].embed_ln, torch.nn.LayerNorm)


def test_long_horizon_curriculum_trains_both_stages_and_reuses_the_first(tmp_path, monkeypatch, capsys):
    """s4dm-n256-noln-warm at T = 1000 (--quick): the T = 100 s4dm-n256-noln stage trains once and gets its own
    row, the T = 1000 run starts from its checkpoint (grown embedding, its normalisation), the table shows both
    stages, and a second sweep reuses everything. -stretch's runs differ only in their flags (checked here on
    `curriculum_flags`; what --init_time_scale does to Δ is test_training's)."""
    import json

    from safetensors.torch import load_file

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    out = tmp_path / "out"
    from benchmarks import long_horizon

    argv = ["--horizons", "1000", "--seeds", "0", "--models", "s4dm-n256-noln-warm", "--no-graph", "--quick",
            "--eval-episodes", "2", "--out", str(out)]  # fmt: skip
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    assert long_horizon.main(argv) == 0
    rows = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    assert [(r["model"], r["horizon"]) for r in rows] == [("s4dm-n256-noln", 100), ("s4dm-n256-noln-warm", 1000)]
    first, second = out / "runs" / "DelayedCredit-T100-v0-s4dm-n256-noln-s0", out / "runs" / (
        "DelayedCredit-T1000-v0-s4dm-n256-noln-warm-s0"
    )
    assert rows[1]["warm_from"] == first.name and rows[1]["warm_train_steps"] == 30
    a, b = (json.loads((p / "config.json").read_text()) for p in (first, second))
    # the second stage kept the first's normalisation: its own dataset's statistics differ (cue 10x rarer)
    assert (a["max_ep_len"], b["max_ep_len"]) == (100, 1000) and b["state_std"] == a["state_std"]
    wa, wb = load_file(first / "model.safetensors"), load_file(second / "model.safetensors")
    assert wb["embed_timestep.weight"].shape[0] == 1000 and wa.keys() == wb.keys()
    assert b["dt_min"] == a["dt_min"]
    from benchmarks.long_horizon import curriculum_flags

    assert curriculum_flags("s4dm-n256-noln-warm", 1000, first) == ["--init_from", str(first)]
    assert curriculum_flags("s4dm-n256-noln-stretch", 1000, first) == [
        "--init_from", str(first), "--init_time_scale", "10",
    ]  # fmt: skip
    table = (out / "README.md").read_text()
    assert "| t = 0 | 1000 | s4dm-n256-noln-warm | recurrent | 1 |" in table and "30 at T = 100, then 30" in table
    capsys.readouterr()
    long_horizon.main(argv)
    again = capsys.readouterr().out
    assert len((out / "results.jsonl").read_text().splitlines()) == 2 and "warm start for T=" not in again

    # the read-out diagnostic on the T = 100 checkpoint at T = 1000: one row per Δ scale, on 4 held-out episodes
    from benchmarks import long_horizon_decode
    argv = ["--checkpoints", str(first), "--horizon", "1000", "--episodes", "16", "--dataset-episodes", "40",
            "--scales", "1", "10", "--out", str(tmp_path / "decode.md")]  # fmt: skip
    results = long_horizon_decode.main(argv)
    assert [r["scale"] for r in results] == [1.0, 10.0]
    for r in results:
        assert 0 <= r["answer_right"] <= 1 and (r["answer_right"] * 16).is_integer()
        assert 0 <= r["decodable"] <= 1 and (r["decodable"] * 4).is_integer()
    assert (tmp_path / "decode.md").read_text().count("\n| ") == 3  # header + 2 rows
    with pytest.raises(SystemExit):
        long_horizon_decode.main(["--checkpoints", str(tmp_path / "nowhere"), "--horizon", "1000"])
