"""Reference datasets rebuilt from real simulators: D4RL-style MuJoCo medium / medium-replay, seed 001 Fetch.

Without internet the D4RL and Minari data cannot be downloaded, so the datasets measured offline are rebuilt
here with `collect` (real Minari datasets, written by Minari) from the shipped SAC behaviour actors
(hf_s4dm/envs/weights/) and the scripted Fetch experts (hf_s4dm/envs/experts.py):

    build_reference_dataset("hopper-medium", size="small")      # 20 episodes, built once, then reused
    hf-s4dm data build fetchpush-90-10 --size full               # 36k random + 4k expert episodes
    hf-s4dm collect Hopper-v5 --policy medium-replay --episodes 50

Recipes (`REFERENCE_DATASETS`, names "<env>-<kind>"):

- `medium`: the shipped medium actor, acting with **sampled** actions tanh(mu + sigma * eps) of its own
  squashed Gaussian, as D4RL collected its medium sets (`distr.sample()` in D4RL's
  scripts/generation/mujoco/collect_data.py), so its returns differ from the deterministic evaluation in
  hf_s4dm/envs/weights/README.md (small sets: HalfCheetah 4415 vs 4718; Hopper 1219 vs 1245). Full size: whole episodes until >= 1M steps (D4RL cuts the last episode at
  exactly 1M); the episode count comes from a dry run of the same seeded episodes, so a full build simulates
  twice.
- `medium-replay`: a mixture in the proportions of the SAC replay buffer that ran up to the medium actor.
  Every transition SAC collected stays in its buffer, so an actor's share is the env steps it collected: the
  first `learning_starts` steps (10k, read from the header's training command) are uniform random actions
  (SB3's SAC does not use its actor before then, which also makes snapshots at or before that step the
  untrained actor: they are left out), then snapshot k gets the steps since the previous snapshot, and the
  medium actor the steps since the last snapshot. Actions are sampled (SAC trains on sampled actions). The
  shares are of *steps*: an actor's episode probability is its share divided by its mean episode length (3
  calibration episodes per actor, seeds 1_000_000+), so short early episodes are as frequent as in the
  buffer. Full size: D4RL v2's medium-replay sizes (hopper 402k, halfcheetah 202k, walker2d 302k steps),
  whole episodes.
- Fetch `random`, `expert` (scripted) and `90-10`, as seed 001: 40k random / 4k expert episodes at full
  size, 90-10 = 36k random + 4k expert (its random episodes are those of `random` with the same seeds: seed
  001 subsampled its random set too); 50-step episodes, recorded with the dense reward −‖achieved_goal −
  desired_goal‖ (`reward_type="dense"`, the same values `from_minari(reward_type="dense")` relabels).

How medium-replay differs from D4RL's: D4RL's medium-replay *is* the replay buffer of one SAC run up to
medium: each transition comes from the policy of that very moment (the actor changes after every gradient
step), and the first transitions are random. Here whole episodes of a handful of fixed actors (the snapshots
after learning_starts and the medium actor) are re-rolled with fresh seeds: the policy changes between
episodes, never within one, the in-between policies are represented by the snapshot at the end of their
interval (a little better than they were), and the total is D4RL's size rather than the steps this run
actually trained for (40k-75k), so each actor contributes more episodes than it collected.

Mixtures are scheduled, not drawn: episode i (reset with seed `seed + i`) goes to the component furthest
behind its share (smooth weighted round robin), so 100 episodes of 90-10 hold exactly 90 random and 10
expert ones, and episode i's actor does not depend on how many episodes are built. Each episode's actor is
in Minari's episode metadata ("policy").

Determinism: every episode is seeded (env and action noise), torch runs on one thread while collecting, and
the dataset id carries name, size, seed and a hash of the recipe and of the policy files (weights; the
experts' source), so a retrained policy never reuses a stale cached dataset and an existing id is reused,
not rebuilt.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import shlex
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import minari
import numpy as np
import torch
from filelock import FileLock, Timeout
from minari.storage import get_dataset_path
from safetensors import safe_open

from ..checks import is_int_at_least
from ..envs.policies import Policy, RandomPolicy
from .collect import collect, make_policy, make_recording_env, register_policy

logger = logging.getLogger(__name__)

# Bump when a recipe changes: it enters every dataset id's hash, so old caches are not reused.
RECIPE_VERSION = 1
SMALL_MUJOCO_EPISODES = 20
SMALL_REPLAY_EPISODES = 50  # seven actors: 20 episodes would leave some with one episode or none
SMALL_FETCH_EPISODES = 100
MEDIUM_FULL_STEPS = 1_000_000  # D4RL medium
REPLAY_FULL_STEPS = {"hopper": 402_000, "halfcheetah": 202_000, "walker2d": 302_000}  # D4RL v2 medium-replay
FETCH_RANDOM_EPISODES, FETCH_EXPERT_EPISODES = 40_000, 4_000  # seed 001
FETCH_EPISODE_STEPS = 50  # seed 001
DEFAULT_LEARNING_STARTS = 10_000  # examples/train_behavior_policy.py --learning-starts
CALIBRATION_EPISODES, CALIBRATION_SEED = 3, 1_000_000
_MUJOCO = {"hopper": "Hopper-v5", "halfcheetah": "HalfCheetah-v5", "walker2d": "Walker2d-v5"}
_FETCH = {
    "fetchreach": "FetchReach-v4",
    "fetchpush": "FetchPush-v4",
    "fetchpickandplace": "FetchPickAndPlace-v4",
    "fetchslide": "FetchSlide-v4",
}


@dataclass(frozen=True)
class ReferenceDataset:
    """One reference dataset's recipe: env, policy kind and sizes (see the module docstring)."""

    name: str  # e.g. "hopper-medium-replay"
    env_id: str
    kind: str  # "medium" | "medium-replay" | "random" | "expert" | "90-10"
    small_episodes: int
    full_episodes: int | None = None  # full size in episodes (Fetch) ...
    full_steps: int | None = None  # ... or in steps (MuJoCo: whole episodes until at least this many steps)
    max_episode_steps: int | None = None  # None: the env's own time limit
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    reward_type: str | None = None  # what the loaders relabel with (Fetch: "dense"); None: as recorded

    @property
    def is_fetch(self) -> bool:
        return self.env_id.startswith("Fetch")


