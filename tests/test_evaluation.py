"""gnn_agent.evaluation: progress in steps, recorded videos, intervals in the report."""

import numpy as np

from billiards_env import ego_action_space, get_config
from gnn_agent.evaluation import run_episodes, write_report
from gnn_agent.policies import RandomPolicy


def _random(preset="avoid-continuous"):
    return RandomPolicy(ego_action_space(get_config(preset)), seed=0)


def test_progress_counts_env_steps_as_the_lockstep_batch_advances():
    calls = []
    run_episodes(_random(), "avoid-continuous", 5, batch=2, steps=7, progress=calls.append)
    # batches of 2, 2 and 1 episodes: one call per lockstep step with the batch's size, not one per batch
    assert calls == [2] * 7 + [2] * 7 + [1] * 7 and sum(calls) == 5 * 7


def test_recorded_video_marks_the_contact_steps_of_episode_0():
    res = run_episodes(_random(), "avoid-continuous", 2, batch=2, steps=40, record=True, method="random")
    frames = np.stack(res.frames).astype(int)
    assert len(frames) == 41  # the reset state and 40 steps
    corner = frames[:, -14:, -60:]
    marked = ((corner[..., 0] > 180) & (corner[..., 1] < 140)).any(axis=(1, 2))
    assert not marked[0] and marked.sum() == round(res.rates[0] * 40) > 0


def test_report_gives_intervals_and_resolves_claims(tmp_path):
    res = [run_episodes(_random(), "avoid-continuous", 4, batch=4, steps=100, method="random")]
    quiet = run_episodes(_random(), "avoid-continuous", 4, batch=4, steps=100, method="random")
    quiet.method, quiet.rates = "no-contacts", np.zeros(4)  # a method with rate 0
    write_report(res + [quiet], tmp_path, "t")
    table = (tmp_path / "table.md").read_text()
    assert "| no-contacts |  | 4 | 0.0000 | [0.0000, 0.0092] |" in table  # 0 of 400 steps: the exact bound
    assert "- no-contacts: ratio not resolved (a rate is 0" in table
    assert (tmp_path / "collision_rates.png").stat().st_size > 0
