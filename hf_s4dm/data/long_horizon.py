"""The long-horizon datasets (benchmarks/long_horizon*.py): episodes of an environment's own behaviour policy,
recorded once into the Minari datasets folder and reused.
"""

from __future__ import annotations

# DelayedCredit episodes per horizon T. Too few and S4DM memorises them: at T = 1000 with 200 episodes it
# answered 88 % of the training episodes right (teacher-forced) but 44 % of fresh ones, identifying each
# episode by its last distractors instead of reading the cue.
DELAYED_CREDIT_EPISODES = {100: 400, 1000: 2000, 10_000: 500}


def behavior_dataset(env_id: str, n_episodes: int) -> str:
    """The Minari id of `n_episodes` episodes of `env_id`'s "behavior" policy, collected (seed 0) on first use."""
    import minari

    from .collect import collect

    dataset_id = f"hf_s4dm/{env_id.split('-v')[0].lower()}/behavior-{n_episodes}ep-v0"
    if dataset_id not in minari.list_local_datasets():
        collect(env_id, "behavior", n_episodes=n_episodes, dataset_id=dataset_id, seed=0)
    return dataset_id
