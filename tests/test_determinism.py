"""Same seed, same trajectory: over many steps, across processes, and when a
world is set to a recorded state."""

import contextlib
import hashlib
import io
import subprocess
import sys
from unittest import mock

import gymnasium as gym
import numpy as np
import pytest

import billiards_env  # noqa: F401
from billiards_env import World, billiards_v0, get_config

EPISODE_SCRIPT = """
import hashlib, sys
import numpy as np
import gymnasium as gym
import billiards_env
env = gym.make(sys.argv[1], ball_policy="random")
env.action_space.seed(5)
h = hashlib.sha256()
obs, _ = env.reset(seed=123)
h.update(obs.tobytes())
for _ in range(300):
    obs, r, term, trunc, info = env.step(env.action_space.sample())
    h.update(obs.tobytes()); h.update(np.float64(r).tobytes())
    if term or trunc:
        obs, _ = env.reset()
        h.update(obs.tobytes())
print(h.hexdigest())
"""


def run_hash(env_id: str) -> str:
    """Run EPISODE_SCRIPT in this process and return the hash it prints."""
    buf = io.StringIO()
    with mock.patch.object(sys, "argv", ["-c", env_id]), contextlib.redirect_stdout(buf):
        exec(EPISODE_SCRIPT, {})
    return buf.getvalue().strip()


@pytest.mark.parametrize("env_id", ["Billiards-Avoid-v0", "Billiards-AvoidDiscrete-v0", "Billiards-AvoidCrowded-v0"])
def test_same_seed_same_trajectory_across_processes(env_id):
    here = run_hash(env_id)
    again = run_hash(env_id)
    other = subprocess.run(
        [sys.executable, "-c", EPISODE_SCRIPT, env_id], capture_output=True, text=True, check=True
    ).stdout.strip()
    assert here == again == other


def test_different_seeds_differ():
    env = gym.make("Billiards-Avoid-v0")
    a, _ = env.reset(seed=1)
    b, _ = env.reset(seed=2)
    assert not np.array_equal(a, b)


@pytest.mark.parametrize("preset", ["avoid-continuous", "avoid-discrete", "multi-billiards"])
def test_parallel_env_multistep_determinism(preset):
    # parallel_seed_test in PettingZoo 1.27 compares only the first step; compare 300.
    def trajectory():
        env = billiards_v0.parallel_env(preset=preset, max_cycles=300)
        obs, _ = env.reset(seed=42)
        for i, agent in enumerate(env.possible_agents):
            env.action_space(agent).seed(100 + i)
        h = hashlib.sha256(obs["ego"].tobytes())
        while env.agents:
            actions = {a: env.action_space(a).sample() for a in env.agents}
            obs, rewards, *_ = env.step(actions)
            h.update(obs["ego"].tobytes())
            h.update(repr(sorted(rewards.items())).encode())
        return h.hexdigest()

    assert trajectory() == trajectory()


@pytest.mark.parametrize("preset", ["avoid-continuous", "avoid-discrete", "avoid-crowded", "multi-billiards"])
def test_replay_from_recorded_state_is_bit_exact(preset):
    cfg = get_config(preset)
    rng = np.random.default_rng(0)
    recorder = World(cfg)
    recorder.set_state(recorder.sample_initial_state(rng))
    states, actions = [recorder.get_state()], []
    for _ in range(1000):
        if cfg.action_mode == "discrete":
            a = int(rng.integers(9))
        else:
            a = rng.uniform(-2, 2, size=2)
        balls = rng.uniform(-1, 1, size=(cfg.n_balls - 1, 2)) * (rng.random() < 0.3)
        actions.append((a, balls))
        recorder.step(a, balls)
        states.append(recorder.get_state())
    # a separate world (and the recorder itself, reused) jumps to recorded states
    for replay in (World(cfg), recorder):
        for start in range(0, 1000, 37):
            replay.set_state(states[start])
            for t in range(start, min(start + 25, 1000)):
                replay.step(*actions[t])
                assert np.array_equal(replay.get_state(), states[t + 1]), (start, t)
