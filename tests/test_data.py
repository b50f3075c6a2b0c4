"""Trajectory data: collection into real Minari datasets, conversion, validation, summary and the collator."""

from __future__ import annotations

import argparse
import json

import datasets
import minari
import numpy as np
import pytest
import torch
import transformers
from accelerate.data_loader import prepare_data_loader, skip_first_batches

from hf_s4dm.data import (
    BATCH_KEYS,
    DecisionTrajectoryCollator,
    TrajectorySegments,
    collect,
    episodes_to_dataset,
    from_hub,
    from_minari,
    get_metadata,
    summarize,
)
from hf_s4dm.data import cli as data_cli
from hf_s4dm.envs import MixturePolicy, RandomPolicy

HOPPER_ID = "hf_s4dm/hopper/test-v0"
FETCH_ID = "hf_s4dm/fetchpush/test-v0"


@pytest.fixture(scope="module")
def minari_root(tmp_path_factory):
    """Every Minari dataset of this module lives in a temporary MINARI_DATASETS_PATH."""
    with pytest.MonkeyPatch.context() as mp:
        root = tmp_path_factory.mktemp("minari")
        mp.setenv("MINARI_DATASETS_PATH", str(root))
        yield root


@pytest.fixture(scope="module")
def hopper(minari_root):
    collect(
        "Hopper-v5",
        "random",
        n_episodes=4,
        dataset_id=HOPPER_ID,
        seed=3,
        max_episode_steps=50,
        progress=False,
    )
    return minari.load_dataset(HOPPER_ID)


@pytest.fixture(scope="module")
def fetch(minari_root):
    import gymnasium as gym

    space = gym.spaces.Box(-1.0, 1.0, (4,), np.float32)
    # Two random components under different names: the per-episode policy record is then checkable.
    first, second = RandomPolicy(space, 0), RandomPolicy(space, 1)
    second.name = "random_b"
    policy = MixturePolicy([first, second], [0.5, 0.5], seed=0)
    collect(
        "FetchPush-v4",
        policy,
        n_episodes=3,
        dataset_id=FETCH_ID,
        seed=10,
        max_episode_steps=50,
        progress=False,
    )
    return minari.load_dataset(FETCH_ID)


def episode(T: int = 4, state_dim: int = 2, act_dim: int = 1, **overrides):
    rng = np.random.default_rng(T)
    ep = {
        "observations": rng.normal(size=(T, state_dim)).astype(np.float32),
        "actions": rng.uniform(-1, 1, size=(T, act_dim)).astype(np.float32),
        "rewards": rng.normal(size=T).astype(np.float32),
        "terminations": np.eye(1, T, T - 1, dtype=bool)[0],
        "truncations": np.zeros(T, dtype=bool),
    }
    ep.update(overrides)
    return ep


def forward_inputs(batch):
    return {k: v for k, v in batch.items() if k != "labels"}


# --- collection and conversion ------------------------------------------------------------------------------


def test_collect_writes_a_minari_dataset_that_from_minari_converts(hopper):
    assert hopper.total_episodes == 4
    assert hopper.spec.env_spec.id == "Hopper-v5"
    ds = from_minari(HOPPER_ID, progress=False)
    assert len(ds) == 4 and ds.features["observations"].shape == (None, 11)
    meta = get_metadata(ds)
    assert meta["env_id"] == "Hopper-v5" and meta["statistics"]["n_episodes"] == 4
    steps = 0
    for row, ep in zip(ds.with_format("numpy"), hopper.iterate_episodes()):
        n = len(ep.actions)
        assert len(ep.observations) == n + 1  # Minari's layout
        np.testing.assert_allclose(row["observations"], ep.observations[:-1], rtol=1e-6)
        np.testing.assert_array_equal(row["actions"], ep.actions)
        np.testing.assert_allclose(row["rewards"], ep.rewards, rtol=1e-6)
        np.testing.assert_array_equal(row["terminations"], ep.terminations)
        steps += n
    assert meta["statistics"]["n_steps"] == steps == hopper.total_steps
    # Seeds are per episode (seed + i): replaying episode 2 alone in a fresh env gives the same first state.
    assert list(ds["seed"]) == [3, 4, 5, 6]
    env = hopper.recover_environment()
    first, _ = env.reset(seed=5)
    np.testing.assert_allclose(ds.with_format("numpy")[2]["observations"][0], first, rtol=1e-6)