def _registry() -> dict[str, ReferenceDataset]:
    entries = []
    for short, env_id in _MUJOCO.items():
        entries.append(
            ReferenceDataset(
                f"{short}-medium", env_id, "medium", SMALL_MUJOCO_EPISODES, full_steps=MEDIUM_FULL_STEPS
            )
        )
        entries.append(
            ReferenceDataset(
                f"{short}-medium-replay",
                env_id,
                "medium-replay",
                SMALL_REPLAY_EPISODES,
                full_steps=REPLAY_FULL_STEPS[short],
            )
        )
    full = {"random": FETCH_RANDOM_EPISODES, "expert": FETCH_EXPERT_EPISODES, "90-10": FETCH_RANDOM_EPISODES}
    for short, env_id in _FETCH.items():
        for kind, episodes in full.items():
            entries.append(
                ReferenceDataset(
                    f"{short}-{kind}",
                    env_id,
                    kind,
                    SMALL_FETCH_EPISODES,
                    full_episodes=episodes,
                    max_episode_steps=FETCH_EPISODE_STEPS,
                    env_kwargs={"reward_type": "dense"},
                    reward_type="dense",
                )
            )
    return {e.name: e for e in entries}


REFERENCE_DATASETS: dict[str, ReferenceDataset] = _registry()


def get_reference(name: str) -> ReferenceDataset:
    """The recipe called `name`; ValueError listing the known names otherwise."""
    if name not in REFERENCE_DATASETS:
        raise ValueError(f"unknown reference dataset {name!r}; known: {', '.join(REFERENCE_DATASETS)}")
    return REFERENCE_DATASETS[name]


