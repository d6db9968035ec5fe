"""Tests of the `pointseek` package: Gymnasium's checker, trajectories equal to the Rust
simulator's (`actor simulate`), the vector environment against single ones, bad arguments.

The Rust binaries come from the workspace build (`POINTSEEK_BIN_DIR`, default `target/debug` of
the repository), as deploy/test.sh builds them before these tests.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import pointseek

REPO = Path(__file__).resolve().parents[2]
# Small and fast, and valid for both the Python and the Rust side.
SMALL = {"env.episode_steps": 30}


def actor_bin() -> Path:
    d = Path(os.environ.get("POINTSEEK_BIN_DIR", REPO / "target" / "debug"))
    p = d / "actor"
    if not p.exists():
        pytest.fail(f"{p} not built: run `cargo build --workspace` (deploy/test.sh does)")
    return p


@pytest.mark.parametrize("env_id", sorted(pointseek.ENVIRONMENTS))
def test_check_env_passes_without_a_warning(env_id):
    env = gymnasium.make(env_id, overrides=SMALL, render_mode="rgb_array")
    assert env.spec.max_episode_steps == SMALL["env.episode_steps"], "the TimeLimit is the episode's length"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert [str(w.message) for w in caught] == []
    frame = env.unwrapped.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.std() > 0, "an empty top view"


def test_spaces_follow_the_config():
    env = pointseek.make(overrides={"cloud.max_points": 256, "network.stage_points": [256, 64, 16]})
    assert env.observation_space["points"].shape == (256, 3)
    assert env.action_space.n == 6 == len(pointseek.ACTIONS)
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    n = int(obs["num_points"])
    assert np.all(obs["points"][n:] == 0), "padding is zeros"
    assert info["legal_mask"].shape == (6,) and info["legal_mask"].dtype == bool
    assert info["labels"].shape == (256,) and set(np.unique(info["labels"])) <= {0, 1}


def rust_simulate(seed: int, policy: str, episodes: int, ply_dir: Path) -> dict:
    sets = [f"{k}={v}" for k, v in SMALL.items()] + ["reward.labels=oracle"]
    args = [str(actor_bin()), "simulate", "--seed", str(seed), "--episodes", str(episodes), "--policy", policy]
    args += ["--json", "--save-ply", str(ply_dir)]
    for s in sets:
        args += ["--set", s]
    out = subprocess.run(args, check=True, capture_output=True, text=True, timeout=600)
    return json.loads(out.stdout)


def read_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    lines = path.read_text().splitlines()
    end = lines.index("end_header")
    rows = [line.split() for line in lines[end + 1 :]]
    points = np.array([[float(r[0]), float(r[1]), float(r[2])] for r in rows], dtype=np.float32).reshape(-1, 3)
    labels = np.array([int(r[6]) for r in rows], dtype=np.uint8)
    return points, labels


@pytest.mark.parametrize("policy,seed", [("random", 11), ("greedy", 5)])
def test_trajectories_equal_the_rust_simulators(policy, seed, tmp_path):
    """Two episodes of `actor simulate --seed S --policy P` against reset(seed=S), the same
    policy's actions, reset(): returns, steps, collisions, coverage and the final cloud, point
    for point."""
    rust = rust_simulate(seed, policy, 2, tmp_path)
    env = pointseek.make(overrides=SMALL)
    for episode, expected in enumerate(rust["per_episode"]):
        env.reset(seed=seed) if episode == 0 else env.reset()
        total, steps, terminated, truncated = 0.0, 0, False, False
        while not (terminated or truncated):
            a = env.random_action() if policy == "random" else env.oracle_action()
            _, reward, terminated, truncated, info = env.step(a)
            total += reward
            steps += 1
        assert steps == expected["steps"] + expected["collisions"]
        assert info["collisions"] == expected["collisions"]
        assert info["target_points"] == expected["final_target_points"]
        assert abs(total - expected["episode_return"]) < 1e-3, (total, expected["episode_return"])
        assert abs(info["coverage"] - expected["final_coverage"]) < 1e-9
        points, labels = env.world_cloud()
        ply_points, ply_labels = read_ply(tmp_path / f"episode-{episode:04}.ply")
        assert points.shape == ply_points.shape == (expected["final_points"], 3)
        np.testing.assert_array_equal(points, ply_points)
        np.testing.assert_array_equal(labels, ply_labels)


def test_the_same_actions_give_the_same_clouds_and_rewards():
    a, b = pointseek.make(overrides=SMALL), pointseek.make(overrides=SMALL)
    oa, _ = a.reset(seed=42)
    ob, _ = b.reset(seed=42)
    rng = np.random.default_rng(0)
    done = False
    while not done:
        np.testing.assert_array_equal(oa["points"], ob["points"])
        assert oa["num_points"] == ob["num_points"] and np.all(oa["pose"] == ob["pose"])
        act = int(rng.integers(0, 6))
        oa, ra, ta, tra, _ = a.step(act)
        ob, rb, tb, trb, _ = b.step(act)
        assert ra == rb and ta == tb and tra == trb
        done = ta or tra


def test_the_vector_env_equals_single_envs():
    n, seed, steps = 3, 100, 70  # past the 30-step episodes: autoreset included
    vec = pointseek.make_vec(n, overrides=SMALL, threads=2)
    singles = [pointseek.make(overrides=SMALL) for _ in range(n)]
    vobs, _ = vec.reset(seed=seed)
    sobs = [e.reset(seed=seed + i)[0] for i, e in enumerate(singles)]
    ended = [False] * n
    rng = np.random.default_rng(1)
    for _ in range(steps):
        for i in range(n):
            np.testing.assert_array_equal(vobs["points"][i], sobs[i]["points"])
            assert vobs["num_points"][i] == sobs[i]["num_points"]
            np.testing.assert_array_equal(vobs["pose"][i], sobs[i]["pose"])
        actions = rng.integers(0, 6, size=n)
        vobs, vr, vt, vtr, _ = vec.step(actions)
        for i, e in enumerate(singles):
            if ended[i]:  # next-step autoreset: the action is ignored
                sobs[i], _ = e.reset()
                r, t, tr = 0.0, False, False
            else:
                sobs[i], r, t, tr, _ = e.step(int(actions[i]))
            assert (vr[i], vt[i], vtr[i]) == (r, t, tr), f"env {i}"
            ended[i] = t or tr
    assert vec.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.NEXT_STEP


@pytest.mark.parametrize(
    "kwargs,named",
    [
        ({"overrides": {"cloud.max_pointz": 512}}, "cloud.max_pointz"),
        ({"overrides": {"cloud.max_points": "many"}}, "cloud.max_points"),
        ({"overrides": {"env.episode_steps": 1.5}}, "env.episode_steps"),
        ({"overrides": {"cloud.voxel": object()}}, "cloud.voxel"),
        ({"overrides": {"reward.labels": "discriminator"}}, "reward.labels"),
        ({"scenario": "no-such-scene"}, "no-such-scene"),
        ({"preset": "gpu"}, "preset"),
    ],
)
def test_bad_arguments_raise_value_error_naming_them(kwargs, named):
    with pytest.raises(ValueError, match=named.replace(".", r"\.")):
        pointseek.make(**kwargs)


def test_a_scenario_file(tmp_path):
    text = (REPO / "sim" / "scenarios" / "one-room.toml").read_text()
    f = tmp_path / "mine.toml"
    f.write_text(text)
    env = pointseek.make(scenario=str(f), overrides=SMALL)
    obs, _ = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    bad = tmp_path / "bad.toml"
    bad.write_text(text + "\nnot toml at all ===\n")
    with pytest.raises(ValueError, match="bad.toml"):
        pointseek.make(scenario=str(bad))


def test_the_example_prints_what_actor_simulate_does(tmp_path):
    example = REPO / "python" / "examples" / "random_and_oracle.py"
    out = subprocess.run(
        [sys.executable, str(example), "--episodes", "2", "--seed", "7"], check=True, capture_output=True, text=True, timeout=600
    ).stdout
    printed = {line.split(":")[0]: float(line.split("mean return ")[1].split()[0]) for line in out.splitlines()}
    for policy in ("random", "greedy"):
        args = [str(actor_bin()), "simulate", "--seed", "7", "--episodes", "2", "--policy", policy, "--json"]
        args += ["--set", "reward.labels=oracle"]
        rust = json.loads(subprocess.run(args, check=True, capture_output=True, text=True, timeout=600).stdout)
        assert abs(printed[policy] - rust["mean_return"]) < 5e-3, (policy, printed[policy], rust["mean_return"])


def blocked_action(env, info) -> tuple[int, int]:
    """Drives `env` (just reset, `info` its reset's) forward while forward is legal: forward's
    index and the steps taken."""
    forward = pointseek.ACTIONS.index("Forward")
    for steps in range(env.unwrapped.episode_steps):
        if not info["legal_mask"][forward]:
            return forward, steps
        _, _, terminated, truncated, info = env.step(forward)
        assert not (terminated or truncated)
    pytest.fail("forward never blocked")


@pytest.mark.parametrize("overrides", [{}, SMALL])
def test_a_policy_that_keeps_choosing_a_blocked_move_ends_within_the_limit(overrides):
    """Seed 3: forward is blocked after a few steps; forward for ever must still end the episode,
    truncated at the limit's call, each blocked move paying 0 and counted."""
    env = gymnasium.make("pointseek/ThreeRooms-v0", overrides=overrides)
    limit = env.unwrapped.episode_steps
    assert env.spec.max_episode_steps == limit == overrides.get("env.episode_steps", pointseek.EPISODE_STEPS)
    obs, info = env.reset(seed=3)
    a, calls = blocked_action(env, info)
    assert 0 < calls < limit
    blocked, pose = 0, None
    while True:
        obs, reward, terminated, truncated, info = env.step(a)
        calls += 1
        blocked += 1
        assert info["collided"] and reward == 0.0
        assert pose is None or np.array_equal(obs["pose"], pose), "a blocked move moved the sensor"
        pose = obs["pose"]
        if terminated or truncated:
            break
        assert calls < limit, f"the episode ran past its limit of {limit} calls"
    assert truncated and not terminated and calls == limit
    assert info["collisions"] == blocked
    with pytest.raises(ValueError, match="reset"):
        env.unwrapped.step(a)


def test_a_collision_terminates_when_the_collision_free_rule_is_off():
    env = pointseek.make(overrides={"env.collision_free": False})
    _, info = env.reset(seed=3)
    a, _ = blocked_action(env, info)
    _, reward, terminated, truncated, info = env.step(a)
    assert terminated and not truncated and info["collided"] and reward == 0.0


def test_the_vector_env_ends_blocked_episodes_within_the_limit():
    n = 3
    vec = pointseek.make_vec(n, overrides=SMALL, threads=2)
    limit = vec.episode_steps
    assert limit == SMALL["env.episode_steps"]
    vec.reset(seed=3)
    # Always the same action in every env (forward): each env is blocked sooner or later, and
    # the blocked ones keep choosing it.
    forward = pointseek.ACTIONS.index("Forward")
    ends = [[] for _ in range(n)]
    length = [0] * n
    just_ended = [False] * n
    for _ in range(3 * (limit + 1)):
        _, _, term, trunc, info = vec.step(np.full(n, forward))
        for i in range(n):
            if just_ended[i]:  # the autoreset step
                just_ended[i] = False
                continue
            length[i] += 1
            if term[i] or trunc[i]:
                ends[i].append((length[i], bool(trunc[i]), int(info["collisions"][i])))
                length[i], just_ended[i] = 0, True
            assert length[i] < limit or just_ended[i], f"env {i} ran past its limit"
    for i in range(n):
        assert len(ends[i]) >= 2, f"env {i}: {ends[i]}"
        assert all(steps == limit and truncated for steps, truncated, _ in ends[i]), ends[i]
        assert any(collisions > 0 for _, _, collisions in ends[i]), "forward never blocked"


def test_a_deterministic_evaluation_loop_finishes():
    """Stable-Baselines3's `evaluate_policy` written out (deterministic actions, episodes counted
    by `terminated or truncated` of the `gymnasium.make` environment) with a policy that prefers a
    blocked move: five episodes finish within five limits of calls."""
    env = gymnasium.make("pointseek/ThreeRooms-v0")
    forward = pointseek.ACTIONS.index("Forward")
    obs, _ = env.reset(seed=0)
    returns, ret, calls = [], 0.0, 0
    while len(returns) < 5:
        obs, reward, terminated, truncated, _ = env.step(forward)  # deterministic: always forward
        ret += float(reward)
        calls += 1
        assert calls <= 5 * env.spec.max_episode_steps, f"{len(returns)} episodes after {calls} calls"
        if terminated or truncated:
            returns.append(ret)
            ret = 0.0
            obs, _ = env.reset()
    assert calls == 5 * env.spec.max_episode_steps


def test_gymnasiums_limit_is_the_episodes_length_and_a_smaller_one_wins():
    for overrides, limit in [({}, pointseek.EPISODE_STEPS), (SMALL, 30)]:
        env = gymnasium.make("pointseek/ThreeRooms-v0", overrides=overrides)
        assert env.spec.max_episode_steps == limit == env.unwrapped.episode_steps
    env = gymnasium.make("pointseek/ThreeRooms-v0", overrides=SMALL, max_episode_steps=10)
    assert env.spec.max_episode_steps == 10
    env.reset(seed=0)
    calls = 1
    while not any(env.step(env.unwrapped.random_action())[2:4]):
        calls += 1
    assert calls == 10


def test_the_readmes_python_lines_run_as_written(tmp_path, monkeypatch):
    """Issue 46 item 8: the README's Python block runs as written (its `my-scene.toml` is a copy of
    a shipped scene in the working directory), so the next drift of the API fails here."""
    readme = (REPO / "README.md").read_text()
    blocks = readme.split("```python\n")[1:]
    assert len(blocks) == 1, "the README has one Python block"
    code = blocks[0].split("```", 1)[0]
    assert "my-scene.toml" in code
    (tmp_path / "my-scene.toml").write_text((REPO / "sim" / "scenarios" / "one-room.toml").read_text())
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)
    assert scope["env"].unwrapped is not None and scope["vec"].num_envs == 8
    assert np.isfinite(scope["reward"])