def test_minari_normalized_score_of_a_collected_dataset_is_the_projects(hopper, fetch):
    """Datasets written here carry Minari's reference scores: minari.get_normalized_score (a fraction) is the
    project's D4RL-normalised score / 100 for MuJoCo; Fetch gets the spec's targets of the recorded (sparse)
    reward; both state pip requirements that the installed packages meet."""
    import warnings

    from hf_s4dm.envs.specs import get_spec, normalized_score

    returns = np.array([ep.rewards.sum() for ep in hopper.iterate_episodes()])
    assert hopper.storage.metadata["ref_min_score"] == get_spec("Hopper-v5").ref_random_score
    np.testing.assert_allclose(
        100 * minari.get_normalized_score(hopper, returns), normalized_score("Hopper-v5", returns), rtol=1e-12
    )
    sparse = get_spec("FetchPush-v4", "sparse").target_returns
    meta = fetch.storage.metadata
    assert (meta["ref_min_score"], meta["ref_max_score"]) == (min(sparse), max(sparse))
    assert minari.get_normalized_score(fetch, np.array([max(sparse)])) == pytest.approx([1.0])
    assert {r.split("~=")[0] for r in hopper.storage.metadata["requirements"]} == {"gymnasium", "mujoco"}
    assert "gymnasium-robotics" in {r.split("~=")[0] for r in meta["requirements"]}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # Minari warns when an installed package misses a requirement
        fetch.recover_environment().close()


def test_a_remote_minari_id_is_downloaded_online_and_named_offline(minari_root, monkeypatch):
    """Not on this machine: offline, the error says to run `minari download ID`; online, Minari's download is
    tried (here its hub listing, the HTTP layer, answers that the remote has no such dataset)."""
    import huggingface_hub.constants
    from huggingface_hub import HfApi

    with pytest.raises(FileNotFoundError, match="offline mode.*`minari download mujoco/hopper/medium-v0`"):
        from_minari("mujoco/hopper/medium-v0", progress=False)
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", False)
    asked = []

    def list_datasets(self, *, author=None, dataset_name=None, **kwargs):
        asked.append((author, dataset_name))
        return iter([])

    monkeypatch.setattr(HfApi, "list_datasets", list_datasets)
    with pytest.raises(FileNotFoundError, match="downloading it from Minari's remote failed.*Couldn't find any"):
        from_minari("mujoco/hopper/medium-v0", progress=False)
    assert asked == [("farama-minari", "mujoco")]


def test_fetch_dicts_are_flattened_and_rewards_relabelled(fetch):
    raw = list(fetch.iterate_episodes())
    dense = from_minari(fetch, reward_type="dense", progress=False)
    sparse = from_minari(fetch, reward_type="sparse", progress=False)
    assert dense.features["observations"].shape == (None, 31)
    assert {"achieved_goal", "desired_goal"} <= set(dense.column_names)
    assert set(dense["policy"]) <= {"random", "random_b"} and len(dense["policy"]) == 3
    for row, row_sparse, ep in zip(dense.with_format("numpy"), sparse.with_format("numpy"), raw):
        obs = ep.observations
        expected = np.concatenate([obs["observation"], obs["achieved_goal"], obs["desired_goal"]], axis=1)[
            :-1
        ]
        np.testing.assert_allclose(row["observations"], expected, rtol=1e-6)
        np.testing.assert_allclose(row["achieved_goal"], obs["achieved_goal"][:-1], rtol=1e-6)
        distance = np.linalg.norm(obs["achieved_goal"][1:] - obs["desired_goal"][1:], axis=1)
        np.testing.assert_allclose(row["rewards"], -distance, rtol=1e-5)
        # FetchPush-v4 records its own sparse reward: the relabelling must reproduce the simulator's.
        np.testing.assert_array_equal(row_sparse["rewards"], ep.rewards)
    assert get_metadata(dense)["reward_type"] == "dense"


