"""Env step throughput and overhead over raw pymunk, measured in one run.

    python benchmarks/bench_env.py [--steps 20000] [--rounds 5]

For each preset it times (a) the Gymnasium view made by gym.make (wrappers
included) with state observations and random actions, and (b) the same number
of raw ``pymunk.Space.step`` calls on an equal world built here with pymunk
alone (same balls, radius, thick walls, substeps). Rounds alternate between
the two; the medians are reported. The ratio (a)/(b) is the env's overhead.
"""

import argparse
import math
import platform
import statistics
import time

import gymnasium as gym
import numpy as np
import pymunk

import billiards_env  # noqa: F401
from billiards_env import GYM_IDS, get_config

STOVE_STEPS_PER_S = 310  # STOVE's numpy simulator at 50 substeps on this machine (issue 2; not measured here)


def raw_world(cfg, seed=0):
    rng = np.random.default_rng(seed)
    space = pymunk.Space()
    s = w = cfg.size
    for a, b in [((-s, -w), (2 * s, -w)), ((-s, s + w), (2 * s, s + w)), ((-w, -s), (-w, 2 * s)), ((s + w, -s), (s + w, 2 * s))]:
        seg = pymunk.Segment(space.static_body, a, b, w)
        seg.elasticity, seg.friction = 1.0, 0.0
        space.add(seg)
    for i in range(cfg.n_balls):
        body = pymunk.Body(body_type=pymunk.Body.KINEMATIC) if i == 0 else pymunk.Body(cfg.mass, math.inf)
        body.position = (s / 4 + 1.2 * cfg.radius * 2 * (i % 2), s / 4 + 2.2 * cfg.radius * i)
        v = rng.normal(size=2)
        body.velocity = tuple(0.3 * v / np.linalg.norm(v))
        shape = pymunk.Circle(body, cfg.radius)
        shape.elasticity, shape.friction = 1.0, 0.0
        space.add(body, shape)
    return space


def time_raw(cfg, steps):
    space = raw_world(cfg)
    dt, sub = 1.0 / cfg.substeps, cfg.substeps
    step = space.step
    t0 = time.perf_counter()
    for _ in range(steps):
        for _ in range(sub):
            step(dt)
    return (time.perf_counter() - t0) / steps


def time_env(env_id, steps):
    env = gym.make(env_id)
    env.reset(seed=0)
    env.action_space.seed(0)
    actions = [env.action_space.sample() for _ in range(steps)]
    t0 = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    return (time.perf_counter() - t0) / steps


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    print(f"machine: {platform.node()} {platform.processor() or platform.machine()}, python {platform.python_version()}, "
          f"pymunk {pymunk.version}")
    print(f"{args.rounds} alternating rounds of {args.steps} env steps; medians\n")
    print("| env id | substeps | env step (us) | env steps/s | raw pymunk (us) | overhead env/raw | vs STOVE 310/s |")
    print("|---|---|---|---|---|---|---|")
    for env_id in ("Billiards-AvoidDiscrete-v0", "Billiards-Avoid-v0"):
        cfg = get_config(GYM_IDS[env_id])
        env_t, raw_t = [], []
        for _ in range(args.rounds):
            env_t.append(time_env(env_id, args.steps))
            raw_t.append(time_raw(cfg, args.steps))
        ratios = [e / r for e, r in zip(env_t, raw_t)]
        e, r = statistics.median(env_t), statistics.median(raw_t)
        print(f"| {env_id} | {cfg.substeps} | {e * 1e6:.1f} | {1 / e:,.0f} | {r * 1e6:.1f} | "
              f"{statistics.median(ratios):.2f}x (range {min(ratios):.2f}-{max(ratios):.2f}) | {1 / e / STOVE_STEPS_PER_S:.0f}x |")
    print("\ntarget: overhead <= 3x; STOVE's figure is quoted from the issue, not measured in this run")


if __name__ == "__main__":
    main()
