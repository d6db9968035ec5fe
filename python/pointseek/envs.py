"""pointseek's simulator as Gymnasium environments.

`PointSeekEnv` is one environment (a `gymnasium.Env`); `PointSeekVectorEnv` steps several on Rust
threads with the GIL released (a `gymnasium.vector.VectorEnv`, next-step autoreset). Both run the
Rust simulator of the `sim` crate through the extension module `pointseek._pointseek`.

Episodes are those of `actor simulate`: `reset(seed=s)` plays the first episode of
`actor simulate --seed s` (scene, targets, start pose), and `reset()` without a seed the next
episode of the same stream. Actions are the simulator's six (`ACTIONS`): the same actions give the
same clouds and rewards as the Rust simulator. The reward is the paper's eq. (1) counted with the
oracle's (ground-truth) labels; the collision-free rule is the caller's to apply (the legal-move
mask is in `info`).

**Blocked moves.** A move into a wall, a target or out of the scene leaves the sensor where it is,
pays `env.collision_reward` (0 by default), sets `info["collided"]` and counts as a step: every
episode ends within `env.episode_steps` (100) `step` calls whatever the actions, truncated at the
last one, so a deterministic policy that settles on a blocked move cannot hang an evaluation. By
default (`env.collision_free = true`, the paper's collision-free exploration) a blocked move does
not end the episode; with `overrides={"env.collision_free": False}` it terminates it, as in the
paper's MDP. An episode of legal moves is the Rust simulator's (`actor simulate`) step for step.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from gymnasium.wrappers import TimeLimit

from . import _pointseek

#: The simulator's actions, in the order of the action space.
ACTIONS: tuple[str, ...] = tuple(_pointseek.ACTIONS)

#: `step` calls per episode under both presets (`env.episode_steps`), blocked moves included: the
#: `max_episode_steps` the environment ids are registered with.
EPISODE_STEPS: int = int(_pointseek.EPISODE_STEPS)


def _set_value(key: str, value: Any) -> str:
    """A Python value as `--set key=value` writes it (TOML)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        if not math.isfinite(value):
            raise ValueError(f"overrides[{key!r}] = {value!r}: not a finite number")
        return repr(float(value))
    if isinstance(value, str):
        return value
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(_set_value(key, v) for v in value) + "]"
    raise ValueError(f"overrides[{key!r}] = {value!r}: unsupported type {type(value).__name__}")


def _overrides(overrides: dict[str, Any] | None) -> list[tuple[str, str]]:
    if overrides is None:
        return []
    if not isinstance(overrides, dict):
        raise ValueError(f"overrides: a dict of config keys, not {type(overrides).__name__}")
    out = []
    for k, v in overrides.items():
        if not isinstance(k, str) or "=" in k or not k:
            raise ValueError(f"overrides: key {k!r} is not a config key like 'cloud.max_points'")
        out.append((k, _set_value(k, v)))
    return out


def _single_spaces(max_points: int, scene_size: tuple[int, int]) -> tuple[spaces.Dict, spaces.Discrete]:
    # Agent-frame coordinates (cells) of points inside the scene: within twice its longer side.
    bound = 2.0 * float(max(scene_size))
    observation = spaces.Dict(
        {
            # The padded agent-frame cloud as the network sees it: real points first, then zeros.
            "points": spaces.Box(low=-bound, high=bound, shape=(max_points, 3), dtype=np.float32),
            "num_points": spaces.Discrete(max_points + 1),
            # Cell x, cell y, yaw in quarter turns counter-clockwise from +x.
            "pose": spaces.MultiDiscrete([scene_size[0], scene_size[1], 4]),
        }
    )
    return observation, spaces.Discrete(len(ACTIONS))