def test_hindsight_final_relabels_each_episode_to_the_goal_it_reached(fetch, hopper):
    """`hindsight="final"`: every episode as recorded, then a copy whose desired goal is where the object ended (the
    achieved goal of Minari's last observation, after the last action), in the goal columns and in the goal part of
    every observation, rewarded −‖achieved − that goal‖ after each step; the copy's last reward is then 0."""
    raw = list(fetch.iterate_episodes())
    plain = from_minari(fetch, reward_type="dense", progress=False).with_format("numpy")
    her = from_minari(fetch, reward_type="dense", hindsight="final", progress=False).with_format("numpy")
    assert len(her) == 2 * len(raw) and get_metadata(her)["hindsight"] == "final"
    for i, ep in enumerate(raw):
        original, copy = her[2 * i], her[2 * i + 1]
        for key in ("observations", "actions", "rewards", "desired_goal"):
            np.testing.assert_array_equal(original[key], plain[i][key])
        end = ep.observations["achieved_goal"][-1]
        np.testing.assert_allclose(copy["desired_goal"], np.broadcast_to(end, copy["desired_goal"].shape))
        np.testing.assert_allclose(copy["observations"][:, -3:], copy["desired_goal"])
        np.testing.assert_array_equal(copy["observations"][:, :-3], original["observations"][:, :-3])
        np.testing.assert_array_equal(copy["actions"], original["actions"])
        distance = np.linalg.norm(ep.observations["achieved_goal"][1:] - end, axis=1)
        np.testing.assert_allclose(copy["rewards"], -distance, rtol=1e-5, atol=1e-7)
        assert copy["rewards"][-1] == 0.0
        assert copy["policy"] == f"{original['policy']}+hindsight-final"
        assert copy["episode_id"] == original["episode_id"] + len(raw)
    with pytest.raises(ValueError, match="hindsight.*Fetch only"):
        from_minari(hopper, hindsight="final", progress=False)
    with pytest.raises(ValueError, match="hindsight must be None or one of"):
        from_minari(fetch, hindsight="future", progress=False)


def test_collect_mixture_of_random_and_scripted_expert(minari_root):
    # Seed 001's 90/10 datasets mix random and expert episodes; the mixture records which acted in each.
    pytest.importorskip("hf_s4dm.envs.experts")
    collect(
        "FetchPush-v4",
        "random:0.5,expert:0.5",
        n_episodes=4,
        dataset_id="hf_s4dm/fetchpush/mix-v0",
        seed=0,
        progress=False,
    )
    ds = from_minari("hf_s4dm/fetchpush/mix-v0", reward_type="dense", progress=False)
    returns = {}
    for name, rewards in zip(ds["policy"], ds.with_format("numpy")["rewards"]):
        returns.setdefault(name, []).append(float(rewards.sum()))
    assert set(returns) == {"random", "expert-fetchpush"}
    assert np.mean(returns["expert-fetchpush"]) > np.mean(returns["random"])  # the expert pushes to the goal


@pytest.mark.parametrize("which", ["hopper", "fetch"])
def test_collated_batch_runs_through_decision_transformer(which, request):
    request.getfixturevalue(which)
    ds = from_minari(HOPPER_ID if which == "hopper" else FETCH_ID, reward_type=None, progress=False)
    collator = DecisionTrajectoryCollator(
        ds, context_length=20, return_scale=1000.0 if which == "hopper" else 10.0
    )
    batch = collator([collator.segments(8, seed=0)[i] for i in range(8)])
    assert tuple(batch) == BATCH_KEYS
    config = transformers.DecisionTransformerConfig(
        state_dim=collator.state_dim,
        act_dim=collator.act_dim,
        hidden_size=32,
        n_layer=1,
        n_head=1,
        max_ep_len=1000,
    )
    collator.write_to_config(config)
    assert config.env_id == ("Hopper-v5" if which == "hopper" else "FetchPush-v4")
    out = transformers.DecisionTransformerModel(config)(**forward_inputs(batch))
    assert out.action_preds.shape == batch["labels"].shape
    assert torch.isfinite(out.action_preds).all()


@pytest.mark.parametrize("which", ["hopper", "fetch"])
def test_collated_batch_runs_through_s4dm(which, request, tmp_path):
    # S4 part: needs hf_s4dm.models.s4dm.modeling_s4dm (the S4 issue); skipped, not failed, where it is not there yet.
    modeling = pytest.importorskip("hf_s4dm.models.s4dm.modeling_s4dm")
    from hf_s4dm import S4DecisionConfig

    request.getfixturevalue(which)
    ds = from_minari(HOPPER_ID if which == "hopper" else FETCH_ID, progress=False)
    for context_length in (20, None):  # K steps, and S4DM's whole-episode mode
        collator = DecisionTrajectoryCollator(ds, context_length=context_length, padding_side="right")
        batch = collator([collator.segments(4, seed=1)[i] for i in range(4)])
        config = S4DecisionConfig(
            state_dim=collator.state_dim,
            act_dim=collator.act_dim,
            hidden_size=32,
            n_layer=1,
            d_state=16,
            max_length=64,
        )
        collator.write_to_config(config)
        out = modeling.S4DecisionModel(config)(**forward_inputs(batch))
        assert out.action_preds.shape == batch["labels"].shape
    config.save_pretrained(tmp_path)  # the statistics travel with the checkpoint's config
    reloaded = S4DecisionConfig.from_pretrained(tmp_path)
    np.testing.assert_allclose(reloaded.state_mean, collator.state_mean)
    assert reloaded.env_id == config.env_id and reloaded.return_scale == 1000.0