class ScheduledMixture:
    """Components assigned to episodes by smooth weighted round robin, exact to within one episode.

    Episode i is the one reset with seed `first_seed + i` (as `collect` seeds them); it goes to the component
    whose credit (share × episodes so far − episodes it got) is largest. The assignment of episode i never
    depends on the total, so a longer build starts with the same episodes. `current` is the acting component.
    """

    def __init__(
        self,
        policies: Sequence[Policy],
        shares: Sequence[float],
        first_seed: int = 0,
        name: str | None = None,
    ) -> None:
        p = np.asarray(shares, dtype=np.float64)
        if (
            len(policies) == 0
            or len(policies) != len(p)
            or not np.isfinite(p).all()
            or (p < 0).any()
            or p.sum() <= 0
        ):
            raise ValueError(
                f"ScheduledMixture needs one finite, non-negative share per policy (not all zero), "
                f"got {len(policies)} policies and shares {list(shares)}"
            )
        self.policies, self.shares, self.first_seed = list(policies), p / p.sum(), first_seed
        self._credit, self._assigned = np.zeros(len(p)), []
        self._next = 0
        self.current: Policy = self.policies[0]
        self.name = name or "+".join(f"{q.name}:{s:.3f}" for q, s in zip(self.policies, self.shares))

    def component(self, episode: int) -> int:
        """Index of the component that plays episode `episode` (0-based)."""
        while len(self._assigned) <= episode:
            self._credit += self.shares
            c = int(np.argmax(self._credit))
            self._credit[c] -= 1.0
            self._assigned.append(c)
        return self._assigned[episode]

    def reset(self, seed: int | None = None) -> None:
        episode = self._next if seed is None else seed - self.first_seed
        if episode < 0:
            raise ValueError(
                f"ScheduledMixture: seed {seed} precedes the first episode seed {self.first_seed}; "
                "episode i must be reset with first_seed + i"
            )
        self._next = episode + 1
        self.current = self.policies[self.component(episode)]
        self.current.reset(seed)

    def __call__(self, observation: Any) -> np.ndarray:
        return self.current(observation)


@dataclass(frozen=True)
class ReplayShare:
    """One actor of the medium-replay mixture and the env steps it collected during SAC training."""

    name: str  # "random", "snapshot-<step>" or "medium-<step>"
    path: Path | None  # the actor's safetensors file (None: uniform random actions)
    step: int  # training step at which the actor was saved (random: learning_starts)
    env_steps: int  # its share of the replay buffer


def _weights_root(weights_dir: str | Path | None) -> Path:
    from ..envs.behavior import WEIGHTS_DIR

    return Path(weights_dir) if weights_dir is not None else WEIGHTS_DIR


def _medium_file(env_id: str, weights_dir: str | Path | None) -> Path:
    from ..envs.behavior import TRAIN_COMMAND

    path = _weights_root(weights_dir) / f"{env_id}-medium.safetensors"
    if not path.is_file():
        raise FileNotFoundError(
            f"no behaviour policy for {env_id}: {path} does not exist. Train it (and its snapshots) with: "
            f"{TRAIN_COMMAND.format(env_id=env_id)}"
        )
    return path


def _header(path: Path) -> dict[str, str]:
    with safe_open(str(path), framework="pt") as f:
        return f.metadata() or {}


def _learning_starts(header: dict[str, str]) -> int:
    """SAC's random-action phase, from the training command in the header (the script's default otherwise)."""
    words = shlex.split(header.get("train_command", ""))
    for i, word in enumerate(words[:-1]):
        if word == "--learning-starts":
            return int(words[i + 1])
        if word.startswith("--learning-starts="):
            return int(word.split("=", 1)[1])
    return DEFAULT_LEARNING_STARTS


