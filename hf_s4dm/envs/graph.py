"""Shortest paths on a random directed graph, learned from random walks (the Decision Transformer paper's toy task).

The graph is drawn once from `graph_seed`: `n_nodes` nodes (20), each directed edge present with probability
`edge_prob` (0.1), as in Chen et al. (2021). An episode starts at a random node with a path to a random goal
node; the observation is one-hot(current node) ⊕ one-hot(goal). An action is `n_nodes` numbers in [-1, 1] read
as its argmax: the node to move to. Moving along an edge goes there; any other choice stays put. Every step
that does not arrive at the goal gives reward -1; arriving gives 0 and terminates. Episodes are truncated
after `MAX_STEPS` (20) steps (the registered TimeLimit). So the return is -(path length - 1) for a path that arrives and -MAX_STEPS for
one that does not; `info["is_success"]` says whether it arrived and `info["shortest_path"]` holds the true
shortest path length from the start (breadth-first search), the yardstick for evaluation.

The behaviour policy (`make_behavior_policy`, `hf-s4dm collect --policy behavior`) is the random walk of the
paper: a uniformly chosen out-neighbour at each step (it stays put at a node without out-edges), as a ±1
one-hot. A return-conditioned model trained on such walks and asked for the best return should walk shorter
paths than the walks it learned from.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import gymnasium as gym
import numpy as np

from ..checks import is_int_at_least

GRAPH_ENV_ID = "GraphShortestPath-v0"
N_NODES = 20
EDGE_PROB = 0.1
MAX_STEPS = 20


def random_graph(n_nodes: int, edge_prob: float, seed: int) -> np.ndarray:
    """A random directed graph without self-loops as an (n, n) bool adjacency matrix (row = from node)."""
    rng = np.random.default_rng(seed)
    adjacency = rng.random((n_nodes, n_nodes)) < edge_prob
    np.fill_diagonal(adjacency, False)
    return adjacency


def shortest_path_lengths(adjacency: np.ndarray, goal: int) -> np.ndarray:
    """Edges on the shortest path from every node to `goal` (BFS on reversed edges); -1 where unreachable."""
    n = adjacency.shape[0]
    dist = np.full(n, -1, dtype=np.int64)
    dist[goal] = 0
    queue = deque([goal])
    while queue:
        node = queue.popleft()
        for prev in np.flatnonzero(adjacency[:, node]):
            if dist[prev] < 0:
                dist[prev] = dist[node] + 1
                queue.append(int(prev))
    return dist


class GraphShortestPathEnv(gym.Env):
    """See the module docstring. Observation (2 * n_nodes,) float32; action (n_nodes,) in [-1, 1]."""

    metadata = {"render_modes": []}

    def __init__(self, n_nodes: int = N_NODES, edge_prob: float = EDGE_PROB, graph_seed: int = 0) -> None:
        if not is_int_at_least(n_nodes, 2):
            raise ValueError(f"GraphShortestPathEnv: n_nodes must be an integer >= 2, got {n_nodes!r}")
        if not 0.0 < edge_prob <= 1.0:
            raise ValueError(f"GraphShortestPathEnv: edge_prob must be in (0, 1], got {edge_prob!r}")
        self.n_nodes = n_nodes
        self.adjacency = random_graph(n_nodes, edge_prob, graph_seed)
        self.distances = np.stack(
            [shortest_path_lengths(self.adjacency, g) for g in range(n_nodes)]
        )  # [goal, node]
        # (start, goal) pairs with a path of at least one edge; episodes start at one of them.
        self.pairs = np.argwhere(self.distances.T > 0)  # rows: (start, goal)
        if len(self.pairs) == 0:
            raise ValueError(f"GraphShortestPathEnv: graph_seed={graph_seed} gives a graph without any path")
        self.observation_space = gym.spaces.Box(0.0, 1.0, shape=(2 * n_nodes,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(n_nodes,), dtype=np.float32)
        self.node = self.goal = self.start = 0

    def _observation(self) -> np.ndarray:
        obs = np.zeros(self.observation_space.shape, dtype=np.float32)
        obs[self.node] = 1.0
        obs[self.n_nodes + self.goal] = 1.0
        return obs

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self.start, self.goal = (int(x) for x in self.pairs[self.np_random.integers(len(self.pairs))])
        self.node = self.start
        return self._observation(), {"shortest_path": int(self.distances[self.goal, self.start])}

    def step(self, action):
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (self.n_nodes,) or not np.isfinite(action).all():
            raise ValueError(
                f"GraphShortestPathEnv.step: action must be {self.n_nodes} finite numbers, got {action!r}"
            )
        target = int(np.argmax(action))
        if self.adjacency[self.node, target]:
            self.node = target
        arrived = self.node == self.goal
        info = {"is_success": arrived, "shortest_path": int(self.distances[self.goal, self.start])}
        return self._observation(), 0.0 if arrived else -1.0, arrived, False, info

    def make_behavior_policy(self, seed: int | None = None) -> RandomWalk:
        """The dataset's behaviour policy for this env: the random walk on its graph."""
        return RandomWalk(self.adjacency, seed=seed)


class RandomWalk:
    """A uniformly chosen out-neighbour of the current node each step (stays put at a sink), as a ±1 one-hot."""

    name = "random-walk"

    def __init__(self, adjacency: np.ndarray, seed: int | None = None) -> None:
        self.adjacency = np.asarray(adjacency, dtype=bool)
        self.rng = np.random.default_rng(seed)

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)

    def __call__(self, observation: np.ndarray) -> np.ndarray:
        n = self.adjacency.shape[0]
        node = int(np.argmax(np.asarray(observation)[:n]))
        neighbours = np.flatnonzero(self.adjacency[node])
        target = int(self.rng.choice(neighbours)) if len(neighbours) else node
        action = np.full(n, -1.0, dtype=np.float32)
        action[target] = 1.0
        return action


def register() -> None:
    """Register GraphShortestPath-v0 with gymnasium (idempotent)."""
    if GRAPH_ENV_ID not in gym.registry:
        gym.register(
            GRAPH_ENV_ID, entry_point=f"{__name__}:GraphShortestPathEnv", max_episode_steps=MAX_STEPS
        )


__all__ = [
    "EDGE_PROB",
    "GRAPH_ENV_ID",
    "MAX_STEPS",
    "N_NODES",
    "GraphShortestPathEnv",
    "RandomWalk",
    "random_graph",
    "register",
    "shortest_path_lengths",
]