def test_from_hub_reads_a_local_copy_in_the_d4rl_v2_layout(hopper, tmp_path):
    eps = list(hopper.iterate_episodes())
    columns = {
        "observations": [e.observations[:-1].tolist() for e in eps],
        "actions": [e.actions.tolist() for e in eps],
        "rewards": [e.rewards.tolist() for e in eps],
        "dones": [e.terminations.tolist() for e in eps],
    }
    columns["dones"][-1][-1] = False  # an episode cut by the time limit, not terminated
    table = datasets.Dataset.from_dict(columns)
    table.to_parquet(tmp_path / "hopper-medium-v2.parquet")
    table.save_to_disk(tmp_path / "saved")
    arrow_file = next((tmp_path / "saved").glob("*.arrow"))
    for path in (tmp_path / "hopper-medium-v2.parquet", arrow_file):
        ds = from_hub(str(path), name="hopper-medium-v2", progress=False)
        assert len(ds) == len(eps) and get_metadata(ds)["env_id"] == "Hopper-v5"
        for i, row in enumerate(ds.with_format("numpy")):
            np.testing.assert_allclose(row["observations"], np.asarray(columns["observations"][i]), rtol=1e-6)
            np.testing.assert_allclose(row["actions"], np.asarray(columns["actions"][i]), rtol=1e-6)
            np.testing.assert_allclose(row["rewards"], np.asarray(columns["rewards"][i]), rtol=1e-6)
            np.testing.assert_array_equal(row["terminations"], columns["dones"][i])
        assert not ds[len(eps) - 1]["terminations"][-1] and ds[len(eps) - 1]["truncations"][-1]


# --- the collator, by hand ----------------------------------------------------------------------------------


def hand_dataset():
    ep0 = episode(
        T=4,
        observations=np.array([[0.0, 1.0], [2.0, 1.0], [4.0, 1.0], [6.0, 1.0]], np.float32),
        actions=np.array([[0.1], [0.2], [0.3], [0.4]], np.float32),
        rewards=np.array([1.0, 2.0, 3.0, 4.0], np.float32),
    )
    return episodes_to_dataset([ep0], env_id="Hand-v0", source="hand")