def replay_shares(env_id: str, weights_dir: str | Path | None = None) -> list[ReplayShare]:
    """The medium-replay mixture of `env_id`: random phase, snapshots, medium actor, each with its env steps.

    Raises FileNotFoundError (with the training command) when the medium actor or all snapshots are missing.
    """
    from ..envs.behavior import TRAIN_COMMAND, list_snapshots

    medium_path = _medium_file(env_id, weights_dir)
    header = _header(medium_path)
    medium_step = int(header["step"])
    learning_starts = min(_learning_starts(header), medium_step)
    snapshots = [s for s in list_snapshots(env_id, _weights_root(weights_dir)) if s.step < medium_step]
    if not snapshots:
        raise FileNotFoundError(
            f"medium-replay of {env_id} needs training snapshots before step {medium_step} in "
            f"{_weights_root(weights_dir)}; train them with: {TRAIN_COMMAND.format(env_id=env_id)}"
        )
    shares = [ReplayShare("random", None, learning_starts, learning_starts)] if learning_starts > 0 else []
    previous = learning_starts
    for s in snapshots:
        if s.step > previous:  # snapshots saved before learning_starts never acted
            shares.append(ReplayShare(f"snapshot-{s.step}", s.path, s.step, s.step - previous))
            previous = s.step
    if medium_step > previous:
        shares.append(ReplayShare(f"medium-{medium_step}", medium_path, medium_step, medium_step - previous))
    return shares


def _mean_length(policy: Policy, env: gym.Env) -> float:
    from ..envs.behavior import rollout_returns

    _, lengths = rollout_returns(policy, env, CALIBRATION_EPISODES, CALIBRATION_SEED)
    return float(lengths.mean())


def replay_policy(env: gym.Env, seed: int = 0, weights_dir: str | Path | None = None) -> ScheduledMixture:
    """The medium-replay mixture for `env` (sampled actions), episode shares = step shares / mean length."""
    from ..envs.behavior import load_actor_file

    env_id = env.spec.id
    policies, shares = [], []
    for share in replay_shares(env_id, weights_dir):
        if share.path is None:
            policy: Policy = RandomPolicy(env.action_space, seed)
        else:
            policy = load_actor_file(share.path, stochastic=True)
        policies.append(policy)
        shares.append(share.env_steps / _mean_length(policy, env))
    return ScheduledMixture(policies, shares, first_seed=seed, name="medium-replay")


def _medium_policy(env: gym.Env, weights_dir: str | Path | None = None) -> Policy:
    from ..envs.behavior import load_behavior_policy

    _medium_file(env.spec.id, weights_dir)  # FileNotFoundError with the training command
    return load_behavior_policy(env.spec.id, "medium", weights_dir, stochastic=True)


def _ninety_ten(env: gym.Env, seed: int = 0) -> ScheduledMixture:
    return ScheduledMixture(
        [make_policy("random", env, seed), make_policy("expert", env, seed + 1)],
        [0.9, 0.1],
        first_seed=seed,
        name="90-10",
    )


def reference_policy(
    entry: ReferenceDataset | str, env: gym.Env, seed: int = 0, weights_dir: str | Path | None = None
) -> Policy:
    """The policy that records `entry` in `env`, its mixtures scheduled from episode seed `seed`."""
    entry = get_reference(entry) if isinstance(entry, str) else entry
    if entry.kind == "medium":
        return _medium_policy(env, weights_dir)
    if entry.kind == "medium-replay":
        return replay_policy(env, seed, weights_dir)
    if entry.kind == "90-10":
        return _ninety_ten(env, seed)
    return make_policy(entry.kind, env, seed)


def _policy_files(entry: ReferenceDataset, weights_dir: str | Path | None) -> list[Path]:
    if entry.kind == "medium":
        return [_medium_file(entry.env_id, weights_dir)]
    if entry.kind == "medium-replay":
        return [s.path for s in replay_shares(entry.env_id, weights_dir) if s.path is not None]
    if entry.kind in ("expert", "90-10"):
        from ..envs import experts

        return [Path(experts.__file__)]  # the expert is code: a changed controller is a new dataset
    return []


def recipe_hash(
    entry: ReferenceDataset, max_episode_steps: int | None, weights_dir: str | Path | None
) -> str:
    """8 hex digits of sha256 over the recipe and the bytes of every policy file it uses."""
    digest = hashlib.sha256()
    recipe = {**asdict(entry), "max_episode_steps": max_episode_steps, "version": RECIPE_VERSION}
    digest.update(json.dumps(recipe, sort_keys=True).encode())
    for path in _policy_files(entry, weights_dir):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:8]


