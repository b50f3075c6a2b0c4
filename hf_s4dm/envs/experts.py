"""Scripted experts for the four Fetch tasks: phase controllers on the goal-conditioned observation.

Each expert implements the `Policy` protocol and reads the raw dict observation of gymnasium-robotics (or the
flattened state of `FlattenGoalObservation`, split with the spec's sizes). The action is (dx, dy, dz,
gripper) in [−1, 1]; the env moves the gripper's mocap target by 5 cm per unit, and gripper +1 opens, −1
closes. Positions are world coordinates in metres. The phase is recomputed from the observation at every
step, so an expert recovers when the object slips instead of following a fixed script.

Fetch observation layout (tasks with an object): grip_pos 0:3, object_pos 3:6, object_rel_pos 6:9,
gripper_state 9:11, object_rot 11:14, object_velp 14:17 (relative to the gripper, per step of 0.04 s),
object_velr 17:20, grip_velp 20:23, gripper_vel 23:25. FetchReach: grip_pos 0:3, gripper_state 3:5,
grip_velp 5:8, gripper_vel 8:10.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..checks import is_int_at_least
from .fetch import goal_reward
from .specs import EnvSpec, get_spec

STEP_METRES = 0.05  # one unit of action moves the mocap target 5 cm (gymnasium-robotics fetch_env.py)


@dataclass(frozen=True)
class FetchObservation:
    """The parts of a Fetch observation the experts use (world coordinates; velocities in metres per step)."""

    grip_pos: np.ndarray
    object_pos: np.ndarray | None
    object_velp: np.ndarray | None  # absolute object velocity (the env reports it relative to the gripper)
    grip_velp: np.ndarray
    gripper_width: float
    desired_goal: np.ndarray


def split_observation(observation: Any, spec: EnvSpec) -> FetchObservation:
    """Parse a raw Fetch dict observation, or its flattened state, into a `FetchObservation`.

    Raises ValueError naming the env and what was wrong for missing keys or a vector of the wrong size.
    """
    if isinstance(observation, dict):
        missing = [k for k in ("observation", "desired_goal") if k not in observation]
        if missing:
            raise ValueError(
                f"{spec.env_id} expert: observation dict lacks {missing}; it has {sorted(observation)}"
            )
        obs = np.asarray(observation["observation"], dtype=np.float64)
        goal = np.asarray(observation["desired_goal"], dtype=np.float64)
    else:
        flat = np.asarray(observation, dtype=np.float64)
        if flat.shape != (spec.state_dim,):
            raise ValueError(
                f"{spec.env_id} expert: expected the dict observation or a flat state of shape ({spec.state_dim},) "
                f"(observation ⊕ achieved_goal ⊕ desired_goal), got shape {flat.shape}; experts act on one "
                f"observation at a time"
            )
        obs = flat[: spec.observation_dim]
        goal = flat[spec.observation_dim + spec.goal_dim :]
    if obs.shape != (spec.observation_dim,) or goal.shape != (spec.goal_dim,):
        raise ValueError(
            f"{spec.env_id} expert: observation must have {spec.observation_dim} and desired_goal "
            f"{spec.goal_dim} entries, got {obs.shape} and {goal.shape}"
        )
    if not (np.isfinite(obs).all() and np.isfinite(goal).all()):
        raise ValueError(f"{spec.env_id} expert: observation contains NaN or inf: {obs}, goal {goal}")
    if spec.env_id == "FetchReach-v4":
        return FetchObservation(obs[0:3], None, None, obs[5:8], float(obs[3:5].sum()), goal)
    grip_velp = obs[20:23]
    return FetchObservation(
        obs[0:3], obs[3:6], obs[14:17] + grip_velp, grip_velp, float(obs[9:11].sum()), goal
    )


def _move(delta: np.ndarray, gain: float = 1.0) -> np.ndarray:
    """Position part of an action that moves the gripper by `delta` metres (clipped to one step)."""
    return np.clip(gain * delta / STEP_METRES, -1.0, 1.0)


def _action(move: np.ndarray, gripper: float) -> np.ndarray:
    return np.concatenate([move, [gripper]]).astype(np.float32)


class FetchExpert:
    """Base class: parses the observation and delegates to `act`; subclasses hold the phase logic."""

    env_id: str = ""

    def __init__(self) -> None:
        self.spec = get_spec(self.env_id)
        self.name = f"expert-{self.spec.short_name}"

    def reset(self, seed: int | None = None) -> None:
        """The experts are deterministic; the seed is accepted for the Policy protocol."""

    def __call__(self, observation: Any) -> np.ndarray:
        """The action (4,) float32 in [−1, 1] for one raw dict or flattened observation."""
        return self.act(split_observation(observation, self.spec))

    def act(self, o: FetchObservation) -> np.ndarray:
        raise NotImplementedError


class ReachExpert(FetchExpert):
    """FetchReach: move the gripper straight to the goal."""

    env_id = "FetchReach-v4"

    def act(self, o: FetchObservation) -> np.ndarray:
        return _action(_move(o.desired_goal - o.grip_pos, gain=1.5), 0.0)


class PushExpert(FetchExpert):
    """FetchPush (gripper blocked closed): go behind the block, opposite the goal, lower, push to the goal.

    "Behind" is recomputed from the block's current position every step, so a block that turns or drifts
    sideways is re-approached from the right side.
    """

    env_id = "FetchPush-v4"
    behind = 0.06  # gripper centre to block centre when pushing: half block (0.025) + finger + margin
    hover = 0.05  # height above the block while moving around it
    aligned = 0.015  # how close to the line behind the block the gripper must be before pushing
    push_gain = 0.3  # push speed per metre left to the goal (metres per step per metre)
    min_speed = 0.004  # metres per step
    max_speed = 0.03
    steer = 0.5  # fraction of the sideways offset from the push line corrected per step
    done = 0.015  # block this close to the goal: stop pushing

    def act(self, o: FetchObservation) -> np.ndarray:
        to_goal = o.desired_goal[:2] - o.object_pos[:2]  # (2,)
        dist = np.linalg.norm(to_goal)
        if dist < self.done:
            return _action(np.zeros(3), -1.0)  # block is at the goal: hold still
        u = to_goal / dist  # push direction in the table plane
        rel = o.grip_pos[:2] - o.object_pos[:2]  # gripper relative to block, (2,)
        along = rel @ u  # negative = behind the block
        lateral = rel - along * u
        push_z = o.object_pos[2]
        target_behind = o.object_pos[:2] - self.behind * u
        if along < -0.03 and np.linalg.norm(lateral) < self.aligned:
            # In position: lower to block height, then push along u. The block slides on after contact ends,
            # so the push speed falls with the remaining distance (a fast push overshoots the goal).
            if o.grip_pos[2] - push_z > 0.01:
                return _action(_move(np.array([*target_behind, push_z]) - o.grip_pos), -1.0)
            move = np.zeros(3)
            move[:2] = (
                u * np.clip(self.push_gain * dist, self.min_speed, self.max_speed) - self.steer * lateral
            )
            move[2] = push_z - o.grip_pos[2]
            return _action(_move(move), -1.0)
        # Not yet behind: go around the block above it, then come down behind it.
        near = np.linalg.norm(o.grip_pos[:2] - target_behind) < 0.02
        z = push_z if near else push_z + self.hover
        if not near and o.grip_pos[2] < push_z + self.hover - 0.02 and np.linalg.norm(rel) < 0.08:
            return _action(np.array([0.0, 0.0, 1.0]), -1.0)  # lift first so the block is not knocked away
        target = np.array([*target_behind, z])
        return _action(_move(target - o.grip_pos, gain=1.5), -1.0)


class PickAndPlaceExpert(FetchExpert):
    """FetchPickAndPlace: above the block with the gripper open, descend, close, lift, carry to the goal."""

    env_id = "FetchPickAndPlace-v4"
    hover = 0.05
    grasp_tol = 0.01

    def act(self, o: FetchObservation) -> np.ndarray:
        rel = o.object_pos - o.grip_pos  # (3,)
        xy_err = np.linalg.norm(rel[:2])
        holding = np.linalg.norm(rel) < 0.02 and o.gripper_width < 0.06
        if holding:
            # Carry: move the block (not the gripper) to the goal; the grasp offset is small but not zero.
            return _action(_move(o.desired_goal - o.object_pos, gain=1.5), -1.0)
        if np.linalg.norm(rel) < self.grasp_tol:
            return _action(np.zeros(3), -1.0)  # fingers around the block: close
        if xy_err > self.grasp_tol:
            # Line up above the block with the gripper open, at hover height.
            target = o.object_pos + np.array([0.0, 0.0, self.hover])
            if xy_err < 0.03:
                target[2] = max(o.object_pos[2], o.grip_pos[2])
            return _action(_move(target - o.grip_pos, gain=1.5), 1.0)
        return _action(_move(o.object_pos - o.grip_pos, gain=1.5), 1.0)  # descend onto the block, open


def launch_velocity(displacement: np.ndarray, decel: float) -> np.ndarray:
    """Puck velocity (2,) that makes a free slide end `displacement` (2,) metres away, in metres per step.

    MuJoCo's default pyramidal friction cone bounds |f_x| + |f_y|, so sliding friction acts along the
    larger velocity component only: that component falls at `decel` per step while the other stays, until
    both are equal and fall together along the diagonal. Integrating gives, with X ≥ Y the launch speeds
    along the major and minor axes, D_major = (X² + Y²)/(2·decel) and D_minor = X·Y/decel, so
    X ± Y = sqrt(2·decel·(D_major ± D_minor)).
    """
    d = np.abs(displacement)  # (2,)
    major = int(np.argmax(d))
    big, small = d[major], d[1 - major]
    s_plus = np.sqrt(2 * decel * (big + small))
    s_minus = np.sqrt(2 * decel * max(big - small, 0.0))
    speeds = np.zeros(2)
    speeds[major], speeds[1 - major] = (s_plus + s_minus) / 2, (s_plus - s_minus) / 2
    return np.sign(displacement) * speeds


class SlideExpert(FetchExpert):
    """FetchSlide (gripper blocked, slippery table): get behind the puck and push it off toward the goal.

    The puck's free slide is predictable (see `launch_velocity`), so at every step the expert computes the
    velocity the puck needs from where it is and pushes along that direction. Slow launches are made by a
    sustained push that speeds up gradually from a touch, so the release can be timed step by step; launches
    faster than the gripper can push are made by a strike, the puck leaving the impact about `bounce` times
    faster than the gripper (less precise). Either way the gripper lets go once the puck is fast enough, and
    goes again if the puck stops short within reach.
    """

    env_id = "FetchSlide-v4"
    radius = 0.025  # puck radius
    strike_gap = 0.03  # run-up between the gripper's contact point and the puck before a strike
    touch_gap = 0.005  # before a sustained push
    hover = 0.05
    aligned = 0.01
    decel = 0.0014  # metres per step² along the major axis (friction 0.1·g·(0.04 s)² ≈ 1.6 mm per step²)
    grip_speed = (
        0.033  # gripper metres per step per unit of action (measured: about 2/3 of the 5 cm mocap step)
    )
    sustain_max = 0.025  # fastest launch made by a sustained push, metres per step
    ramp = 0.004  # gripper speed-up per step during a sustained push
    bounce = 1.2  # the puck leaves an impact 1.15-1.4 times faster than the gripper hit it (tuned)
    done = 0.02
    corner = (0.0135, 0.0157)  # half extents of the closed fingers' footprint in x and y
    corner_min = 0.02  # below this share of w a face push is straight enough

    def _contact_offset(self, w: np.ndarray) -> np.ndarray:
        """Gripper centre minus its contact point with the puck when pushing along w (xy).

        The fingers' footprint is an axis-aligned box: a face pushes along its normal whatever the aim, so
        pushes at an angle are made with the corner that faces w.
        """
        return -np.sign(w) * np.array(self.corner) * (np.abs(w) > self.corner_min)

    def act(self, o: FetchObservation) -> np.ndarray:
        to_goal = o.desired_goal[:2] - o.object_pos[:2]  # (2,)
        dist = float(np.linalg.norm(to_goal))
        v = o.object_velp[:2]  # (2,) puck velocity, metres per step
        moving = np.linalg.norm(v) > 0.002
        if dist < self.done and not moving:
            return _action(np.zeros(3), -1.0)
        launch = launch_velocity(to_goal, self.decel)  # (2,)
        speed = float(np.linalg.norm(launch))
        w = launch / max(speed, 1e-9)  # push direction
        strike = speed > self.sustain_max
        gap = self.strike_gap if strike else self.touch_gap
        contact = o.object_pos[:2] - self.radius * w + self._contact_offset(w)
        rel = o.grip_pos[:2] - contact
        along = float(rel @ w)
        lateral = rel - along * w
        push_z = o.object_pos[2]
        low = o.grip_pos[2] - push_z < 0.01
        in_line = -(gap + 0.03) < along < 0.01 and np.linalg.norm(lateral) < self.aligned
        if in_line and low:
            v_along = float(v @ w)
            if v_along >= speed:
                return _action(np.array([*(-0.3 * w), 0.0]), -1.0)  # fast enough: let go, it coasts
            if strike:
                push = speed / self.bounce
            else:
                push = min(speed, max(v_along, float(o.grip_velp[:2] @ w), 0.0) + self.ramp)
            move = np.zeros(3)
            move[:2] = w * push - 0.5 * lateral
            move[2] = push_z - o.grip_pos[2]
            return _action(np.clip(move / self.grip_speed, -1.0, 1.0), -1.0)
        if moving:
            return _action(np.zeros(3), -1.0)  # the puck is sliding: keep out of its way
        start = contact - gap * w
        near = np.linalg.norm(o.grip_pos[:2] - start) < 0.01
        z = push_z if near else push_z + self.hover
        if (
            not near
            and o.grip_pos[2] < push_z + self.hover - 0.02
            and np.linalg.norm(o.grip_pos[:2] - o.object_pos[:2]) < 0.08
        ):
            return _action(np.array([0.0, 0.0, 1.0]), -1.0)  # lift first so the puck is not knocked away
        return _action(_move(np.array([*start, z]) - o.grip_pos, gain=1.5), -1.0)


@dataclass(frozen=True)
class ExpertRollouts:
    """Per-episode results of an expert: seeds, success at the last step, dense and sparse returns."""

    env_id: str
    seeds: list[int]
    successes: np.ndarray  # (episodes,) bool
    returns: np.ndarray  # (episodes,) dense return, −Σ goal distance
    sparse_returns: np.ndarray  # (episodes,) sparse return, minus the number of steps outside the goal

    @property
    def success_rate(self) -> float:
        return float(self.successes.mean())

    @property
    def mean_return(self) -> float:
        return float(self.returns.mean())


def rollout_expert(
    env_id: str, episodes: int = 100, first_seed: int = 0, progress: bool = False
) -> ExpertRollouts:
    """Run the scripted expert of `env_id` for `episodes` episodes, episode i reset with seed first_seed + i.

    Success is the env's `info["is_success"]` at the last step of the spec's horizon; the return is dense
    (−Σ goal distance). Returns an `ExpertRollouts` with one entry per episode.
    """
    from tqdm.auto import tqdm

    from .make import make_env

    if not is_int_at_least(episodes):
        raise ValueError(f"rollout_expert({env_id!r}): episodes must be a positive integer, got {episodes!r}")
    expert = get_expert(env_id)
    env = make_env(expert.spec.env_id, reward_type="dense", flatten=False)
    seeds = list(range(first_seed, first_seed + episodes))
    successes = np.zeros(episodes, dtype=bool)
    returns = np.zeros(episodes, dtype=np.float64)
    sparse_returns = np.zeros(episodes, dtype=np.float64)
    try:
        for i, seed in enumerate(tqdm(seeds, desc=expert.spec.env_id, disable=not progress, leave=False)):
            obs, _ = env.reset(seed=seed)
            expert.reset(seed)
            done, info = False, {}
            while not done:
                obs, reward, terminated, truncated, info = env.step(expert(obs))
                returns[i] += float(reward)
                sparse_returns[i] += float(goal_reward(obs["achieved_goal"], obs["desired_goal"], "sparse"))
                done = terminated or truncated
            successes[i] = bool(info.get("is_success", 0.0))
    finally:
        env.close()
    return ExpertRollouts(expert.spec.env_id, seeds, successes, returns, sparse_returns)


_EXPERTS: dict[str, type[FetchExpert]] = {
    cls.env_id: cls for cls in (ReachExpert, PushExpert, PickAndPlaceExpert, SlideExpert)
}


def expert_env_ids() -> list[str]:
    """The env ids that have a scripted expert (the four Fetch tasks)."""
    return list(_EXPERTS)


def get_expert(env_id: str) -> FetchExpert:
    """A new scripted expert for a Fetch env id or short name ("FetchPush-v4", "push").

    Raises ValueError for unknown ids and for envs without a scripted expert (MuJoCo: see envs/behavior.py).
    """
    spec = get_spec(env_id)
    if spec.env_id not in _EXPERTS:
        raise ValueError(
            f"no scripted expert for {spec.env_id}; scripted experts exist for {', '.join(_EXPERTS)} "
            f"(MuJoCo behaviour policies are trained, not scripted)"
        )
    return _EXPERTS[spec.env_id]()