def test_returns_to_go_normalisation_and_masks_match_hand_values():
    ds = hand_dataset()
    collator = DecisionTrajectoryCollator(ds, context_length=3, return_scale=10.0, max_ep_len=1000)
    batch = collator([{"episode": 0, "start": 2}, {"episode": 0, "start": 0}])
    # Dimension 0: mean 3, std sqrt(5); dimension 1 is constant: std 0 + 1e-6, normalised to 0.
    std0 = np.sqrt(5.0) + 1e-6
    np.testing.assert_allclose(batch["states"][0, :, 0], [0.0, (4 - 3) / std0, (6 - 3) / std0], rtol=1e-5)
    np.testing.assert_allclose(batch["states"][1, :, 0], [-3 / std0, -1 / std0, 1 / std0], rtol=1e-5)
    np.testing.assert_allclose(batch["states"][..., 1], 0.0, atol=1e-6)
    # Returns-to-go over the whole rest of the episode (10, 9, 7, 4) / 10; left padding of 1 for start 2.
    np.testing.assert_allclose(batch["returns_to_go"][0, :, 0], [0.0, 0.7, 0.4], rtol=1e-6)
    np.testing.assert_allclose(batch["returns_to_go"][1, :, 0], [1.0, 0.9, 0.7], rtol=1e-6)
    assert batch["attention_mask"].tolist() == [[0, 1, 1], [1, 1, 1]]
    assert batch["timesteps"].tolist() == [[0, 2, 3], [0, 1, 2]]
    np.testing.assert_allclose(batch["actions"][0, :, 0], [-10.0, 0.3, 0.4], rtol=1e-6)
    np.testing.assert_allclose(batch["rewards"][0, :, 0], [0.0, 3.0, 4.0])
    torch.testing.assert_close(batch["labels"], batch["actions"])

    right = DecisionTrajectoryCollator(
        ds, context_length=3, padding_side="right", return_scale=10.0, gamma=0.5, max_ep_len=3
    )([{"episode": 0, "start": 2}])
    assert right["attention_mask"].tolist() == [[1, 1, 0]]
    # Discounted: R̂_2 = 3 + 0.5 * 4 = 5, R̂_3 = 4; timesteps clipped to max_ep_len - 1 = 2.
    np.testing.assert_allclose(right["returns_to_go"][0, :, 0], [0.5, 0.4, 0.0], rtol=1e-6)
    assert right["timesteps"].tolist() == [[2, 2, 0]]
    np.testing.assert_allclose(right["actions"][0, :, 0], [0.3, 0.4, -10.0], rtol=1e-6)

    whole = DecisionTrajectoryCollator(
        episodes_to_dataset([episode(T=4), episode(T=2)], None, "two"),
        context_length=None,
        padding_side="right",
    )
    batch = whole([row for row in whole.segments(6, seed=0)])
    assert batch["states"].shape == (6, 4, 2)  # padded to the longest episode in the batch
    assert sorted(set(batch["attention_mask"].sum(1).tolist())) <= [2, 4]


def test_write_to_config_stores_statistics_and_rejects_mismatches():
    ds = hand_dataset()
    collator = DecisionTrajectoryCollator(ds, context_length=3, return_scale=10.0)
    config = collator.write_to_config(transformers.DecisionTransformerConfig(state_dim=2, act_dim=1))
    np.testing.assert_allclose(config.state_mean, [3.0, 1.0], rtol=1e-6)
    np.testing.assert_allclose(config.state_std, [np.sqrt(5.0) + 1e-6, 1e-6], rtol=1e-6)
    assert config.return_scale == 10.0 and config.env_id == "Hand-v0"
    with pytest.raises(ValueError, match=r"config.state_dim=17 .* 2 dims"):
        collator.write_to_config(transformers.DecisionTransformerConfig(state_dim=17, act_dim=1))
    with pytest.raises(ValueError, match=r"config.act_dim=4"):
        collator.write_to_config(transformers.DecisionTransformerConfig(state_dim=2, act_dim=4))
    with pytest.raises(ValueError, match=r"max_ep_len=10"):
        collator.write_to_config(
            transformers.DecisionTransformerConfig(state_dim=2, act_dim=1, max_ep_len=10)
        )


def test_sampling_is_proportional_to_length_or_uniform():
    lengths = [1, 99]
    by_length = TrajectorySegments(lengths, 4000, seed=0, sampling="length")
    uniform = TrajectorySegments(lengths, 4000, seed=0, sampling="uniform")
    assert 0.98 < np.mean(by_length.episodes == 1) < 1.0
    assert 0.45 < np.mean(uniform.episodes == 1) < 0.55
    starts = by_length.starts[by_length.episodes == 1]
    assert starts.min() == 0 and starts.max() == 98 and abs(starts.mean() - 49) < 3  # uniform in [0, T-1]
    assert (by_length.starts[by_length.episodes == 0] == 0).all()


# --- seeds, workers, ranks, resume --------------------------------------------------------------------------


def batches(collator, segments, **loader_kwargs):
    loader = torch.utils.data.DataLoader(segments, batch_size=8, collate_fn=collator, **loader_kwargs)
    return list(loader)


def same(a, b):
    return all(torch.equal(x[k], y[k]) for x, y in zip(a, b) for k in BATCH_KEYS) and len(a) == len(b)