class PointSeekEnv(gymnasium.Env):
    """Active search and coverage in the paper's simulator (Rosynski & Busoniu, §3).

    Args:
        scenario: a built-in scene (`"three-rooms"`, the paper's; `"one-room"`) or a scenario file.
        preset: `"cpu"` or `"paper"` (sensor, cloud size, episode length).
        overrides: config keys and values, as the binaries' `--set key=value` takes them, e.g.
            `{"cloud.max_points": 512, "env.episode_steps": 50}`.
        render_mode: `None` or `"rgb_array"` (the top view).

    Bad arguments (an unknown key, a value of the wrong type, an unknown scenario or preset) raise
    `ValueError` naming them.

    An episode lasts at most `episode_steps` (`env.episode_steps`, 100) `step` calls: a blocked
    move (`info["collided"]`, reward `env.collision_reward` = 0) does not move the sensor but
    counts, and the last call is truncated. `gymnasium.make` wraps it in a `TimeLimit` of the same
    length (see `registered`), so `env.spec.max_episode_steps` is its length, overrides included.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        scenario: str = "three-rooms",
        preset: str = "cpu",
        overrides: dict[str, Any] | None = None,
        render_mode: str | None = None,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r}: one of {self.metadata['render_modes']} or None")
        self._sim = _pointseek.Simulator(str(scenario), str(preset), _overrides(overrides))
        self.render_mode = render_mode
        self.max_points = self._sim.max_points
        #: `step` calls per episode, blocked moves included.
        self.episode_steps = int(self._sim.episode_steps)
        self.observation_space, self.action_space = _single_spaces(self.max_points, self._sim.scene_size)
        self._started = False

    def _observation(self) -> dict[str, Any]:
        points = np.frombuffer(self._sim.points(), dtype="<f4").reshape(self.max_points, 3).astype(np.float32)
        return {
            "points": points,
            "num_points": np.int64(self._sim.num_points),
            "pose": np.array(self._sim.pose, dtype=np.int64),
        }

    def _info(self) -> dict[str, Any]:
        return {
            "target_points": self._sim.target_points,
            "coverage": self._sim.coverage,
            "collisions": self._sim.collisions,
            "legal_mask": np.array(self._sim.legal_mask(), dtype=bool),
            "labels": np.frombuffer(self._sim.labels(), dtype=np.uint8).copy(),
        }

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is None and not self._started:
            # No stream yet: one drawn from Gymnasium's generator (itself seeded from entropy).
            seed = int(self.np_random.integers(0, 2**63 - 1))
        if seed is not None and not 0 <= seed < 2**64:
            raise ValueError(f"seed {seed}: not in 0..2**64")
        self._sim.reset(seed)
        self._started = True
        return self._observation(), self._info()

    def step(self, action):
        """One move; a blocked one (`info["collided"]`) pays `env.collision_reward` (0), leaves the
        sensor in place and counts against the `episode_steps` calls of the episode."""
        if not self._started:
            raise gymnasium.error.ResetNeeded("call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r}: not in {self.action_space}")
        reward, terminated, truncated, collided = self._sim.step(int(action))
        info = self._info()
        info["collided"] = collided
        return self._observation(), float(reward), terminated, truncated, info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        w, h, rgb = self._sim.render()
        return np.frombuffer(rgb, dtype=np.uint8).reshape(h, w, 3).copy()

    def world_cloud(self) -> tuple[np.ndarray, np.ndarray]:
        """The episode's whole cloud in the world frame (cells, uncapped) and its ground-truth labels:
        what `actor simulate --save-ply` writes at the end of an episode."""
        points, labels = self._sim.cloud()
        return (
            np.frombuffer(points, dtype="<f4").reshape(-1, 3).astype(np.float32),
            np.frombuffer(labels, dtype=np.uint8).copy(),
        )

    def random_action(self) -> int:
        """A legal action from the simulator's own random stream, as `actor simulate --policy random`."""
        return self._sim.random_action()

    def oracle_action(self) -> int:
        """The one-step greedy oracle's action: the legal one of largest immediate ground-truth reward
        (it sees the next observation in advance), ties broken by its seeded stream."""
        return self._sim.oracle_action()


def registered(**kwargs: Any) -> gymnasium.Env:
    """The entry point of the registered ids: a `PointSeekEnv` of `kwargs` in a `TimeLimit` of its
    own `episode_steps`, so that `gymnasium.make(id, overrides={"env.episode_steps": n})` gives
    `env.spec.max_episode_steps == n` (the ids register no fixed limit, which an override would
    contradict); a smaller `max_episode_steps=` given to `make` adds its own `TimeLimit` outside."""
    env = PointSeekEnv(**kwargs)
    return TimeLimit(env, max_episode_steps=env.episode_steps)