def _resolve_size(entry: ReferenceDataset, size: str | int) -> tuple[str, int | None, int | None]:
    """(id tag, episodes, steps): exactly one of episodes / steps is set."""
    if isinstance(size, int) and not isinstance(size, bool):
        if size < 1:
            raise ValueError(f"{entry.name}: size must be >= 1 episode, got {size}")
        return f"{size}ep", size, None
    if size == "small":
        return f"{entry.small_episodes}ep", entry.small_episodes, None
    if size == "full":
        return "full", entry.full_episodes, entry.full_steps
    raise ValueError(f"{entry.name}: size must be 'small', 'full' or a number of episodes, got {size!r}")


def reference_dataset_id(
    name: str,
    size: str | int = "small",
    seed: int = 0,
    max_episode_steps: int | None = None,
    weights_dir: str | Path | None = None,
) -> str:
    """The Minari id `build_reference_dataset` writes, e.g. "hf_s4dm/hopper/medium-20ep-s0-1a2b3c4d-v0"."""
    entry = get_reference(name)
    if not is_int_at_least(seed, 0):
        raise ValueError(f"{name}: seed must be an integer >= 0, got {seed!r}")
    if max_episode_steps is not None and not is_int_at_least(max_episode_steps):
        raise ValueError(
            f"{name}: max_episode_steps must be a positive integer or None, got {max_episode_steps!r}"
        )
    tag, _, _ = _resolve_size(entry, size)
    limit = max_episode_steps or entry.max_episode_steps
    horizon = f"-t{max_episode_steps}" if max_episode_steps is not None else ""
    short, _, kind = entry.name.partition("-")
    return f"hf_s4dm/{short}/{kind}-{tag}-s{seed}{horizon}-{recipe_hash(entry, limit, weights_dir)}-v0"


@contextlib.contextmanager
def _one_torch_thread() -> Iterator[None]:
    # One observation per call: extra intra-op threads only contend for the cores (10x slower, 2 busy cores).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def _episodes_for_steps(env: gym.Env, policy: Policy, seed: int, steps: int, progress: bool) -> int:
    """How many of the seeded episodes `collect` runs reach `steps` steps (a dry run of the same episodes)."""
    from tqdm.auto import tqdm

    total, episode = 0, 0
    with tqdm(total=steps, desc="count episodes", unit="step", disable=not progress) as bar:
        while total < steps:
            observation, _ = env.reset(seed=seed + episode)
            policy.reset(seed + episode)
            done, length = False, 0
            while not done:
                observation, _, terminated, truncated, _ = env.step(policy(observation))
                length += 1
                done = terminated or truncated
            total += length
            episode += 1
            bar.update(length)
    return episode


def _build_lock(path: Path) -> FileLock:
    """The build lock of the dataset folder `path`: a file beside it, hidden from Minari's listing."""
    path.parent.mkdir(parents=True, exist_ok=True)
    return FileLock(str(path.parent / f".{path.name}.lock"))


def reference_dataset_busy(
    name: str,
    size: str | int = "small",
    seed: int = 0,
    max_episode_steps: int | None = None,
    weights_dir: str | Path | None = None,
) -> bool:
    """Whether another process is building this reference dataset now (it holds the build lock), so that a caller
    with several to build can build another one first instead of waiting (benchmarks/quality.py)."""
    dataset_id = reference_dataset_id(name, size, seed, max_episode_steps, weights_dir)
    lock = _build_lock(get_dataset_path(dataset_id))
    try:
        lock.acquire(timeout=0)
    except Timeout:
        return True
    lock.release()
    return False


