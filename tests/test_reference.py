"""Reference datasets rebuilt from real simulators: determinism, loaders, mixtures, ids, errors, CLI.

Every build here is a real `collect` into a real Minari dataset under a temporary MINARI_DATASETS_PATH, kept
tiny with few episodes and a short time limit.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import minari
import numpy as np
import pytest

from hf_s4dm.cli import main as cli_main
from hf_s4dm.data import (
    BATCH_KEYS,
    DecisionTrajectoryCollator,
    build_reference_dataset,
    from_minari,
    load_episodes,
    reference_dataset_id,
    summarize,
)
from hf_s4dm.data.reference import REFERENCE_DATASETS, ScheduledMixture, replay_shares
from hf_s4dm.envs.behavior import WEIGHTS_DIR
from hf_s4dm.envs.policies import RandomPolicy

# (name, episodes, time limit): small enough for a few seconds in all
TINY = [("hopper-medium", 3, 40), ("hopper-medium-replay", 8, 20), ("fetchpush-90-10", 10, 5)]


@pytest.fixture
def minari_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    return tmp_path / "minari"


def _episodes(dataset: minari.MinariDataset):
    """The episode dataset through the project's generic loader (a Minari dataset folder)."""
    return load_episodes(str(dataset.spec.data_path), progress=False)


def _assert_same(a, b) -> None:
    assert len(a) == len(b) and a.column_names == b.column_names
    for i in range(len(a)):
        for column in a.column_names:
            x, y = a[i][column], b[i][column]
            if isinstance(x, list):
                np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=f"episode {i}, {column}")
            else:
                assert x == y, f"episode {i}, {column}: {x!r} != {y!r}"


@pytest.mark.parametrize("name,episodes,limit", TINY)
def test_rebuild_from_the_same_seed_is_identical(name, episodes, limit, tmp_path, monkeypatch):
    builds = []
    for folder in ("first", "second"):  # a fresh Minari folder each time: the second build really rebuilds
        monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / folder))
        dataset = build_reference_dataset(name, episodes, seed=3, progress=False, max_episode_steps=limit)
        assert str(tmp_path / folder) in str(dataset.spec.data_path)
        builds.append(dataset)
    a, b = (_episodes(d) for d in builds)
    assert len(a) == episodes
    assert builds[0].spec.dataset_id == builds[1].spec.dataset_id
    _assert_same(a, b)


def test_a_different_seed_gives_different_data(minari_dir):
    a = _episodes(build_reference_dataset("hopper-medium", 2, seed=0, progress=False, max_episode_steps=20))
    b = _episodes(build_reference_dataset("hopper-medium", 2, seed=1, progress=False, max_episode_steps=20))
    assert not np.allclose(np.asarray(a[0]["observations"]), np.asarray(b[0]["observations"]))
    assert not np.allclose(np.asarray(a[0]["actions"]), np.asarray(b[0]["actions"]))


def test_an_existing_id_is_reused_not_rebuilt(minari_dir):
    first = build_reference_dataset("fetchreach-random", 2, progress=False, max_episode_steps=5)
    files = sorted(Path(first.spec.data_path).rglob("*"))
    stamps = [f.stat().st_mtime_ns for f in files]
    again = build_reference_dataset("fetchreach-random", 2, progress=False, max_episode_steps=5)
    assert again.spec.dataset_id == first.spec.dataset_id
    assert [f.stat().st_mtime_ns for f in sorted(Path(again.spec.data_path).rglob("*"))] == stamps
    assert minari.list_local_datasets().keys() == {first.spec.dataset_id}