def test_same_seed_same_batches_and_ranks_differ(hopper):
    collator = DecisionTrajectoryCollator(from_minari(HOPPER_ID, progress=False), context_length=5)
    run = batches(
        collator, collator.segments(48, seed=7), shuffle=True, generator=torch.Generator().manual_seed(1)
    )
    again = batches(
        collator, collator.segments(48, seed=7), shuffle=True, generator=torch.Generator().manual_seed(1)
    )
    workers = batches(
        collator,
        collator.segments(48, seed=7),
        shuffle=True,
        generator=torch.Generator().manual_seed(1),
        num_workers=2,
    )
    other = batches(
        collator, collator.segments(48, seed=8), shuffle=True, generator=torch.Generator().manual_seed(1)
    )
    assert same(run, again) and same(run, workers) and not same(run, other)

    # Two ranks as the Trainer builds them: accelerate shards the same loader across processes.
    def rank(i):
        loader = torch.utils.data.DataLoader(collator.segments(48, seed=7), batch_size=8, collate_fn=collator)
        return list(prepare_data_loader(loader, num_processes=2, process_index=i, put_on_device=False))

    rank0, rank1 = rank(0), rank(1)
    assert len(rank0) == len(rank1) == 3
    assert not any(torch.equal(a["states"], b["states"]) for a, b in zip(rank0, rank1))

    # Resume: skipping the first 2 batches gives exactly the rest of the uninterrupted run.
    loader = torch.utils.data.DataLoader(collator.segments(48, seed=7), batch_size=8, collate_fn=collator)
    assert same(list(skip_first_batches(loader, 2)), list(loader)[2:])


# --- bad input ----------------------------------------------------------------------------------------------

nan_obs = episode(T=3)
nan_obs["observations"][1, 0] = np.nan
inf_reward = episode(T=3, rewards=np.array([0.0, np.inf, 1.0], np.float32))


@pytest.mark.parametrize(
    ("bad", "pattern"),
    [
        (nan_obs, r"episode 1, field 'observations': 1 non-finite value\(s\) \(NaN, first at step 1\)"),
        (inf_reward, r"episode 1, field 'rewards': .*Inf"),
        (
            episode(T=3, observations=[[1.0, 2.0], [1.0], [1.0, 2.0]]),
            r"episode 1, field 'observations': ragged",
        ),
        (episode(T=3, actions=np.zeros((2, 1), np.float32)), r"episode 1: fields disagree .*'actions': 2"),
        (episode(T=0), r"episode 1: empty episode"),
        (episode(T=3, state_dim=5), r"episode 1, field 'observations': has 5 dims .* state_dim=2"),
        (episode(T=3, act_dim=2), r"episode 1, field 'actions': has 2 dims .* act_dim=1"),
        (
            {k: v for k, v in episode(T=3).items() if k != "rewards"},
            r"episode 1: missing field\(s\) \['rewards'\]",
        ),
        (
            episode(T=3, rewards=np.zeros((3, 2), np.float32)),
            r"episode 1, field 'rewards': expected shape \(T,\)",
        ),
    ],
    ids=["nan", "inf", "ragged", "lengths", "empty", "state_dim", "act_dim", "missing", "rank"],
)
def test_bad_episodes_raise_naming_episode_and_field(bad, pattern):
    with pytest.raises(ValueError, match=r"^unit: " + pattern):
        episodes_to_dataset([episode(T=4), bad], env_id=None, source="unit")