@contextlib.contextmanager
def _one_build_at_a_time(dataset_id: str, path: Path) -> Iterator[None]:
    """Holds the build lock of `dataset_id`: a second build of the same recipe (another shell, another rank,
    train.py's default dataset) waits here for the first, then opens what it wrote instead of failing on it."""
    lock = _build_lock(path)
    try:
        lock.acquire(timeout=0)
    except Timeout:
        logger.warning("%s is being built by another process (lock %s); waiting for it", dataset_id, lock.lock_file)
        lock.acquire()
    try:
        yield
    finally:
        lock.release()


def build_reference_dataset(
    name: str,
    size: str | int = "small",
    seed: int = 0,
    progress: bool = True,
    max_episode_steps: int | None = None,
    weights_dir: str | Path | None = None,
) -> minari.MinariDataset:
    """The reference dataset `name` at `size` ("small", "full" or a number of episodes), built with `collect`.

    Episode i is seeded with `seed + i`. `max_episode_steps` overrides the time limit (tests; enters the id).
    An existing dataset with the same id (name, size, seed, time limit, hash of recipe and policy files) in
    MINARI_DATASETS_PATH is opened instead of rebuilt. Returns the `MinariDataset`. Raises ValueError for an
    unknown name or a bad size / seed, FileNotFoundError (with the training command) for missing weights.
    """
    entry = get_reference(name)
    dataset_id = reference_dataset_id(name, size, seed, max_episode_steps, weights_dir)
    _, episodes, steps = _resolve_size(entry, size)
    path = get_dataset_path(dataset_id)
    with _one_build_at_a_time(dataset_id, path):
        return _open_or_build(
            entry, name, dataset_id, size, seed, episodes, steps, max_episode_steps, weights_dir, progress
        )


def _open_or_build(
    entry: ReferenceDataset,
    name: str,
    dataset_id: str,
    size: str | int,
    seed: int,
    episodes: int | None,
    steps: int | None,
    max_episode_steps: int | None,
    weights_dir: str | Path | None,
    progress: bool,
) -> minari.MinariDataset:
    path = get_dataset_path(dataset_id)
    if (path / "data" / "metadata.json").is_file():
        try:
            return minari.load_dataset(dataset_id)
        except Exception as err:
            raise ValueError(
                f"reference dataset {dataset_id} at {path} exists but does not open ({err}); delete it with "
                f"minari.delete_dataset({dataset_id!r}) and build again"
            ) from err
    limit = max_episode_steps or entry.max_episode_steps
    with _one_torch_thread():
        env = make_recording_env(entry.env_id, limit, **entry.env_kwargs)
        try:
            policy = reference_policy(entry, env, seed, weights_dir)
            if episodes is None:
                episodes = _episodes_for_steps(env, policy, seed, steps, progress)
        finally:
            env.close()
        return collect(
            entry.env_id,
            policy,
            n_episodes=episodes,
            dataset_id=dataset_id,
            seed=seed,
            max_episode_steps=limit,
            description=(
                f"hf_s4dm reference dataset {name} ({size}, seed {seed}): {entry.kind} on {entry.env_id}; "
                "recipe in hf_s4dm/data/reference.py"
            ),
            progress=progress,
            env_kwargs=entry.env_kwargs,
        )


def available_references(weights_dir: str | Path | None = None) -> list[str]:
    """Names whose policies are present (MuJoCo weights shipped; Fetch always)."""
    names = []
    for name, entry in REFERENCE_DATASETS.items():
        try:
            _policy_files(entry, weights_dir)
        except FileNotFoundError:
            continue
        names.append(name)
    return names


# `hf-s4dm collect ENV --policy medium | medium-replay | 90-10`: factories get (env, seed).
register_policy("medium", lambda env, seed: _medium_policy(env))
register_policy("medium-replay", lambda env, seed: replay_policy(env, seed or 0))
register_policy("90-10", lambda env, seed: _ninety_ten(env, seed or 0))

__all__ = [
    "REFERENCE_DATASETS",
    "ReferenceDataset",
    "ReplayShare",
    "ScheduledMixture",
    "available_references",
    "build_reference_dataset",
    "get_reference",
    "recipe_hash",
    "reference_dataset_id",
    "reference_policy",
    "replay_policy",
    "replay_shares",
]
