"""10,000 resets leave memory flat (a pymunk env in PettingZoo once leaked
collision handlers across resets)."""

import gc
import os

import numpy as np
import pytest

from billiards_env import BilliardsEnv, billiards_v0


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@pytest.mark.skipif(not os.path.exists("/proc/self/statm"), reason="needs Linux /proc")
@pytest.mark.parametrize("make", [lambda: BilliardsEnv("avoid-continuous"), lambda: billiards_v0.parallel_env()])
def test_ten_thousand_resets_leave_memory_flat(make):
    env = make()
    step_action = {"ego": np.zeros(2), "ball_1": np.zeros(2), "ball_2": np.zeros(2)}

    def cycle(n):
        for i in range(n):
            env.reset(seed=i)
            if isinstance(env, BilliardsEnv):
                env.step(np.zeros(2))
            else:
                env.step(step_action)

    cycle(500)  # warm-up: allocator pools, caches
    gc.collect()
    rss0, objects0 = rss_bytes(), len(gc.get_objects())
    cycle(10_000)
    gc.collect()
    rss1, objects1 = rss_bytes(), len(gc.get_objects())
    assert objects1 - objects0 < 200, f"{objects1 - objects0} more live Python objects"
    assert rss1 - rss0 < 2_000_000, f"RSS grew by {rss1 - rss0} bytes"
    # pymunk objects are made once per env, not per reset
    assert len(env.world.space.shapes) == 4 + env.config.n_balls
    assert len(env.world.space.bodies) == env.config.n_balls