def test_rebuilt_sets_load_like_the_real_ones_and_feed_the_collator(minari_dir):
    hopper = build_reference_dataset("hopper-medium", 2, progress=False, max_episode_steps=30)
    fetch = build_reference_dataset("fetchpush-90-10", 10, progress=False, max_episode_steps=5)
    for dataset, reward_type, state_dim, act_dim in ((hopper, None, 11, 3), (fetch, "dense", 31, 4)):
        by_id = load_episodes(dataset.spec.dataset_id, reward_type=reward_type, progress=False)
        direct = from_minari(dataset, reward_type=reward_type, progress=False)
        _assert_same(by_id, direct)
        assert np.asarray(by_id[0]["observations"]).shape[1] == state_dim
        collator = DecisionTrajectoryCollator(by_id, context_length=4, max_ep_len=50)
        batch = collator([collator.segments(3, seed=0)[i] for i in range(3)])
        assert set(BATCH_KEYS) <= set(batch)
        assert batch["states"].shape == (3, 4, state_dim) and batch["actions"].shape == (3, 4, act_dim)
        assert batch["attention_mask"].sum() > 0
    # Fetch is recorded with the dense reward: the loaders' relabelling from the goals gives the same numbers.
    recorded = from_minari(fetch, progress=False)
    relabelled = from_minari(fetch, reward_type="dense", progress=False)
    for i in range(len(recorded)):
        r = np.asarray(recorded[i]["rewards"])
        np.testing.assert_allclose(r, np.asarray(relabelled[i]["rewards"]), atol=1e-6)
        assert (r < 0).all()


def _episode_policies(dataset: minari.MinariDataset) -> list[str]:
    indices = list(dataset.episode_indices)
    return [m["policy"] for m in dataset.storage.get_episode_metadata(indices)]


def test_medium_replay_records_several_acting_policies(minari_dir):
    dataset = build_reference_dataset("hopper-medium-replay", 8, progress=False, max_episode_steps=20)
    policies = _episode_policies(dataset)
    assert len(policies) == 8 and len(set(policies)) > 2
    assert "random" in policies  # SAC's learning_starts phase
    assert all(p == "random" or p.startswith("sac-Hopper-v5-") for p in policies)
    shares = replay_shares("Hopper-v5")
    assert sum(s.env_steps for s in shares) == shares[-1].step  # the buffer runs up to the medium actor
    assert all(s.env_steps > 0 for s in shares)


def test_ninety_ten_records_exactly_its_proportions(minari_dir):
    dataset = build_reference_dataset("fetchpush-90-10", 10, progress=False, max_episode_steps=5)
    policies = _episode_policies(dataset)
    assert sorted(set(policies)) == ["expert-fetchpush", "random"]
    assert policies.count("expert-fetchpush") == 1 and policies.count("random") == 9
    assert summarize(from_minari(dataset, progress=False)).policies == {"random": 9, "expert-fetchpush": 1}


def test_scheduled_mixture_is_exact_and_prefix_stable():
    space = __import__("gymnasium").spaces.Box(-1, 1, (2,))
    a, b, c = RandomPolicy(space), RandomPolicy(space), RandomPolicy(space)
    shares = [0.6, 0.3, 0.1]
    long = ScheduledMixture([a, b, c], shares)
    counts = np.bincount([long.component(i) for i in range(100)], minlength=3)
    np.testing.assert_array_equal(counts, [60, 30, 10])
    short = ScheduledMixture([a, b, c], shares, first_seed=5)
    short.reset(5 + 19)  # episode 19 first: the schedule does not depend on the order episodes are played
    assert [short.component(i) for i in range(20)] == [long.component(i) for i in range(20)]
    with pytest.raises(ValueError, match="precedes the first episode seed"):
        short.reset(4)


def test_the_id_follows_the_weights(tmp_path):
    weights = tmp_path / "weights"
    shutil.copytree(WEIGHTS_DIR, weights)
    medium = reference_dataset_id("hopper-medium", weights_dir=weights)
    replay = reference_dataset_id("hopper-medium-replay", weights_dir=weights)
    assert medium == reference_dataset_id("hopper-medium")  # same bytes, same id
    assert medium.startswith("hf_s4dm/hopper/medium-20ep-s0-") and medium.endswith("-v0")
    assert reference_dataset_id("hopper-medium", "full") != medium
    assert reference_dataset_id("hopper-medium", seed=1) != medium
    snapshot = replay_shares("Hopper-v5", weights)[1].path
    data = bytearray(snapshot.read_bytes())
    data[-1] ^= 1  # one flipped bit of one snapshot's weights: a new replay id, the same medium id
    snapshot.write_bytes(bytes(data))
    assert reference_dataset_id("hopper-medium-replay", weights_dir=weights) != replay
    assert reference_dataset_id("hopper-medium", weights_dir=weights) == medium