class PointSeekVectorEnv(VectorEnv):
    """`num_envs` simulators stepped together on Rust threads with the GIL released.

    Autoreset is Gymnasium 1.x's next-step mode: the step after an environment's episode ends
    resets it (its action is ignored; reward 0, neither terminated nor truncated). `reset(seed=s)`
    seeds environment i with `s + i`, as Gymnasium's own vector environments do, so environment i
    plays exactly what `PointSeekEnv().reset(seed=s + i)` followed by `reset()`s would. Episodes
    end as `PointSeekEnv`'s: within `episode_steps` `step` calls, blocked moves included.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int,
        scenario: str = "three-rooms",
        preset: str = "cpu",
        overrides: dict[str, Any] | None = None,
        threads: int | None = None,
    ):
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs {num_envs!r}: a positive integer")
        self._sim = _pointseek.VectorSimulator(num_envs, str(scenario), str(preset), _overrides(overrides), threads)
        self.num_envs = num_envs
        self.max_points = self._sim.max_points
        #: `step` calls per episode of each environment, blocked moves included.
        self.episode_steps = int(self._sim.episode_steps)
        self.single_observation_space, self.single_action_space = _single_spaces(self.max_points, self._sim.scene_size)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.render_mode = None
        self._started = False

    def _unpack(self, batch) -> tuple[dict[str, Any], np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        n, k = self.num_envs, self.max_points
        (points, num, poses, rewards, term, trunc, coll, targets, coverage, collisions, legal, labels) = batch
        obs = {
            "points": np.frombuffer(points, dtype="<f4").reshape(n, k, 3).copy(),
            "num_points": np.frombuffer(num, dtype="<i8").copy(),
            "pose": np.frombuffer(poses, dtype="<i8").reshape(n, 3).copy(),
        }
        everyone = np.ones(n, dtype=bool)
        infos = {
            "target_points": np.frombuffer(targets, dtype="<i8").copy(),
            "coverage": np.frombuffer(coverage, dtype="<f8").copy(),
            "collisions": np.frombuffer(collisions, dtype="<i8").copy(),
            "legal_mask": np.frombuffer(legal, dtype=np.uint8).reshape(n, len(ACTIONS)).astype(bool),
            "labels": np.frombuffer(labels, dtype=np.uint8).reshape(n, k).copy(),
            "collided": np.frombuffer(coll, dtype=np.uint8).astype(bool),
        }
        for key in list(infos):
            infos["_" + key] = everyone
        rewards = np.frombuffer(rewards, dtype="<f8").copy()
        terminated = np.frombuffer(term, dtype=np.uint8).astype(bool)
        truncated = np.frombuffer(trunc, dtype=np.uint8).astype(bool)
        return obs, rewards, terminated, truncated, infos

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None):
        if seed is None:
            if not self._started:
                rng = np.random.default_rng()
                seeds = [int(rng.integers(0, 2**63 - 1)) for _ in range(self.num_envs)]
            else:
                seeds = [None] * self.num_envs
        elif isinstance(seed, int):
            seeds = [seed + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed: {len(seeds)} seeds for {self.num_envs} environments")
        obs, _, _, _, infos = self._unpack(self._sim.reset(seeds))
        del infos["collided"], infos["_collided"]
        self._started = True
        return obs, infos

    def step(self, actions):
        if not self._started:
            raise gymnasium.error.ResetNeeded("call reset() before step()")
        actions = np.asarray(actions)
        if actions.shape != (self.num_envs,):
            raise ValueError(f"actions: shape {actions.shape}, expected ({self.num_envs},)")
        return self._unpack(self._sim.step(actions.astype(np.int64).tolist()))

    def random_actions(self) -> np.ndarray:
        """One legal action per environment from each one's random stream."""
        return np.array(self._sim.random_actions(), dtype=np.int64)