def test_bad_files_and_arguments_raise_clear_errors(tmp_path, hopper):
    with pytest.raises(FileNotFoundError, match="no file or folder"):
        from_hub(str(tmp_path / "missing.parquet"))
    corrupt = tmp_path / "corrupt.parquet"
    corrupt.write_bytes(b"PAR1 this is not parquet")
    with pytest.raises(ValueError, match="could not read .*corrupt.parquet"):
        from_hub(str(corrupt))
    datasets.Dataset.from_dict({"observations": [[[0.0]]], "actions": [[[0.0]]]}).to_parquet(
        tmp_path / "cols.parquet"
    )
    with pytest.raises(ValueError, match=r"missing column\(s\) \['rewards', 'dones'\]"):
        from_hub(str(tmp_path / "cols.parquet"))
    bad_hub = datasets.Dataset.from_dict(
        {
            "observations": [[[0.0, 1.0]], [[0.0, np.nan]]],
            "actions": [[[0.0]]] * 2,
            "rewards": [[0.0]] * 2,
            "dones": [[True]] * 2,
        }
    )
    bad_hub.to_parquet(tmp_path / "nan.parquet")
    with pytest.raises(ValueError, match=r"nan.parquet: episode 1, field 'observations': .*NaN"):
        from_hub(str(tmp_path / "nan.parquet"))

    ragged = {
        "observations": [[[0.0, 1.0]], [[0.0, 1.0], [1.0]]],
        "actions": [[[0.0]], [[0.0], [1.0]]],
        "rewards": [[0.0], [0.0, 1.0]],
        "dones": [[1], [0, 1]],
    }
    datasets.Dataset.from_dict(ragged).to_parquet(tmp_path / "ragged.parquet")
    with pytest.raises(ValueError, match=r"ragged.parquet: episode 1, field 'observations': ragged steps"):
        from_hub(str(tmp_path / "ragged.parquet"))

    with pytest.raises(FileNotFoundError, match="not found locally"):
        from_minari("hf_s4dm/hopper/nothing-v0")
    with pytest.raises(ValueError, match="goal-conditioned"):
        from_minari(HOPPER_ID, reward_type="dense")
    with pytest.raises(ValueError, match="already exists"):
        collect("Hopper-v5", "random", n_episodes=1, dataset_id=HOPPER_ID)
    with pytest.raises(ValueError, match="n_episodes must be a positive integer"):
        collect("Hopper-v5", "random", n_episodes=0, dataset_id="hf_s4dm/hopper/none-v0")
    with pytest.raises(ValueError, match="unknown policy 'oracle'"):
        collect("Hopper-v5", "random:0.9,oracle:0.1", n_episodes=1, dataset_id="hf_s4dm/hopper/none-v0")

    ds = hand_dataset()
    for kwargs, pattern in [
        ({"context_length": 0}, "context_length"),
        ({"padding_side": "middle"}, "padding_side"),
        ({"return_scale": 0.0}, "return_scale"),
        ({"gamma": 1.5}, "gamma"),
        ({"sampling": "random"}, "sampling"),
    ]:
        with pytest.raises(ValueError, match=pattern):
            DecisionTrajectoryCollator(ds, **kwargs)
    collator = DecisionTrajectoryCollator(ds, context_length=3)
    with pytest.raises(ValueError, match="rows must be"):
        collator([{"observations": [0.0]}])
    with pytest.raises(ValueError, match="start 4 outside its 4 steps"):
        collator([{"episode": 0, "start": 4}])
    with pytest.raises(ValueError, match="out of range"):
        collator([{"episode": 1, "start": 0}])


# --- summary and CLI ----------------------------------------------------------------------------------------


def test_summary_accounts_for_every_episode(fetch):
    ds = from_minari(FETCH_ID, reward_type="dense", progress=False)
    summary = summarize(ds)
    returns = [float(np.sum(r)) for r in ds.with_format("numpy")["rewards"]]
    assert summary.n_episodes == len(ds) == 3
    assert summary.n_steps == sum(len(r) for r in ds["rewards"]) == 150
    assert summary.return_max == pytest.approx(max(returns), rel=1e-5)
    assert summary.return_mean == pytest.approx(np.mean(returns), rel=1e-5)
    assert summary.return_min == pytest.approx(min(returns), rel=1e-5)
    assert sum(summary.policies.values()) == summary.n_episodes
    assert summary.n_terminated + summary.n_truncated + summary.n_open == summary.n_episodes
    assert summary.n_truncated == 3  # Fetch episodes end at the 50-step time limit
    assert get_metadata(ds)["statistics"] == summary.to_dict()


def run_cli(argv):
    parser = argparse.ArgumentParser()
    data_cli.add_commands(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def test_cli_collect_and_info(minari_root, capsys, tmp_path):
    dataset_id = "hf_s4dm/hopper/cli-v0"
    assert (
        run_cli(
            [
                "collect",
                "Hopper-v5",
                "--episodes",
                "2",
                "--dataset-id",
                dataset_id,
                "--max-episode-steps",
                "20",
                "--quiet",
            ]
        )
        == 0
    )
    assert "episodes        2" in capsys.readouterr().out
    assert minari.load_dataset(dataset_id).total_episodes == 2
    assert run_cli(["data", "info", dataset_id, "--json", "--quiet"]) == 0
    info = json.loads(capsys.readouterr().out)
    ds = from_minari(dataset_id, progress=False)
    assert info["n_episodes"] == 2 and info["env_id"] == "Hopper-v5"
    assert info["return_max"] == pytest.approx(max(float(np.sum(r)) for r in ds["rewards"]), rel=1e-5)
    ds.save_to_disk(str(tmp_path / "episodes"))
    assert run_cli(["data", "info", str(tmp_path / "episodes"), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "episodes        2" in out and f"minari:{dataset_id}" in out
