"""pointseek: the three-room simulator of active target search and coverage in point clouds
(Rosynski & Busoniu, *Encoder-Decoder Reinforcement Learning for Active Search and Coverage in
Point Clouds*) as Gymnasium environments, its reward and its greedy oracle.

    import gymnasium, pointseek
    env = gymnasium.make("pointseek/ThreeRooms-v0")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.unwrapped.oracle_action())

`pointseek.make(scenario=..., preset=..., overrides={...})` takes a scenario file and the config
keys of the binaries' `--set`; `pointseek.make_vec(n, ...)` steps `n` environments on Rust
threads.
"""

from __future__ import annotations

from typing import Any

import gymnasium

from .envs import ACTIONS, EPISODE_STEPS, PointSeekEnv, PointSeekVectorEnv

__all__ = ["ACTIONS", "EPISODE_STEPS", "PointSeekEnv", "PointSeekVectorEnv", "make", "make_vec"]

#: Registered environment ids and their scenarios.
ENVIRONMENTS = {"pointseek/ThreeRooms-v0": "three-rooms", "pointseek/OneRoom-v0": "one-room"}

for _id, _scenario in ENVIRONMENTS.items():
    if _id not in gymnasium.registry:
        gymnasium.register(
            id=_id,
            # The environment ends every episode itself within env.episode_steps step calls,
            # blocked moves included; the entry point wraps it in a TimeLimit of that length, so
            # spec.max_episode_steps agrees with it whatever the overrides (a fixed registered
            # limit would not: 100 beside an env.episode_steps override).
            entry_point="pointseek.envs:registered",
            kwargs={"scenario": _scenario},
            max_episode_steps=None,
        )


def make(
    scenario: str = "three-rooms",
    preset: str = "cpu",
    overrides: dict[str, Any] | None = None,
    render_mode: str | None = None,
) -> PointSeekEnv:
    """One environment: `scenario` a built-in name or a scenario file, `preset` `"cpu"` or
    `"paper"`, `overrides` config keys as `--set` takes them (`{"cloud.max_points": 512}`)."""
    return PointSeekEnv(scenario=scenario, preset=preset, overrides=overrides, render_mode=render_mode)


def make_vec(
    num_envs: int,
    scenario: str = "three-rooms",
    preset: str = "cpu",
    overrides: dict[str, Any] | None = None,
    threads: int | None = None,
) -> PointSeekVectorEnv:
    """`num_envs` environments stepped together on up to `threads` Rust threads (default: one per
    core), with Gymnasium's next-step autoreset."""
    return PointSeekVectorEnv(num_envs, scenario=scenario, preset=preset, overrides=overrides, threads=threads)