@pytest.mark.parametrize(
    "name,size,seed,match",
    [
        ("hopper-expert", "small", 0, "unknown reference dataset 'hopper-expert'; known: hopper-medium"),
        ("hopper-medium", "big", 0, "size must be 'small', 'full' or a number of episodes"),
        ("hopper-medium", 0, 0, "size must be >= 1 episode"),
        ("hopper-medium", True, 0, "size must be 'small', 'full'"),
        ("hopper-medium", 2.5, 0, "size must be 'small', 'full'"),
        ("fetchpush-random", "small", -1, "seed must be an integer >= 0"),
    ],
)
def test_bad_name_size_or_seed_is_a_value_error_before_work(name, size, seed, match, minari_dir):
    with pytest.raises(ValueError, match=match):
        build_reference_dataset(name, size, seed=seed, progress=False)
    assert not minari_dir.exists()


@pytest.mark.parametrize("name", ["hopper-medium", "hopper-medium-replay"])
def test_missing_weights_are_a_file_not_found_error_with_the_training_command(name, tmp_path, minari_dir):
    with pytest.raises(FileNotFoundError, match="examples/train_behavior_policy.py --env Hopper-v5"):
        build_reference_dataset(name, 2, progress=False, weights_dir=tmp_path)
    only_medium = tmp_path / "only_medium"
    only_medium.mkdir()
    shutil.copy(WEIGHTS_DIR / "Hopper-v5-medium.safetensors", only_medium)
    with pytest.raises(FileNotFoundError, match="needs training snapshots"):
        build_reference_dataset("hopper-medium-replay", 2, progress=False, weights_dir=only_medium)
    assert not minari_dir.exists()


def test_registry_sizes_follow_the_seeds():
    assert REFERENCE_DATASETS["hopper-medium"].full_steps == 1_000_000
    fetch = {k: v for k, v in REFERENCE_DATASETS.items() if v.is_fetch}
    assert len(fetch) == 12
    assert all(v.max_episode_steps == 50 and v.env_kwargs == {"reward_type": "dense"} for v in fetch.values())
    assert {v.full_episodes for k, v in fetch.items() if k.endswith("-random")} == {40_000}
    assert {v.full_episodes for k, v in fetch.items() if k.endswith("-expert")} == {4_000}
    assert {v.full_episodes for k, v in fetch.items() if k.endswith("-90-10")} == {40_000}


def test_collect_cli_policy_medium_replay_is_the_reference_recipe(minari_dir, capsys):
    argv = [
        "collect",
        "Hopper-v5",
        "--policy",
        "medium-replay",
        "--episodes",
        "5",
        "--max-episode-steps",
        "10",
    ]
    assert cli_main([*argv, "--dataset-id", "test/hopper/cli-replay-v0", "--quiet"]) == 0
    assert "wrote Minari dataset test/hopper/cli-replay-v0" in capsys.readouterr().out
    built = build_reference_dataset("hopper-medium-replay", 5, progress=False, max_episode_steps=10)
    cli = minari.load_dataset("test/hopper/cli-replay-v0")
    assert _episode_policies(cli) == _episode_policies(built)
    _assert_same(_episodes(cli), _episodes(built))


def test_data_table_cli_prints_the_statistics(minari_dir, capsys):
    assert cli_main(["data", "table", "fetchreach-expert", "--size", "3", "--markdown", "--quiet"]) == 0
    out = capsys.readouterr().out
    dataset = build_reference_dataset("fetchreach-expert", 3, progress=False)  # reused: the table built it
    episodes = from_minari(dataset, reward_type="dense", progress=False)
    summary = summarize(episodes)
    row = next(line for line in out.splitlines() if line.startswith("| fetchreach-expert |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[:4] == ["fetchreach-expert", "FetchReach-v4", "3", "150"]
    assert cells[4:6] == [f"{summary.return_max:.2f}", f"{summary.return_mean:.2f}"]
    reached = np.mean([-max(r) < 0.05 for r in episodes["rewards"]])
    assert cells[6] == f"{100 * reached:.0f} %"
    assert "dense reward" in out
    with pytest.raises(SystemExit) as exit_:
        cli_main(["data", "table", "nope", "--quiet"])
    assert exit_.value.code == 2
    assert capsys.readouterr().err.startswith("hf-s4dm data table: unknown reference dataset 'nope'")
