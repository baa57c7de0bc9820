"""gnn_agent.driving: highway-env scenes as vehicle graphs, the vehicle GNN, MPC in traffic.

The tests that need highway-env skip with the reason where the driving extra is absent;
the dev group installs it, so they run in CI (small budgets: about half a minute)."""

import functools
import importlib.util
import sys

import numpy as np
import pytest
import torch

from gnn_agent.driving import data, mpc, train
from gnn_agent.driving.adapter import align_previous, graph, kinematics_config, make_env, road_rows, scene
from gnn_agent.driving.model import (
    FAR_LOGIT,
    HISTORY_FEATURES,
    DrivingModelConfig,
    DrivingWorldModel,
    VehicleGNN,
    constant_velocity,
    frame_to_rows,
    load_model,
    rows_to_frame,
    save_model,
    with_previous,
)
from gnn_agent.extras import MissingExtraError
from gnn_agent.planning import ActionSpec

needs_highway = pytest.mark.skipif(
    importlib.util.find_spec("highway_env") is None,
    reason='highway-env (the driving extra) is not installed: pip install "gnn-agent[driving]"')


def test_make_env_without_the_extra_says_how_to_install(monkeypatch):
    for name in [m for m in sys.modules if m == "highway_env" or m.startswith("highway_env.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "highway_env", None)
    with pytest.raises(MissingExtraError, match=r'pip install "gnn-agent\[driving\]"'):
        make_env("highway")


def test_the_agent_package_imports_no_driving_code():
    import subprocess

    code = "import gnn_agent, gnn_agent.cli, sys; print([m for m in sys.modules if 'highway' in m or '.driving' in m])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
    # the parser of `compare --scene` reads the driving options; highway-env and SB3 load only when one runs
    code = ("import sys; from gnn_agent.cli import build_parser; build_parser(); "
            "print([m for m in sys.modules if 'highway' in m or 'stable_baselines3' in m])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_frames_round_trip_and_keep_absent_rows_zero():
    rng = np.random.default_rng(0)
    rows = rng.normal(size=(4, 6, 7)) * 10
    rows[..., 0] = 1.0
    rows[:, 4:] = 0.0  # two absent vehicles
    frame, mask, origin = rows_to_frame(torch.as_tensor(rows))
    assert mask[:, :4].all() and not mask[:, 4:].any()
    assert torch.equal(frame[:, 0, :2], torch.zeros(4, 2))  # the ego at the origin
    np.testing.assert_allclose(frame[:, 1:4, 2:4], rows[:, 1:4, 3:5] + rows[:, :1, 3:5])  # absolute velocities
    np.testing.assert_allclose(frame_to_rows(frame, mask, origin).numpy(), rows, atol=1e-12)
    moved = frame.clone()
    moved[..., :2] += torch.tensor([3.0, -1.0])  # every vehicle moved alike: the same relative rows
    back = frame_to_rows(moved, mask, origin).numpy()
    np.testing.assert_allclose(back[:, 1:], rows[:, 1:], atol=1e-12)
    np.testing.assert_allclose(back[:, 0, 1:3], rows[:, 0, 1:3] + [3.0, -1.0])


@needs_highway
@pytest.mark.parametrize("intent", [False, True])
@pytest.mark.parametrize("name", ["highway", "intersection"])
def test_graph_rows_are_highway_envs_kinematics_rows(name, intent):
    s = scene(name)
    env = make_env(name, intent=intent)
    obs, _ = env.reset(seed=3)
    assert obs.shape == (s.nodes, 9 if intent else 7)
    rng = np.random.default_rng(0)
    for _ in range(4):
        rows, vehicles = road_rows(env, s.nodes, intent=intent)
        if name == "highway":
            np.testing.assert_allclose(obs, rows, atol=1e-4)  # float32 observation
        # intersection-v0 spawns vehicles after its step's observation: compare with the road's now
        obs = env.unwrapped.observation_type.observe()
        np.testing.assert_allclose(obs, rows, atol=1e-4)
        assert vehicles[0] is env.unwrapped.vehicle
        g = graph(obs)
        present = len(vehicles)
        assert g.mask[:present].all() and not g.mask[present:].any()
        for i, v in enumerate(vehicles):  # positions relative to the ego, absolute velocities
            np.testing.assert_allclose(g.nodes[i, :2], v.position - vehicles[0].position, atol=1e-3)
            np.testing.assert_allclose(g.nodes[i, 2:4], v.velocity, atol=1e-3)
        np.testing.assert_allclose(g.origin, vehicles[0].position, atol=1e-3)
        if intent:  # unit directions to the routes' ends: at the intersection every vehicle has a route,
            # on the highway none has (the columns are zeros there)
            norms = np.linalg.norm(rows[:present, 7:9], axis=-1)
            np.testing.assert_allclose(norms, 1.0 if name == "intersection" else 0.0, atol=1e-6)
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(s.actions)))
        if terminated or truncated:
            break
    env.close()


@needs_highway
def test_presence_mask_when_fewer_vehicles_than_nodes():
    env = make_env("highway", vehicles_count=3)
    obs, _ = env.reset(seed=0)
    assert kinematics_config(10)["see_behind"]
    assert obs.shape == (10, 7) and obs[:4, 0].all() and not obs[4:].any()
    g = graph(obs)
    assert g.mask.tolist() == [True] * 4 + [False] * 6 and not g.nodes[4:].any()
    env.close()


def _recording(name: str, transitions: int):
    """A small seeded recording of ``name`` (skips where the driving extra is not installed)."""
    if importlib.util.find_spec("highway_env") is None:
        pytest.skip('highway-env (the driving extra) is not installed: pip install "gnn-agent[driving]"')
    return data.record(name, transitions, seed=0)


@pytest.fixture(scope="module")
def tiny():
    return _recording("highway", 240)


@needs_highway
def test_windows_follow_the_same_vehicles(tiny, tmp_path):
    w = tiny
    assert w.rows.shape[1:] == (data.HORIZON + 1, 10, 7) and len(w) == 240
    # step t's first look ahead is step t + 1's start, for the ego (the same vehicle in both)
    same_episode = w.valid[:-1, 1]
    np.testing.assert_allclose(w.rows[:-1][same_episode, 1, 0], w.rows[1:][same_episode, 0, 0], atol=1e-4)
    # random actions crash on highway-fast-v0; nothing is valid after a crash
    assert w.crash[:, 0].sum() >= 5
    crashed = w.crash[:, 0] > 0.5
    assert not w.valid[crashed, 1:].any()
    data.save(w, tmp_path / "w.npz")
    back = data.load(tmp_path / "w.npz")
    assert np.array_equal(back.rows, w.rows) and back.meta == w.meta


@needs_highway
def test_a_pair_recording_has_each_cars_windows_around_itself():
    # intersection-multi-agent-v0: every step gives a window for each controlled car, whose ego row is that
    # car (the south car drives north, -y; the west car east, +x), the other car among its vehicles
    from gnn_agent.driving import multi

    w = data.record("intersection", 300, seed=0, pair=True)
    assert w.meta["pair"] and w.meta["env_id"] == "intersection-multi-agent-v0" and len(w) == 300
    first = w.rows[w.step == 0, 0, 0]  # each car's ego row at the start of each episode
    assert len(first) == 2 * w.meta["episodes"]
    south, west = first[0::2], first[1::2]
    assert (south[:, 4] < -5).all() and (south[:, 2] > 20).all()  # on the south approach, driving north
    assert (west[:, 3] > 5).all() and (west[:, 1] < -20).all()  # on the west approach, driving east
    # within a car's windows, step t's first look ahead is step t + 1's start (the same car)
    same = (w.step[1:] == w.step[:-1] + 1) & w.valid[:-1, 1]
    np.testing.assert_allclose(w.rows[:-1][same, 1, 0], w.rows[1:][same, 0, 0], atol=1e-4)
    # the other controlled car is in each car's rows at its own position
    car0 = np.where(w.step == 0)[0][:2]
    for i, j in ((car0[0], car0[1]), (car0[1], car0[0])):
        rows = w.rows[i, 0]
        assert np.abs(rows[1:, 1:3] - w.rows[j, 0, 0, 1:3]).sum(-1).min() < 1e-3
    # each car's crash flags are its own: replay an episode where one car crashed and the other did not
    starts = [*np.where(w.step == 0)[0], len(w)]
    episodes = [(starts[k], starts[k + 1], starts[k + 2]) for k in range(0, len(starts) - 2, 2)]
    flags = [(w.crash[a:b, 0].any(), w.crash[b:c, 0].any()) for a, b, c in episodes]
    one = [e for e, f in enumerate(flags) if f[0] != f[1]]
    assert one, flags
    a, b, c = episodes[one[0]]
    env = multi.make_env()
    env.reset(seed=one[0])
    for t in range(b - a):
        env.step((int(w.actions[a + t, 0]), int(w.actions[b + t, 0])))
    assert [bool(car.crashed) for car in env.unwrapped.controlled_vehicles] == list(flags[one[0]])
    env.close()
    single = data.record("intersection", 20, seed=0)
    assert "pair" not in single.meta and single.meta["env_id"] == "intersection-v0"
    both = data.concatenate([single, w])
    assert len(both) == len(single) + len(w) and both.meta["transitions"] == single.meta["transitions"] + len(w)
    assert np.array_equal(both.rows[len(single):], w.rows) and np.array_equal(both.prev[:len(single)], single.prev)
    assert np.array_equal(both.step, np.concatenate([single.step, w.step])) and both.meta["parts"][1]["pair"]
    with pytest.raises(ValueError, match="one scene"):
        data.concatenate([single, data.record("highway", 10)])
    with pytest.raises(ValueError, match="a pair recording is of intersection-multi-agent-v0"):
        data.record("highway", 10, pair=True)


@needs_highway
def test_the_gnn_trains_and_beats_constant_velocity(tiny, tmp_path):
    torch.set_num_threads(1)
    net = train.train(tiny, train.TrainConfig(steps=500, batch=32, hidden=32, unroll=1), log=None)
    m = train.evaluate(net, tiny)  # a fit of 240 windows, measured on them
    assert m["ego_1step_ratio"] < 0.95 and m["ego_5step_ratio"] < 0.95, m
    assert m["collision_auc"] > 0.9, m
    torch.manual_seed(0)  # the untrained net's weights, whatever ran before
    blank = VehicleGNN(net.config)
    untrained = train.evaluate(blank, tiny)
    assert untrained["collision_auc"] < 0.8 and untrained["ego_1step_ratio"] > 1, untrained
    # the intervals over the recording's episodes hold their AUC; the planner's reading with the overlap term
    # sees the predicted boxes, which an untrained head does not
    for r in (m, untrained):
        for key in ("collision_auc", "collision_auc_overlap"):
            assert r[f"{key}_low"] <= r[key] <= r[f"{key}_high"], r
        assert r["collision_episodes"] == tiny.meta["episodes"] and r["collision_positives"] > 5
    assert untrained["collision_auc_overlap"] > untrained["collision_auc"] + 0.1, untrained  # 0.14 to 0.24, 6 seeds
    assert untrained["collision_auc_high"] - untrained["collision_auc_low"] > 0.1  # 23 episodes: a wide interval
    one = train.evaluate(net, tiny.subset(np.arange(np.flatnonzero(tiny.step == 0)[1])))  # the first episode alone
    assert one["collision_episodes"] == 1 and "collision_auc_low" not in one  # no interval from one episode
    # the AUC with the overlap term is the planner's: its rollout's first step, joined as its cost joins them
    from gnn_agent.training.metrics import auc

    first = tiny.valid[:, 0]
    states = with_previous(data.kinematics_rows(tiny.rows[first, 0]), data.kinematics_rows(tiny.prev[first]))
    for model, r in ((net, m), (blank, untrained)):  # the untrained net's is far from 1, so the check has teeth
        rows, p = DrivingWorldModel(model).rollout(states, np.eye(5)[tiny.actions[first, :1]])
        planner = auc(mpc.with_overlap(p[:, 0], rows[:, 0, :, :7], net.config.dt), tiny.crash[first, 0])
        assert r["collision_auc_overlap"] == pytest.approx(planner, abs=1e-6)
    save_model(net, tmp_path / "m.safetensors")
    model = load_model(tmp_path / "m.safetensors")
    states = data.kinematics_rows(tiny.rows[:3, 0])
    actions = np.eye(5)[tiny.actions[:3]]
    a, pa = DrivingWorldModel(net).rollout(states, actions)
    b, pb = model.rollout(states, actions)
    assert a.shape == (3, 5, 10, 7) and pa.shape == (3, 5)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(pa, pb)


class KinematicModel:
    """A hand-made world model for the planner test: constant velocity, a lane change moves the
    ego 4 m sideways, FASTER / SLOWER change its speed by 5 m/s; a crash when the ego's 5 x 2 m
    box meets another vehicle's during the step. ``continuous``: actions [acceleration, steering],
    the speed changes by 5 a_0 m/s and the ego moves 3 a_1 m sideways (less than highway-env's
    ContinuousAction moves it: a plan that clears a car here clears it there)."""

    def __init__(self, continuous: bool = False) -> None:
        self.continuous = continuous
        self.action_spec = ActionSpec(discrete=not continuous, dim=2 if continuous else 5)

    def effect(self, a):
        """(B, A) actions of a step -> the ego's speed change and sideways move (B,)."""
        if self.continuous:
            return 5.0 * a[:, 0], 3.0 * a[:, 1]
        a = a.argmax(-1)
        return np.where(a == 3, 5.0, np.where(a == 4, -5.0, 0.0)), np.where(a == 0, -4.0, np.where(a == 2, 4.0, 0.0))

    def rollout(self, states, actions):
        frame, mask, origin = rows_to_frame(torch.as_tensor(states))
        frame, mask, origin = frame.numpy().copy(), mask.numpy(), origin.numpy().copy()
        out, probs = [], []
        for t in range(actions.shape[1]):
            dv, dy = self.effect(actions[:, t])
            frame[:, 0, 2] += dv
            start = frame[..., :2].copy()
            frame[..., :2] += frame[..., 2:4]
            frame[:, 0, 1] += dy
            hit = np.zeros(len(frame), bool)
            for u in np.linspace(0.1, 1.0, 10):  # swept: a fast car does not jump over a stopped one
                pos = start + u * (frame[..., :2] - start)
                rel = pos[:, 1:] - pos[:, :1]
                hit |= ((np.abs(rel[..., 0]) < 5) & (np.abs(rel[..., 1]) < 2) & mask[:, 1:]).any(-1)
            probs.append(hit.astype(float))
            out.append(frame_to_rows(torch.as_tensor(frame), torch.as_tensor(mask), torch.as_tensor(origin)).numpy())
            origin = origin + frame[:, 0, :2]
            frame[..., :2] -= frame[:, :1, :2]
        return np.stack(out, 1), np.stack(probs, 1)


def _stopped_car_ahead(name="highway"):
    """highway-fast-v0 with a stopped car 20 m ahead of the ego in its lane (the middle one)."""
    env = make_env(name, vehicles_count=1)
    env.reset(seed=0)
    u = env.unwrapped
    ego = u.vehicle
    road_lane = u.road.network.get_lane(("0", "1", 1))
    ego.position = road_lane.position(100.0, 0.0)
    ego.lane_index, ego.lane = ("0", "1", 1), road_lane
    ego.target_lane_index, ego.heading = ("0", "1", 1), 0.0
    other = [v for v in u.road.vehicles if v is not ego][0]
    other.position, other.heading = road_lane.position(120.0, 0.0), 0.0
    other.speed, other.target_speed = 0.0, 0.0
    other.lane_index, other.lane = ("0", "1", 1), road_lane
    return env, u.observation_type.observe()


def _crashes_after(action, name="highway"):
    """Whether the ego of :func:`_stopped_car_ahead` crashes taking ``action`` then IDLE (continuous: zeros)."""
    env, _ = _stopped_car_ahead(name)
    crashed = False
    for step in range(2):
        _, _, terminated, _, info = env.step(action if step == 0 else scene(name).idle_action())
        crashed = crashed or info["crashed"]
        if terminated:
            break
    env.close()
    return crashed


@needs_highway
def test_the_planner_avoids_an_imminent_crash():
    """A stopped car 20 m ahead in the ego's lane (the middle one): IDLE hits it in the true
    simulator, the MPC's action does not."""
    assert _crashes_after(1)  # the scene is a crash for IDLE
    env, obs = _stopped_car_ahead()
    env.close()
    driver = mpc.MPCDriver(KinematicModel(), "highway", seed=0)
    action = driver(obs)
    assert action in (0, 2), action
    assert not _crashes_after(action)


@needs_highway
def test_the_oracle_plans_on_copies_of_the_simulator_and_avoids_the_crash():
    from gnn_agent.driving.oracle import OracleDriver

    env, obs = _stopped_car_ahead()
    oracle = OracleDriver("highway", depth=2)
    oracle.bind(env)
    before = (env.unwrapped.time, env.unwrapped.vehicle.position.copy())
    action = oracle(obs)
    after = (env.unwrapped.time, env.unwrapped.vehicle.position)
    env.close()
    assert before[0] == after[0] and np.array_equal(before[1], after[1])  # the episode's own env did not move
    assert not _crashes_after(action), action
    with pytest.raises(RuntimeError, match="bind"):
        OracleDriver("highway")(obs)


def test_the_cost_prefers_speed_and_fears_crashes():
    cost = mpc.driving_cost("highway")
    states = np.zeros((3, 2, 4, 7))
    states[..., 0, 0] = 1
    states[0, :, 0, 3] = 30.0
    states[1, :, 0, 3] = 20.0
    states[2, :, 0, 3] = 30.0
    p = np.zeros((3, 2))
    p[2, 0] = 0.5
    total = cost(states, p).sum(1)
    assert total[0] < total[1] < total[2]


def test_intervals():
    lo, hi = mpc.wilson(0, 50)
    assert lo == pytest.approx(0.0, abs=1e-12) and 0.05 < hi < 0.09
    assert f"{mpc.wilson(0, 30)[0]:.2f}" == "0.00" and mpc.wilson(30, 30)[1] <= 1.0  # not -0.00 in a report
    m, ci = mpc.mean_ci([1.0, 2.0, 3.0])
    assert m == 2.0 and ci == pytest.approx(1.96 / np.sqrt(3))


def test_model_config_and_shapes_without_highway_env():
    cfg = DrivingModelConfig(scene="highway", actions=5, absolute_axes=[1], absolute_scale=4.0, hidden=16)
    model = DrivingWorldModel(VehicleGNN(cfg))
    states = np.zeros((2, 4, 7))
    states[:, :2, 0] = 1
    s, p = model.rollout(states, np.eye(5)[[[1, 1, 3], [0, 2, 4]]])
    assert s.shape == (2, 3, 4, 7) and p.shape == (2, 3) and ((p >= 0) & (p <= 1)).all()
    assert not s[:, :, 2:].any()  # absent vehicles stay absent
    with pytest.raises(ValueError, match="actions"):
        model.rollout(states, np.zeros((2, 3, 4)))



def test_the_step_sums_the_messages_it_would_send_edge_by_edge_and_trains_the_same():
    # the step applies the edge MLP's last layer once per receiver (to the sum of the edges' hidden
    # activations, plus the bias once per edge): against the messages computed on every edge and summed,
    # with absent vehicles and a leader and history, the same next frames, collision log-odds and gradients
    torch.manual_seed(0)
    cfg = DrivingModelConfig(scene="intersection", actions=3, absolute_axes=[0, 1], absolute_scale=50.0,
                             hidden=16, leader=True)
    net = VehicleGNN(cfg)
    for p in net.parameters():  # biases away from zero, so that a bias counted per receiver or per node fails
        torch.nn.init.normal_(p, std=0.2)
    b, n = 5, 7
    frame = torch.randn(b, n, 6) * 5
    frame[..., 4:6] /= frame[..., 4:6].norm(dim=-1, keepdim=True)
    mask = torch.rand(b, n) > 0.3
    mask[:, 0] = True
    mask[0] = True
    mask[1, 1:] = False  # the ego alone: no edges at all
    frame = frame * mask[..., None]
    origin, action = torch.randn(b, 2), torch.eye(3)[torch.tensor([0, 1, 2, 1, 0])]
    prev = (frame + torch.randn(b, n, 6) * 0.1) * mask[..., None]

    def reference(net):  # the messages of every edge, masked and summed: the layout before the shortcut
        x = net.node_features(frame, mask, origin, action, prev, mask)
        e = net.edge_features(frame)
        edge_mask = mask[:, :, None] & mask[:, None, :] & ~torch.eye(n, dtype=torch.bool)
        pre = net.w_recv(x)[:, :, None] + net.w_send(x)[:, None, :] + net.w_edge(e)
        msg = net.edge_mlp(torch.relu(pre)) * edge_mask[..., None]
        out = net.node_mlp(torch.cat([x, msg.sum(2)], dim=-1)) * net.node_std(n)
        nxt = constant_velocity(frame, cfg.dt) + out
        head = nxt[..., 4:6] / torch.sqrt((nxt[..., 4:6] ** 2).sum(-1, keepdim=True) + 1e-9)
        nxt = torch.cat([nxt[..., :4], head], dim=-1) * mask[..., None]
        logits = net.contact_mlp(msg[:, 0, 1:]).squeeze(-1)
        logits = torch.where(edge_mask[:, 0, 1:], logits, torch.full_like(logits, FAR_LOGIT))
        return nxt, torch.nn.functional.logsigmoid(-logits).sum(-1)

    got, want = net.step(frame, mask, origin, action, prev, mask), reference(net)
    for g, w in zip(got, want):
        assert torch.allclose(g, w, rtol=1e-5, atol=1e-4), (g - w).abs().max()
    assert abs(float(got[1][1].detach())) < 1e-9  # no other vehicle: no collision
    grads = []
    for fn in (lambda: net.step(frame, mask, origin, action, prev, mask), lambda: reference(net)):
        net.zero_grad()
        nxt, log_no = fn()
        (nxt.square().sum() + log_no.sum()).backward()
        grads.append(torch.cat([p.grad.flatten() for p in net.parameters()]))
    assert torch.allclose(grads[0], grads[1], rtol=1e-4, atol=1e-4) and grads[0].abs().sum() > 0

@needs_highway
def test_frames_are_drawn_under_the_dummy_video_driver(monkeypatch):
    from gnn_agent.driving.adapter import render

    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")  # highway-env's viewer turns itself off under it
    env = make_env("highway", render_mode="rgb_array")
    env.reset(seed=0)
    frame = render(env)
    assert frame.shape == (150, 600, 3) and frame.mean() > 20  # the grey road, not a black frame
    env.close()


# ------------------------------------------------------------ SB3 baselines and the CLI
@pytest.mark.skipif(importlib.util.find_spec("stable_baselines3") is None,
                    reason='stable-baselines3 (the ppo extra) is not installed: pip install "gnn-agent[ppo]"')
def test_the_baselines_train_within_their_step_budget(monkeypatch):
    """SB3's PPO finishes the update it has started: asked for 2,000 steps in updates of 666 it takes
    2,664; trained_steps gives it the whole updates that fit."""
    import gymnasium as gym

    from gnn_agent.driving import baselines

    torch.set_num_threads(1)
    assert baselines.ppo_n_steps(6000) == 750 and baselines.trained_steps("ppo", 6000) == 6000
    assert baselines.trained_steps("ppo", 20_000) == 26 * 769
    monkeypatch.setattr(baselines, "make_env", lambda name: gym.make("CartPole-v1"))  # fast steps
    n = baselines.ppo_n_steps(2000)
    assert 2000 % n and n == 666
    ppo = baselines.train("ppo", "highway", 2000)
    assert 2000 - n < ppo.num_timesteps <= 2000
    assert baselines.train("dqn", "highway", 300).num_timesteps == 300


def test_baseline_method_names():
    from gnn_agent.driving import baselines

    assert baselines.parse("dqn", 6000) == ("dqn", 6000) and baselines.parse("ppo-20000", 1) == ("ppo", 20000)
    assert baselines.parse("gnn-mpc", 1) is None
    with pytest.raises(ValueError, match="dqn-STEPS"):
        baselines.parse("dqn-x", 1)
    from gnn_agent.driving import report

    assert report.method_names("random,oracle") == "random,oracle" and "oracle" not in report.METHODS  # named only


@needs_highway
@pytest.mark.parametrize("name", ["highway", "intersection"])
def test_the_baselines_view_has_the_same_traffic_as_the_models_view(name):
    """The baselines read the env's normalized observation; a seed gives the same episode in both views."""
    from gnn_agent.driving import baselines

    s = scene(name)
    out = []
    for env in (make_env(name), baselines.make_env(name)):
        env.reset(seed=10_000)
        rewards = [env.step(s.idle)[1] for _ in range(6)]
        out.append((rewards, env.unwrapped.vehicle.position.copy()))
        env.close()
    assert out[0][0] == out[1][0]
    np.testing.assert_array_equal(out[0][1], out[1][1])


@needs_highway
def test_compare_scene_highway_writes_the_driving_report_and_a_rerun_does_not_retrain(tmp_path, monkeypatch,
                                                                                    capsys):
    import json
    import tempfile

    from gnn_agent import cli
    from gnn_agent.driving import baselines

    torch.set_num_threads(1)
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))  # where SB3's default logger litters
    (tmp_path / "tmp").mkdir()
    out = tmp_path / "highway"
    argv = ["compare", "--scene", "highway", "--out", str(out), "--transitions", "60", "--test-transitions", "30",
            "--train-steps", "5", "--episodes", "2", "--population", "8", "--iterations", "1",
            "--methods", "random,idle,dqn,ppo-40,gnn-mpc"]
    assert cli.main(argv) == 0
    assert f"report: {out / 'report.md'}" in capsys.readouterr().out
    report = (out / "report.md").read_text()
    for method in ("random", "idle", "dqn-60", "ppo-40", "gnn-mpc"):
        assert f"| {method} |" in report, method
    rows = json.loads((out / "rows.json").read_text())["rows"]
    assert [r["episodes"] for r in rows] == [2] * 5
    assert (out / "gnn-mpc.gif").exists() and (out / "returns.png").exists()
    assert not list((tmp_path / "tmp").glob("SB3-*"))  # no empty SB3-<date> log folders

    def no_training(*args, **kwargs):
        raise AssertionError("a rerun with the same settings retrained")

    monkeypatch.setattr(baselines, "train", no_training)
    monkeypatch.setattr(train, "train", no_training)
    assert cli.main(argv) == 0
    assert json.loads((out / "rows.json").read_text())["rows"] == rows


@needs_highway
def test_compare_trains_the_width_and_unroll_it_is_given_and_reports_a_cut_by_the_time_cap(tmp_path, monkeypatch):
    import json

    from gnn_agent import cli
    from gnn_agent.driving import report

    torch.set_num_threads(1)
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    seen = []
    real = train.train
    monkeypatch.setattr(train, "train", lambda w, cfg, log=None: seen.append(cfg) or real(w, cfg, log=log))
    argv = ["compare", "--scene", "highway", "--out", str(tmp_path), "--transitions", "40", "--test-transitions", "20",
            "--train-steps", "5", "--episodes", "1", "--methods", "idle", "--hidden", "16", "--unroll", "3"]
    cut = "1 (cut from 5 by --train-seconds 1e-09) GNN training steps (hidden 16, loss unrolled over 3)"
    assert cli.main([*argv, "--train-seconds", "1e-9"]) == 0  # the cap stops the run after its first step
    assert (seen[-1].hidden, seen[-1].unroll, seen[-1].max_seconds) == (16, 3, 1e-9)
    net = load_model(tmp_path / "model.safetensors").net
    assert (net.config.hidden, net.steps_trained) == (16, 1)  # the file keeps the steps run
    first = json.loads((tmp_path / "rows.json").read_text())
    assert first["steps_trained"] == 1 and cut in (tmp_path / "report.md").read_text()
    assert cli.main([*argv, "--train-seconds", "1e-9"]) == 0  # a rerun reuses the cut model and still says so
    again = json.loads((tmp_path / "rows.json").read_text())
    assert len(seen) == 1 and again["steps_trained"] == 1 and cut in (tmp_path / "report.md").read_text()
    assert again["timings_s"] == first["timings_s"] and "train" in first["timings_s"]  # the stages' times kept
    assert cli.main(argv) == 0  # another cap is another model: retrained, and this time not cut
    assert len(seen) == 2 and seen[-1].max_seconds == train.TrainConfig.max_seconds
    assert json.loads((tmp_path / "rows.json").read_text())["steps_trained"] == 5
    assert "5 GNN training steps (hidden 16, loss unrolled over 3)" in (tmp_path / "report.md").read_text()
    with pytest.raises(ValueError, match="--unroll 6: the recorded windows have 5 steps"):
        report.run(report.Settings(unroll=6), tmp_path)
    s = report.Settings()  # one source of truth: the trainer's defaults
    assert (s.hidden, s.unroll, s.train_seconds) == (train.TrainConfig.hidden, train.TrainConfig.unroll,
                                                     train.TrainConfig.max_seconds)


def test_compare_without_scene_is_the_billiards_comparison(monkeypatch, tmp_path, capsys):
    from gnn_agent import cli, compare

    calls = []
    monkeypatch.setattr(compare, "run_compare", lambda out, **kw: calls.append((out, kw)) or tmp_path / "r.md")
    assert cli.main(["compare"]) == 0
    assert calls == [("reports/compare", {"quick": True, "seed": 0, "presets": compare.PRESETS, "plan": None})]
    assert cli.main(["compare", "--pixels"]) == 0
    assert calls[-1][1]["plan"] is compare.PIXELS
    n = len(calls)
    assert cli.main(["compare", "--hidden", "128", "--episodes", "50", "--data", "d"]) == 2  # 50: the default
    assert "--hidden, --data: options of the driving comparison (--scene highway|" in capsys.readouterr().err
    assert len(calls) == n  # nothing ran
    assert cli.main(["compare", "--scene", "highway", "--full"]) == 2
    assert "--full, --pixels and --presets are options of the billiards comparison" in capsys.readouterr().err
    assert cli.main(["compare", "--scene", "highway", "--pair-episodes", "3", "--out", str(tmp_path / "h")]) == 2
    assert "--pair-episodes is for --scene intersection" in capsys.readouterr().err
    assert not (tmp_path / "h").exists()


# ------------------------------------------------------------ two controlled vehicles
@needs_highway
@pytest.mark.parametrize("intent", [False, True])
def test_each_controlled_vehicle_sees_its_own_rows(intent):
    from gnn_agent.driving import multi

    env = multi.make_env(intent=intent)
    obs, _ = env.reset(seed=10_000)
    cars = env.unwrapped.controlled_vehicles
    assert len(obs) == len(cars) == 2 and cars[0] is not cars[1]
    for o, car in zip(obs, cars):
        rows, vehicles = road_rows(env, 10, car, intent=intent)
        np.testing.assert_allclose(o, rows, atol=1e-4)
        assert vehicles[0] is car
    obs, *_ = env.step((1, 1))  # a tuple: one meta-action per car
    assert len(obs) == 2 and obs[0].shape == (10, 9 if intent else 7)
    env.close()


def test_a_pinned_vehicle_follows_its_given_rows_and_the_others_and_the_collision_head_see_it():
    torch.set_num_threads(1)
    torch.manual_seed(0)
    model = DrivingWorldModel(VehicleGNN(DrivingModelConfig(scene="highway", actions=5, absolute_axes=[1],
                                                            absolute_scale=4.0, hidden=16)))
    w = _accelerating_windows(2)
    rows = with_previous(data.kinematics_rows(w.rows[:, 0]), data.kinematics_rows(w.prev))
    actions = np.eye(5)[[[1, 3, 0], [1, 1, 1]]]
    given = np.zeros((2, 3, 7))  # node 2 of sequence 0 drives straight at 5 m/s from 12 m ahead of the ego
    start = w.rows[0, 0, 0, 1:3]
    given[0, :, 0], given[0, :, 5] = 1.0, 1.0
    given[0, :, 1] = start[0] + 12.0 + 5.0 * np.arange(1, 4)
    given[0, :, 2], given[0, :, 3] = start[1], 5.0
    free, p_free = model.rollout(rows, actions)
    s, p = model.rollout(rows, actions, pinned=(np.array([2, -1]), given))
    road = s[0, :, 2, 1:5] + s[0, :, 0, 1:5]  # back into road coordinates: others are relative to the ego
    np.testing.assert_allclose(road, given[0, :, 1:5], atol=1e-4)
    np.testing.assert_allclose(s[0, :, 2, 5:7], given[0, :, 5:7], atol=1e-6)
    np.testing.assert_array_equal(s[0, 1:, 2, 7:], s[0, :-1, 2, :7])  # the next step's history is the pinned row
    np.testing.assert_allclose(s[1], free[1], atol=1e-6)  # sequence 1 pins nothing
    assert np.abs(s[0, 1:, 1, :7] - free[0, 1:, 1, :7]).max() > 1e-4  # the other vehicles react to it
    assert np.abs(p[0, 1:] - p_free[0, 1:]).max() > 1e-7 and np.allclose(p[1], p_free[1])
    with pytest.raises(ValueError, match="ego"):
        model.rollout(rows, actions, pinned=(np.array([0, -1]), given))
    with pytest.raises(ValueError, match="pinned"):
        model.rollout(rows, actions, pinned=(np.array([2, -1]), given[:, :2]))


def test_the_rollout_skips_absent_rows_and_repeated_sequences_and_that_changes_nothing():
    torch.set_num_threads(1)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    for intent, leader in ((False, True), (True, False)):
        net = VehicleGNN(DrivingModelConfig(scene="intersection", actions=3, absolute_axes=[0, 1],
                                            absolute_scale=50.0, hidden=16, leader=leader, intent=intent))
        full, dropping = DrivingWorldModel(net, shortcuts=False), DrivingWorldModel(net)
        width = full.config.row
        now, before = rng.normal(0, 5, (3, 10, width)), rng.normal(0, 5, (3, 10, width))
        for r in (now, before):
            r[..., 0] = 1.0
            r[:, [2, 3, 7, 9], 0] = 0.0  # absent from every sequence (their other columns are not zero)
            r[1, 5, 0] = 0.0  # absent from one sequence only: kept
            r[..., 5:7] /= np.linalg.norm(r[..., 5:7], axis=-1, keepdims=True)
        # sequences 3 and 4 repeat 0 and 2 (pin included); 5 is 2 without its pin, 6 is 0 with other actions
        order = [0, 1, 2, 0, 2, 2, 0]
        states = with_previous(now, before)[order]
        actions = np.eye(3)[rng.integers(3, size=(3, 4))][order]
        actions[6, 1] = actions[6, 1, [1, 2, 0]]
        given = np.zeros((7, 4, 7))  # node 6 of sequences 2 and 4 pinned: it sits after dropped rows
        given[[2, 4], :, 0], given[[2, 4], :, 3], given[[2, 4], :, 5] = 1.0, 3.0, 1.0
        given[[2, 4], :, 1] = np.arange(4.0)
        pinned = (np.array([-1, -1, 6, -1, 6, -1, -1]), given)
        seen = []
        step = net.step

        def counting(frame, *args, seen=seen, step=step):
            seen.append(tuple(frame.shape[:2]))
            return step(frame, *args)

        net.step = counting
        s_full, p_full = full.rollout(states, actions, pinned=pinned)
        s, p = dropping.rollout(states, actions, pinned=pinned)
        assert seen == [(7, 10)] * 4 + [(5, 6)] * 4  # 5 distinct sequences; the ego and rows 1, 4, 5, 6, 8
        assert s.shape == s_full.shape == (7, 4, 10, 2 * width)
        np.testing.assert_allclose(s, s_full, atol=1e-5)
        np.testing.assert_allclose(p, p_full, atol=1e-7)
        assert not s[:, :, [2, 3, 7, 9], :width].any()  # predicted rows of absent vehicles are zero
        np.testing.assert_allclose(s[2, :, 6, 1] + s[2, :, 0, 1], given[2, :, 1], atol=1e-4)  # the pin's new node
        assert np.abs(s[5] - s[2]).max() > 1e-3 and np.abs(s[6] - s[0]).max() > 1e-3  # not taken for repeats
        s_one, _ = dropping.rollout(states[:1], actions[:1])
        np.testing.assert_allclose(s_one[0], s_full[0], atol=1e-5)


_FAULTS = """
import resource, sys
import numpy as np, torch
from gnn_agent.driving.model import DrivingModelConfig, DrivingWorldModel, VehicleGNN
from gnn_agent.driving.mpc import reserve_heap
torch.set_num_threads(1)
padded = reserve_heap() if sys.argv[1] == "pad" else False
torch.manual_seed(0)
model = DrivingWorldModel(VehicleGNN(DrivingModelConfig(scene="intersection", actions=3, absolute_axes=[0, 1],
                                                        absolute_scale=50.0, hidden=128)))
rng = np.random.default_rng(0)
states = rng.normal(0, 5, (66, 10, 7))
states[..., 0], states[..., 5], states[..., 6] = 1.0, 1.0, 0.0
actions = np.eye(3)[rng.integers(3, size=(66, 8))]
model.rollout(states, actions)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(3):
    model.rollout(states, actions)
print(padded, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def test_the_heap_pad_stops_the_page_faults_of_the_rollouts():
    """Without it glibc returns the edge tensors' memory after every step and faults it in again
    (mpc.reserve_heap); a page-fault count, not a time."""
    import subprocess

    from gnn_agent.driving.mpc import reserve_heap

    counts = {}
    for mode in ("default", "pad"):
        out = subprocess.run([sys.executable, "-c", _FAULTS, mode], capture_output=True, text=True, check=True,
                             env={"OMP_NUM_THREADS": "1", "PATH": ""}).stdout.split()
        counts[mode] = (out[0] == "True", int(out[1]))
    if not counts["pad"][0]:
        pytest.skip("no glibc mallopt here: reserve_heap is a no-op")
    with pytest.raises(ValueError, match="pad"):
        reserve_heap(2**40)
    if counts["default"][1] < 1000:
        pytest.skip(f"this malloc keeps the memory by default ({counts['default'][1]} faults in 3 rollouts)")
    assert counts["pad"][1] < counts["default"][1] / 10, counts


def _sharing_pair(horizon: int = 3):
    from gnn_agent.driving import multi
    from gnn_agent.planning import CEMConfig

    model = DrivingWorldModel(VehicleGNN(DrivingModelConfig(scene="intersection", actions=3, absolute_axes=[0, 1],
                                                            absolute_scale=50.0, hidden=8)))
    return model, multi.sharing_drivers(model, cem=CEMConfig(horizon=horizon, population=8, elites=2, iterations=1))


def _record_rollouts(model) -> list:
    """Every later ``model.rollout`` call as (states, actions, pinned, predicted states)."""
    calls, plain = [], model.rollout

    def rollout(states, actions, pinned=None):
        s, p = plain(states, actions, pinned=pinned)
        calls.append((np.array(states), np.array(actions), pinned, s))
        return s, p

    model.rollout = rollout
    return calls


def test_a_sharing_driver_finds_the_announcing_car_in_its_rows_and_takes_its_plan():
    from gnn_agent.driving import multi

    _, (first, second) = _sharing_pair()
    plan = np.zeros((3, 7))  # the first car's announcement: its row now and after 1 and 2 steps
    plan[:, 0], plan[:, 5] = 1.0, 1.0
    plan[:, 1], plan[:, 3] = [10.0, 14.0, 18.0], 4.0
    first.board.plans[0] = (0, plan)
    obs = np.zeros((10, 7))
    obs[0] = [1, -20.0, 3.0, 0.0, 5.0, 0.0, 1.0]  # the second car, in road coordinates
    obs[1] = [1, 25.0, -3.0, 0, 0, 1, 0]  # another vehicle, relative to the ego (at 5, 0)
    obs[2] = [1, 30.5, -3.0, 4.0, -5.0, 1, 0]  # the first car, 0.5 m from where it announced itself
    index, rows = second.pinned(obs, 4)
    assert index.tolist() == [2] and rows.shape == (1, 4, 7)
    np.testing.assert_allclose(rows[0, :2], plan[1:])
    np.testing.assert_allclose(rows[0, 2:, 1], [22.0, 26.0])  # past its end: constant velocity
    assert first.pinned(obs, 4) is None  # a car does not read its own announcement
    second.t = 1  # a step later the announcement's second row is where the first car should be now
    obs[2, 1] = 29.5
    assert second.pinned(obs, 4) is None  # 4.5 m from it: farther than MATCH_METRES
    obs[2, 1] = 33.5
    index, rows = second.pinned(obs, 2)
    assert index.tolist() == [2] and rows[0, 0, 1] == 18.0
    assert multi.MATCH_METRES == 4.0


@needs_highway
def test_sharing_drivers_announce_their_plans_and_plan_with_the_other_cars():
    from gnn_agent.driving import multi
    from gnn_agent.driving.adapter import absolute_rows

    torch.set_num_threads(1)
    model, drivers = _sharing_pair()
    calls = _record_rollouts(model)
    env = multi.make_env()
    obs, _ = env.reset(seed=10_000)
    starts = [absolute_rows(o)[0] for o in obs]
    ep = multi.run_episode(drivers, 10_000, env=env)
    env.close()
    assert ep.steps >= 1
    for car, d in enumerate(drivers):
        made, plan = d.board.plans[car]
        assert made == ep.steps - 1 and plan.shape == (4, 7)
    # the second car's first decision pins the first car's node, where the first car is
    first_pins = [(st, pin) for st, _, pin, _ in calls
                  if np.allclose(st[0, 0, 1:3], starts[1][1:3]) and pin is not None]
    assert first_pins, "the second car never planned with the first car's announced plan"
    st, (index, rows) = first_pins[0]
    node = absolute_rows(st[0, :, :7])[index[0]]
    np.testing.assert_allclose(node[1:3], starts[0][1:3], atol=1e-3)
    # the first car's first decision had nothing to read
    assert all(pin is None for st, _, pin, _ in calls if np.allclose(st[0, 0, 1:3], starts[0][1:3]))


def test_a_joint_plan_scores_the_pair_and_splits_its_joint_actions():
    from gnn_agent.driving import multi
    from gnn_agent.planning import CEMConfig

    model, _ = _sharing_pair()
    d = multi.JointDriver(model, cem=CEMConfig(horizon=2, population=8, elites=2, iterations=1), crash_cost=10.0)
    assert d.planner.spec.dim == 9 and d.planner.discrete
    states = np.zeros((3, 2, 2, 10, 7))  # (B, car, H, n, w): both egos at 9 m/s (the speed term's top)
    states[..., 0, 0], states[..., 0, 3] = 1.0, 9.0
    p = np.zeros((3, 2, 2))
    p[1, 0, 0] = 1.0  # sequence 1: the first car crashes in the first step
    p[2, 1, 1] = 0.5  # sequence 2: the second car crashes with probability 0.5 in the second step
    cost = d.planner.cost(states, p)
    np.testing.assert_allclose(cost[0], [-1.0, -1.0])  # the mean of the two cars' rewards
    np.testing.assert_allclose(cost[1], [10.0, 0.0])  # a crash of either car ends the pair's episode
    np.testing.assert_allclose(cost[2], [-1.0, 10.0 * 0.5 - 0.5])
    d.planner.plan = lambda st: np.eye(9)[[7]]  # joint action 7: the first car FASTER (2), the second IDLE (1)
    obs = np.zeros((2, 10, 7))
    obs[:, 0, 0] = 1.0
    assert d(obs) == (2, 1)
    # each car is the node of the other car's rows where it is (absolute_rows: the others relative to the ego)
    obs[0, 0, 1:3], obs[1, 0, 1:3] = [2.0, 40.0], [-40.0, -2.0]
    obs[0, 3, :3], obs[1, 5, :3] = [1.0, -42.0, -42.0], [1.0, 42.0, 42.0]
    d(obs)
    assert d.pair.nodes == [3, 5]
    obs[0, 3, 1] += 5.0  # 5 m off: not taken for the other car
    d(obs)
    assert d.pair.nodes == [None, 5]
    with pytest.raises(ValueError, match="arrival"):
        multi.JointDriver(model, arrival_reward=1.0)


@needs_highway
def test_a_joint_driver_rolls_each_car_out_with_the_others_predicted_rows():
    from gnn_agent.driving import multi
    from gnn_agent.driving.adapter import absolute_rows
    from gnn_agent.planning import CEMConfig

    torch.set_num_threads(1)
    model, _ = _sharing_pair()
    calls = _record_rollouts(model)
    d = multi.JointDriver(model, cem=CEMConfig(horizon=3, population=8, elites=2, iterations=1))
    joints = []
    pair_rollout = d.pair.rollout
    d.pair.rollout = lambda states, joint: (joints.append(np.argmax(joint, -1)), pair_rollout(states, joint))[1]
    env = multi.make_env()
    obs, _ = env.reset(seed=10_000)
    starts = [absolute_rows(o)[0] for o in obs]
    actions = d(obs)
    assert len(calls) == 4  # one CEM iteration: each car alone, then each with the other's predicted rows
    (s0, a0, pin0, out0), (s1, a1, pin1, out1), (_, b0, q0, _), (_, b1, q1, _) = calls
    assert pin0 is None and pin1 is None and q0 is not None and q1 is not None
    np.testing.assert_allclose(s0[0, 0, 1:3], starts[0][1:3], atol=1e-4)  # car 0's frame, then car 1's
    np.testing.assert_allclose(s1[0, 0, 1:3], starts[1][1:3], atol=1e-4)
    # the candidates' halves: joint action j is the first car's j // 3 and the second car's j % 3
    assert len(joints) == 1 and len(np.unique(joints[0])) > 1
    np.testing.assert_array_equal(a0.argmax(-1), joints[0] // 3)
    np.testing.assert_array_equal(a1.argmax(-1), joints[0] % 3)
    first = int(d.planner.last_plan[0, 0].argmax())
    assert actions == (first // 3, first % 3)
    np.testing.assert_array_equal(b0, a0)
    np.testing.assert_array_equal(b1, a1)
    # car 0's second pass pins car 1's node to car 1's first-pass own rows, and the other way round
    np.testing.assert_allclose(q0[1], out1[:, :, 0, :7])
    np.testing.assert_allclose(q1[1], out0[:, :, 0, :7])
    node = absolute_rows(s0[0, :, :7])[q0[0][0]]
    np.testing.assert_allclose(node[1:3], starts[1][1:3], atol=1e-3)
    ep = multi.run_episode(d, 10_000, env=env)
    env.close()
    assert len(ep.latencies) == ep.steps  # one decision per step for both cars


@needs_highway
def test_the_pair_report_counts_crashes_and_arrivals_per_car(tmp_path, monkeypatch):
    import json

    from gnn_agent.driving import multi, report

    torch.set_num_threads(1)
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    cfg = report.Settings(scene="intersection", transitions=40, test_transitions=20, train_steps=5, episodes=1,
                          population=8, iterations=1, methods="random,idle,gnn-mpc", pair_episodes=3,
                          pair_shared=True, pair_joint=True, pair_transitions=30)
    padded, lines = [], []
    monkeypatch.setattr(report, "reserve_heap", lambda: padded.append(True) or True)
    result = report.run(cfg, tmp_path, log=lines.append)
    # the pair scene's windows are recorded and trained on beside intersection-v0's, and are in the model's key
    pair_w = data.load(tmp_path / "intersection-pair-train.npz")
    assert pair_w.meta["pair"] and len(pair_w) >= 30
    assert f"intersection: {40 + len(pair_w)} train / 20 test windows" in lines
    assert json.loads((tmp_path / "model.safetensors.key.json").read_text())["pair_transitions"] == 30
    assert "and 30 windows of the two controlled cars" in (tmp_path / "report.md").read_text()
    assert padded == [True] and result["heap_pad"] is True  # the comparison pads the heap once (mpc.reserve_heap)
    assert "heap pad on" in (tmp_path / "report.md").read_text()
    assert [r["method"] for r in result["pair_rows"]] == ["random", "idle", "gnn-mpc", "gnn-mpc-shared",
                                                          "gnn-mpc-joint"]
    for r in result["pair_rows"]:
        episodes = [multi.PairEpisode(**e) for e in
                    json.loads((tmp_path / f"pair-episodes-{r['method']}.json").read_text())]
        assert len(episodes) == 3 and all(len(e.crashed) == len(e.arrived) == 2 for e in episodes)
        assert r["car_crash_rate"] == sum(sum(e.crashed) for e in episodes) / 6
        assert r["pair_crash_rate"] == sum(any(e.crashed) for e in episodes) / 3
        assert all(1 <= e.steps <= 13 for e in episodes)  # 13 s at one decision per second
    text = (tmp_path / "report.md").read_text()
    assert "## Two controlled vehicles (intersection-multi-agent-v0)" in text
    assert "| gnn-mpc-shared |" in text and "| gnn-mpc-joint |" in text
    keys = {m: json.loads((tmp_path / f"pair-episodes-{m}.json.key.json").read_text())
            for m in ("gnn-mpc", "gnn-mpc-shared", "gnn-mpc-joint")}
    assert keys["gnn-mpc-shared"]["shared"] is True and "joint" not in keys["gnn-mpc-shared"]
    assert keys["gnn-mpc-joint"]["joint"] is True and "shared" not in keys["gnn-mpc-joint"]
    assert not {"shared", "joint"} & set(keys["gnn-mpc"])
    joint = [multi.PairEpisode(**e) for e in json.loads((tmp_path / "pair-episodes-gnn-mpc-joint.json").read_text())]
    assert all(len(e.latencies) == e.steps for e in joint)  # one decision per step for the pair
    with pytest.raises(ValueError, match="--arrival-reward 0"):
        report.run(report.Settings(scene="intersection", methods="gnn-mpc", pair_episodes=3, pair_joint=True,
                                   arrival_reward=1.0), tmp_path / "arrival")
    assert not (tmp_path / "arrival").exists()
    with pytest.raises(ValueError, match="--pair-transitions records intersection-multi-agent-v0"):
        report.run(report.Settings(scene="highway", methods="idle", pair_transitions=30), tmp_path / "highway")
    assert not (tmp_path / "highway").exists()
    for flag in ("shared", "joint"):
        with pytest.raises(ValueError, match=f"--pair-{flag}"):
            report.run(report.Settings(scene="intersection", methods="idle", pair_episodes=3,
                                       **{f"pair_{flag}": True}), tmp_path)


def test_compare_scene_says_first_that_the_baselines_need_sb3(monkeypatch, tmp_path, capsys):
    from gnn_agent import cli

    for name in [m for m in sys.modules if m == "stable_baselines3" or m.startswith("stable_baselines3.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)
    assert cli.main(["compare", "--scene", "highway", "--out", str(tmp_path / "r")]) == 2
    assert 'pip install "gnn-agent[ppo]"' in capsys.readouterr().err
    assert not any(tmp_path.rglob("*"))  # nothing recorded or trained first


# ------------------------------------------------------------ history: the previous step
def _accelerating_windows(n_windows=400, seed=0):
    """Synthetic highway windows whose other vehicles each keep their own constant acceleration
    (drawn per vehicle, as IDM's parameters are), which one frame does not show and the previous
    step does."""
    rng = np.random.default_rng(seed)
    k, n = data.HORIZON, 4
    rows = np.zeros((n_windows, k + 2, n, 7))  # step -1 .. K
    x0 = np.concatenate([np.zeros((n_windows, 1)), rng.uniform(-60, 60, (n_windows, n - 1))], 1)
    lane = rng.integers(0, 3, (n_windows, n)) * 4.0
    v0 = rng.uniform(20, 30, (n_windows, n))
    acc = np.concatenate([np.zeros((n_windows, 1)), rng.uniform(-2, 2, (n_windows, n - 1))], 1)
    for j, t in enumerate(range(-1, k + 1)):
        rows[:, j, :, 0] = 1
        rows[:, j, :, 1] = x0 + v0 * t + 0.5 * acc * t**2
        rows[:, j, :, 2] = lane
        rows[:, j, :, 3] = v0 + acc * t
        rows[:, j, :, 5] = 1
    meta = {"scene": "highway", "nodes": n, "horizon": k, "format": data.FORMAT}
    return data.Windows(rows[:, 1:].astype(np.float32), np.ones((n_windows, k), np.int64),
                        np.zeros((n_windows, k), np.float32), np.ones((n_windows, k), bool), meta,
                        rows[:, 0].astype(np.float32), np.ones(n_windows, np.int64))


def _trained_with_and_without(w, option: str) -> dict[bool, dict]:
    """The world-model figures on windows 300..399 of ``w`` of a small model trained on the first 300,
    with the config flag ``option`` on (key True) and off (False)."""
    torch.set_num_threads(1)
    figures = {}
    for on in (True, False):
        cfg = train.TrainConfig(steps=300, batch=64, hidden=32, unroll=2, **{option: on})
        figures[on] = train.evaluate(train.train(w.subset(np.arange(300)), cfg, log=None), w.subset(np.arange(300, 400)))
    return figures


def test_the_history_lets_the_gnn_see_acceleration_that_one_frame_hides():
    """Other vehicles with hidden constant accelerations: the model with history predicts them far
    better than constant velocity and than the same model without history (which cannot)."""
    w = _accelerating_windows()
    figures = _trained_with_and_without(w, "history")
    assert figures[True]["vehicles_1step_ratio"] < 0.3, figures[True]
    assert figures[True]["vehicles_5step_ratio"] < 0.3, figures[True]
    assert figures[False]["vehicles_1step_ratio"] > 0.6, figures[False]
    # the history misaligned (each window's previous rows from another window) is no better than none
    shuffled = w.subset(np.arange(300, 400))
    shuffled.prev = shuffled.prev[np.roll(np.arange(100), 1)]
    net = train.train(w.subset(np.arange(300)), train.TrainConfig(steps=300, batch=64, hidden=32), log=None)
    assert train.evaluate(net, shuffled)["vehicles_1step_ratio"] > 0.6


def test_the_model_reads_the_previous_rows_and_a_rollout_feeds_its_own_prediction_back():
    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = DrivingModelConfig(scene="highway", actions=5, absolute_axes=[1], absolute_scale=4.0, hidden=16)
    model = DrivingWorldModel(VehicleGNN(cfg))
    w = _accelerating_windows(3)
    rows = data.kinematics_rows(w.rows[:, 0])
    prev = data.kinematics_rows(w.prev)
    state = with_previous(rows, prev)
    assert state.shape == (3, 4, 14)
    actions = np.eye(5)[[[1, 3, 0], [1, 1, 1], [4, 2, 1]]]
    s, p = model.rollout(state, actions)
    assert s.shape == (3, 3, 4, 14) and p.shape == (3, 3)
    np.testing.assert_array_equal(s[:, 0, :, 7:], rows)  # step 0's previous rows: the first state
    np.testing.assert_array_equal(s[:, 1, :, 7:], s[:, 0, :, :7])  # step k's: the prediction of k - 1
    # the history is read: other previous rows, or none, change the prediction
    none, _ = model.rollout(rows, actions)
    assert np.abs(none[:, 0] - s[:, 0, :, :7]).max() > 1e-4
    swapped = with_previous(rows, prev[:, [0, 2, 1, 3]])
    assert np.abs(model.rollout(swapped, actions)[0][:, 0, :, :7] - s[:, 0, :, :7]).max() > 1e-4
    np.testing.assert_allclose(model.rollout(with_previous(rows), actions)[0][..., :7], none, atol=1e-6)
    # rolling forward two steps equals one step, then one step from that step's predicted state
    one, _ = model.rollout(state, actions[:, :1])
    two, p2 = model.rollout(one[:, 0], actions[:, 1:2])
    np.testing.assert_allclose(two[:, 0], s[:, 1], atol=1e-4)
    np.testing.assert_allclose(p2[:, 0], p[:, 1], atol=1e-5)
    # training's unroll (recorded previous frame, window coordinates) is the planner's rollout
    b = train.to_batch(w, 5)
    b.actions = torch.as_tensor(actions, dtype=torch.float32)
    with torch.no_grad():
        frames, log_no = train.unroll(model.net, b, 3)
    np.testing.assert_allclose(-torch.expm1(log_no).numpy(), p, atol=1e-5)
    pos = frames[..., :2].numpy() + w.rows[:, :1, :1, 1:3]  # road coordinates
    ego_road = s[:, :, 0, 1:3]
    np.testing.assert_allclose(pos[:, :, 0], ego_road, atol=1e-3)
    np.testing.assert_allclose(pos[:, :, 1:], s[:, :, 1:, 1:3] + ego_road[:, :, None], atol=1e-3)
    # the ego's own node reads no history unless ego_history (it made the planner worse:
    # docs/driving-log.md section 2.1)
    frame, mask, origin = rows_to_frame(torch.as_tensor(rows, dtype=torch.float32))
    prev_frame = frame.clone()
    prev_frame[..., 2] -= 1.0  # every vehicle 1 m/s slower a step ago
    for ego_history in (False, True):
        net = VehicleGNN(DrivingModelConfig(scene="highway", actions=5, absolute_axes=[1], absolute_scale=4.0,
                                            hidden=16, ego_history=ego_history))
        x = net.node_features(frame, mask, origin, torch.zeros(3, 5), prev_frame, mask)
        hist = x[..., -HISTORY_FEATURES:]
        assert hist[:, 1:, 0].allclose(torch.ones(3, 3)) and hist[:, 1:, -1].eq(1).all()  # dv 1 m/s, the flag
        assert hist[:, 0].abs().sum() == 0 if not ego_history else hist[:, 0, 0].allclose(torch.ones(3))
    # a model without history ignores the previous rows and refuses states with them
    flat = DrivingWorldModel(VehicleGNN(DrivingModelConfig(scene="highway", actions=5, absolute_axes=[1],
                                                           absolute_scale=4.0, hidden=16, history=False)))
    assert not flat.history and model.history
    with pytest.raises(ValueError, match="states"):
        flat.rollout(state, actions)


def test_old_recordings_and_checkpoints_are_refused_with_the_way_out(tmp_path):
    import json

    from safetensors.torch import save_file

    np.savez_compressed(tmp_path / "old.npz", rows=np.zeros((1, 6, 10, 7)), actions=np.zeros((1, 5)),
                        crash=np.zeros((1, 5)), valid=np.ones((1, 5), bool),
                        meta=np.array(json.dumps({"scene": "highway"})))
    with pytest.raises(ValueError, match="format 1.*re-record"):
        data.load(tmp_path / "old.npz")
    save_file({"w": torch.zeros(1)}, tmp_path / "old.safetensors", metadata={"format": "gnn-agent/driving-gnn/1"})
    with pytest.raises(ValueError, match="format 1.*retrain"):
        load_model(tmp_path / "old.safetensors")


@needs_highway
def test_the_recorded_previous_step_is_the_same_vehicles_a_step_earlier(tiny):
    """prev[i] of window i (step t) is window i - 1's first state (step t - 1), vehicle by vehicle:
    a vehicle of step t is window i - 1's vehicle whose row at t is the same row."""
    w = tiny
    assert w.meta["format"] == data.FORMAT
    first = w.step == 0
    assert first[0] and not w.prev[first].any()
    checked = 0
    for i in np.flatnonzero(~first):
        assert w.step[i] == w.step[i - 1] + 1 and w.valid[i - 1, 1]
        for j in np.flatnonzero(w.rows[i, 0, :, 0] > 0.5):
            hit = np.flatnonzero(np.all(w.rows[i - 1, 1] == w.rows[i, 0, j], axis=-1))
            if len(hit):
                np.testing.assert_array_equal(w.prev[i, j], w.rows[i - 1, 0, hit[0]])
                checked += 1
            else:  # not among the vehicles observed at t - 1
                assert not w.prev[i, j].any()
    assert checked > 1000
    # the planner's alignment of two observations (no vehicle ids) finds the same previous rows
    agree = total = 0
    for i in np.flatnonzero(~first):
        now = data.kinematics_rows(w.rows[i, 0])
        aligned = align_previous(data.kinematics_rows(w.rows[i - 1, 0]), now)
        truth = data.kinematics_rows(w.prev[i]) if w.prev[i, 0, 0] > 0.5 else np.zeros_like(now)
        present = now[:, 0] > 0.5
        agree += np.all(np.abs(aligned - truth) < 1e-3, axis=-1)[present].sum()
        total += present.sum()
    assert agree / total > 0.98, agree / total


def test_leader_features_find_the_car_ahead_in_the_lane():
    import torch

    from gnn_agent.driving.model import leader_features

    # [x, y, vx, vy, cos h, sin h, ...]: car 0 behind car 1 in one lane, car 2 a lane over, level with car 0
    frame = torch.tensor([[[0.0, 0.0, 20.0, 0.0, 1.0, 0.0, 1.0],
                           [30.0, 1.0, 15.0, 0.0, 1.0, 0.0, 1.0],
                           [10.0, 4.0, 25.0, 0.0, 1.0, 0.0, 1.0]]])
    mask = torch.tensor([[True, True, True]])
    out = leader_features(frame, mask, 10.0, 10.0)[0]
    torch.testing.assert_close(out[0], torch.tensor([1.0, 30.0 / 10, 10.0 / 30.0, 5.0 / 10]))
    assert (out[1:] == 0).all()  # nobody ahead of car 1; car 2's corridor is empty
    # an absent leader is not one
    assert (leader_features(frame, torch.tensor([[True, False, True]]), 10.0, 10.0)[0] == 0).all()


@needs_highway
def test_the_progress_and_arrival_terms_are_off_by_default_and_change_the_cost_when_on():
    # progress: creeping at 4.5 m/s earns no speed reward at the intersection (its range is 7-9 m/s),
    # so the default cost cannot tell it from standing still; the progress term prefers it
    states = np.zeros((2, 3, 4, 7))
    states[..., 0, 0] = 1
    states[0, :, 0, 1:3] = [2.0, 30.0]
    states[1, :, 0, 1:3] = [2.0, 30.0]
    states[0, :, 0, 4] = -4.5  # northwards, towards the junction
    p = np.zeros((2, 3))
    default = mpc.driving_cost("intersection")(states, p).sum(1)
    assert default[0] == default[1]
    on = mpc.driving_cost("intersection", progress_reward=1.0)(states, p).sum(1)
    assert on[0] < on[1] and on[1] == default[1]
    # arrival: on the west exit 29 m along it (arrived) against 9 m along it (not yet), both at 9 m/s; a
    # likely crash after the arrival does not count with the arrival term (the episode ended), and does without
    states = np.zeros((2, 3, 4, 7))
    states[..., 0, 0] = 1
    states[..., 0, 3] = -9.0
    states[0, :, 0, 1:3] = [-40.0, -2.0]
    states[1, :, 0, 1:3] = [-20.0, -2.0]
    assert list(mpc.arrived(states[:, 0], mpc.exit_lanes("intersection"))) == [True, False]
    p = np.zeros((2, 3))
    p[:, 2] = 0.9
    default = mpc.driving_cost("intersection", crash_cost=30)(states, p).sum(1)
    assert default[0] == default[1] > 0
    on = mpc.driving_cost("intersection", crash_cost=30, arrival_reward=5.0)(states, p).sum(1)
    assert on[0] == pytest.approx(-(1.0 + 5.0)) and on[1] == default[1]  # the step's speed reward and the bonus


@needs_highway
def test_the_arrival_rule_is_highway_envs():
    lanes = mpc.exit_lanes("intersection")
    env = make_env("intersection")
    seen = []
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        done = False
        while not done:
            obs, _, terminated, truncated, _ = env.step(2)  # FASTER: the ego gets through in most episodes
            u = env.unwrapped
            seen.append((bool(mpc.arrived(obs[None], lanes)[0]), bool(u.has_arrived(u.vehicle))))
            done = terminated or truncated
    env.close()
    assert any(b for _, b in seen) and all(a == b for a, b in seen), seen


@needs_highway
def test_compare_passes_the_cost_terms_to_the_planner(monkeypatch, tmp_path):
    from gnn_agent import cli
    from gnn_agent.driving import report

    seen, run = {}, report.run
    monkeypatch.setattr(report, "run", lambda cfg, out, **kw: seen.setdefault("cfg", cfg))
    assert cli.main(["compare", "--scene", "intersection", "--out", str(tmp_path), "--progress-reward", "0.5",
                     "--arrival-reward", "5"]) == 0
    cfg = seen["cfg"]
    assert (cfg.progress_reward, cfg.arrival_reward) == (0.5, 5.0)
    assert (report.Settings().progress_reward, report.Settings().arrival_reward) == (0.0, 0.0)
    states = np.zeros((1, 2, 4, 7))
    states[..., 0, 0] = 1
    states[..., 0, 1:4] = [-40.0, -2.0, -4.5]
    p = np.zeros((1, 2))
    cem = mpc.CEMConfig(horizon=2, population=8, elites=2, iterations=1)
    world = DrivingWorldModel(VehicleGNN(DrivingModelConfig(scene="intersection", actions=3, absolute_axes=[0, 1],
                                                            absolute_scale=50.0, hidden=8)))
    plain = report._driver("gnn-mpc", scene("intersection"), world, cem, report.Settings(scene="intersection"))
    terms = report._driver("gnn-mpc", scene("intersection"), world, cem, cfg)
    assert terms.planner.cost(states, p).sum() < plain.planner.cost(states, p).sum()
    with pytest.raises(ValueError, match="--arrival-reward is for the intersection"):
        run(report.Settings(scene="highway", arrival_reward=1.0), tmp_path)


# ------------------------------------------------------------ intent: the direction to the route's end
@needs_highway
def test_a_recording_with_intent_is_the_same_traffic_with_two_more_columns(tmp_path):
    plain = data.record("intersection", 30, seed=5)
    w = data.record("intersection", 30, seed=5, intent=True)
    assert w.intent and not plain.intent and w.meta["intent"] and "intent" not in plain.meta
    assert w.rows.shape[-1] == 9 and w.prev.shape[-1] == 9
    np.testing.assert_array_equal(w.rows[..., :7], plain.rows)  # observe_intentions draws no random numbers
    np.testing.assert_array_equal(w.prev[..., :7], plain.prev)
    for name in ("actions", "crash", "valid", "step"):
        np.testing.assert_array_equal(getattr(w, name), getattr(plain, name))
    present = w.rows[..., 0] > 0.5
    np.testing.assert_allclose(np.linalg.norm(w.rows[..., 7:9], axis=-1)[present], 1.0, atol=1e-5)
    data.save(w, tmp_path / "w.npz")
    back = data.load(tmp_path / "w.npz")
    assert back.intent and np.array_equal(back.rows, w.rows)
    # the planner's state from the env's observation is the recording's (the same rows, intent included)
    env = make_env("intersection", intent=True)
    obs, _ = env.reset(seed=5)
    np.testing.assert_allclose(data.kinematics_rows(w.rows[0, 0]), env.unwrapped.observation_type.observe(),
                               atol=1e-4)
    env.close()


def _turning_windows(n_windows=400, seed=0):
    """Synthetic highway-like windows whose other vehicles each drift sideways with a constant lateral
    acceleration of 1 m/s^2 to the side their route lies on (the intent columns say which); at the
    window's first step they move straight ahead, so one frame does not show the drift."""
    rng = np.random.default_rng(seed)
    k, n = data.HORIZON, 4
    rows = np.zeros((n_windows, k + 1, n, 9))
    x0 = np.concatenate([np.zeros((n_windows, 1)), rng.uniform(-60, 60, (n_windows, n - 1))], 1)
    lane = rng.integers(0, 3, (n_windows, n)) * 4.0
    v0 = rng.uniform(20, 30, (n_windows, n))
    side = np.concatenate([np.zeros((n_windows, 1)), rng.choice([-1.0, 1.0], (n_windows, n - 1))], 1)
    angle = side * rng.uniform(0.3, 1.2, side.shape)
    for t in range(k + 1):
        rows[:, t, :, 0] = 1
        rows[:, t, :, 1] = x0 + v0 * t
        rows[:, t, :, 2] = lane + 0.5 * side * t**2
        rows[:, t, :, 3] = v0
        rows[:, t, :, 4] = side * t
        rows[:, t, :, 5] = 1
        rows[:, t, :, 7], rows[:, t, :, 8] = np.cos(angle), np.sin(angle)
    meta = {"scene": "highway", "nodes": n, "horizon": k, "format": data.FORMAT, "intent": True}
    return data.Windows(rows.astype(np.float32), np.ones((n_windows, k), np.int64),
                        np.zeros((n_windows, k), np.float32), np.ones((n_windows, k), bool), meta)


def test_the_intent_lets_the_gnn_see_a_turn_that_the_rows_do_not_show():
    """Vehicles drifting to the side of their route: the model with intent predicts them far better
    than constant velocity and than the default model (which ignores the columns)."""
    figures = _trained_with_and_without(_turning_windows(), "intent")
    assert figures[True]["vehicles_1step_ratio"] < 0.3, figures[True]
    assert figures[True]["vehicles_5step_ratio"] < 0.3, figures[True]
    assert figures[False]["vehicles_1step_ratio"] > 0.6, figures[False]


def test_the_model_reads_intent_carries_it_through_a_rollout_and_records_it(tmp_path):
    torch.set_num_threads(1)
    torch.manual_seed(0)

    def world(intent):
        return DrivingWorldModel(VehicleGNN(DrivingModelConfig(scene="highway", actions=5, absolute_axes=[1],
                                                               absolute_scale=4.0, hidden=16, intent=intent)))

    model, default = world(True), world(False)
    assert model.intent and not default.intent and DrivingModelConfig("highway", 5, [1], 4.0).intent is False
    w = _turning_windows(3)
    rows = data.kinematics_rows(w.rows[:, 0])
    actions = np.eye(5)[[[1, 3, 0], [1, 1, 1], [4, 2, 1]]]
    for state in (rows, with_previous(rows, rows)):  # without and with a previous step
        s, _ = model.rollout(state, actions)
        assert s.shape == (3, 3, 4, state.shape[-1])
        for k in range(3):  # the first state's intent at every predicted step
            np.testing.assert_array_equal(s[:, k, :, 7:9], rows[..., 7:9].astype(np.float32))
    # changing one vehicle's intent changes that vehicle's prediction
    turned = rows.copy()
    turned[:, 1, 7:9] = turned[:, 1, [8, 7]] * [1, -1]
    a, _ = model.rollout(rows, actions)
    b, _ = model.rollout(turned, actions)
    assert np.abs(a[:, 0, 1, 1:3] - b[:, 0, 1, 1:3]).max() > 1e-4
    # the default model ignores the columns: in training's unroll, another intent gives the same prediction
    batch = train.to_batch(w, 5)
    with torch.no_grad():
        plain = train.unroll(default.net, batch, 2)[0]
        with_intent = train.unroll(model.net, batch, 2)[0]
        batch.intent = torch.flip(batch.intent, dims=[-1])
        assert torch.equal(train.unroll(default.net, batch, 2)[0], plain)
        assert (train.unroll(model.net, batch, 2)[0] - with_intent).abs().max() > 1e-4
    # the checkpoint records the flag; a checkpoint from before the flag (no intent key) loads without it
    save_model(model.net, tmp_path / "m.safetensors")
    back = load_model(tmp_path / "m.safetensors")
    assert back.intent
    np.testing.assert_array_equal(back.rollout(rows, actions)[0], a)
    import json

    from safetensors import safe_open
    from safetensors.torch import save_file

    save_model(default.net, tmp_path / "d.safetensors")
    with safe_open(str(tmp_path / "d.safetensors"), framework="pt") as f:
        meta, tensors = f.metadata(), {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118
    config = json.loads(meta["config"])
    del config["intent"]
    save_file(tensors, tmp_path / "old.safetensors", metadata={**meta, "config": json.dumps(config)})
    assert not load_model(tmp_path / "old.safetensors").intent


def test_an_intent_mismatch_between_model_and_rows_raises():
    torch.set_num_threads(1)

    def world(intent):
        return DrivingWorldModel(VehicleGNN(DrivingModelConfig(scene="highway", actions=5, absolute_axes=[1],
                                                               absolute_scale=4.0, hidden=8, intent=intent)))

    rows9 = data.kinematics_rows(_turning_windows(2).rows[:, 0])
    rows7 = rows9[..., :7]
    actions = np.eye(5)[[[1, 1], [1, 1]]]
    with pytest.raises(ValueError, match="reads intent.*rows of 9.*rows of 7.*intent=True"):
        world(True).rollout(rows7, actions)
    with pytest.raises(ValueError, match="does not read intent"):
        world(False).rollout(rows9, actions)
    cem = mpc.CEMConfig(horizon=2, population=8, elites=2, iterations=1)
    driver = mpc.MPCDriver(world(True), "highway", cem)
    assert driver.intent and not mpc.MPCDriver(world(False), "highway", cem).intent
    with pytest.raises(ValueError, match="reads intent"):
        driver(rows7[0])
    assert driver(rows9[0]) in range(5)
    with pytest.raises(ValueError, match="does not read intent"):
        mpc.MPCDriver(world(False), "highway", cem)(rows9[0])
    # a recording without intent for a model that reads it, in training and in evaluation
    plain = _accelerating_windows(8)
    with pytest.raises(ValueError, match="recording has none"):
        train.train(plain, train.TrainConfig(steps=1, batch=4, hidden=8, intent=True), log=None)
    with pytest.raises(ValueError, match="recording has none"):
        train.evaluate(world(True).net, plain)
    assert train.evaluate(world(False).net, _turning_windows(8))["vehicles_1step_gnn_m"] >= 0  # ignored there


@needs_highway
def test_compare_with_intent_records_trains_and_plans_with_it(tmp_path, monkeypatch):
    import json

    from gnn_agent import cli
    from gnn_agent.driving import report

    torch.set_num_threads(1)
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    assert report.Settings().intent is False
    seen = {}
    monkeypatch.setattr(report, "run", lambda cfg, out, **kw: seen.setdefault("cfg", cfg))
    assert cli.main(["compare", "--scene", "intersection", "--out", str(tmp_path), "--intent"]) == 0
    assert seen["cfg"].intent
    monkeypatch.undo()
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    cfg = report.Settings(scene="intersection", transitions=30, test_transitions=20, train_steps=5, episodes=1,
                          population=8, iterations=1, methods="gnn-mpc", intent=True, pair_episodes=1)
    result = report.run(cfg, tmp_path, log=lambda *_: None)
    assert data.load(tmp_path / "intersection-intent-train.npz").intent
    assert json.loads((tmp_path / "intersection-intent-test.npz.key.json").read_text())["intent"] is True
    assert not (tmp_path / "intersection-train.npz").exists()
    assert load_model(tmp_path / "model.safetensors").intent  # and its episodes observed intent (else: raises)
    assert result["rows"][0]["episodes"] == 1 and result["pair_rows"][0]["episodes"] == 1
    assert "Intent on" in (tmp_path / "report.md").read_text()


@needs_highway
def test_one_output_folder_given_two_scenes_reuses_nothing_of_the_other_scene(tmp_path, monkeypatch):
    """The model, SB3 weights and episodes are keyed by the scene: the intersection run into a folder that
    holds a highway run trains its own model and baseline and plays its own episodes."""
    import json

    from gnn_agent.driving import baselines, report

    torch.set_num_threads(1)
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    trained = []
    for fn, module in ((train.train, train), (baselines.train, baselines)):
        monkeypatch.setattr(module, "train", lambda *a, f=fn, **kw: trained.append(f.__module__) or f(*a, **kw))
    common = dict(transitions=40, test_transitions=20, train_steps=3, episodes=1, population=8, iterations=1,
                  methods="idle,dqn,gnn-mpc")
    rows = {}
    for name in ("highway", "intersection"):
        trained.clear()
        rows[name] = report.run(report.Settings(scene=name, **common), tmp_path, log=lambda *_: None)["rows"]
        assert sorted(trained) == ["gnn_agent.driving.baselines", "gnn_agent.driving.train"], name
        for key in ("model.safetensors", "dqn-40.safetensors", "episodes-idle.json"):
            assert json.loads((tmp_path / f"{key}.key.json").read_text())["scene"] == name
    assert rows["highway"][0]["return"] != rows["intersection"][0]["return"]  # idle's episodes played again


# ------------------------------------------------------------------ continuous actions (docs/driving.md section 3.3)
@needs_highway
def test_the_continuous_scene_is_highway_envs_continuous_action():
    from highway_env.envs.common.action import ContinuousAction

    from gnn_agent.driving.adapter import STEERING_RANGE

    s = scene("highway-continuous")
    assert s.continuous and not scene("highway").continuous and not scene("intersection").continuous
    assert s.env_id == scene("highway").env_id and s.base == "highway" and s.actions == 2
    np.testing.assert_array_equal(s.idle_action(), [0.0, 0.0])
    env = make_env(s)
    env.reset(seed=0)
    action_type = env.unwrapped.action_type
    assert isinstance(action_type, ContinuousAction) and action_type.lateral and action_type.longitudinal
    assert action_type.steering_range == [-STEERING_RANGE, STEERING_RANGE] and action_type.acceleration_range == (-5, 5)
    assert env.action_space.shape == (2,) and (env.action_space.low == -1).all() and (env.action_space.high == 1).all()
    env.close()


@pytest.fixture(scope="module")
def tiny_continuous():
    return _recording("highway-continuous", 120)


@needs_highway
def test_the_continuous_recorder_sends_its_actions_in_the_box_to_the_env_unchanged(tiny_continuous, tmp_path):
    w = tiny_continuous
    assert w.actions.shape == (len(w), data.HORIZON, 2) and w.actions.dtype == np.float32
    assert (np.abs(w.actions) <= 1).all() and w.actions[:, 0].std(0).min() > 0.05  # both columns explored
    assert w.meta["policy"] == "smooth-random" and w.meta["actions"] == 2
    data.save(w, tmp_path / "w.npz")
    assert np.array_equal(data.load(tmp_path / "w.npz").actions, w.actions)
    # replaying the first episode's recorded actions in the env gives the recorded ego: they are what the env got
    env = make_env("highway-continuous")
    env.reset(seed=0)
    first = int(np.flatnonzero(w.step[1:] == 0)[0]) + 1 if (w.step[1:] == 0).any() else len(w)
    for t in range(first):
        np.testing.assert_allclose(road_rows(env, 10)[0][0], w.rows[t, 0, 0], atol=1e-4)
        env.step(w.actions[t, 0])
        np.testing.assert_array_equal(env.unwrapped.action_type.last_action, w.actions[t, 0])
    env.close()
    # the data policy keeps the ego mostly on the road (highway-env's on_road: within 2 m of a lane centre)
    y = w.rows[:, 0, 0, 2]
    assert np.mean((y >= -2) & (y <= 10)) > 0.7


@needs_highway
def test_a_continuous_model_trains_and_rolls_out_two_vector_actions(tiny_continuous, tmp_path):
    net = train.train(tiny_continuous, train.TrainConfig(steps=3, batch=16, hidden=16), log=None)
    assert net.config.continuous and net.config.actions == 2
    save_model(net, tmp_path / "m.safetensors")
    model = load_model(tmp_path / "m.safetensors")
    assert model.action_spec == ActionSpec(discrete=False, dim=2)
    states = with_previous(kinematics_rows_of(tiny_continuous, 0))[None].repeat(3, 0)
    actions = np.zeros((3, 4, 2))
    actions[1, :, 0], actions[2, :, 1] = 1.0, -1.0  # full throttle; full steering
    s, p = model.rollout(states, actions)
    assert s.shape == (3, 4, 10, 14) and p.shape == (3, 4)
    assert not np.allclose(s[0, :, 0], s[1, :, 0]) and not np.allclose(s[0, :, 0], s[2, :, 0])  # the action matters
    with pytest.raises(ValueError, match="actions"):
        model.rollout(states, np.eye(5)[np.zeros((3, 4), int)])  # a one-hot over 5 meta-actions
    metrics = train.evaluate(net, tiny_continuous)
    assert np.isfinite(metrics["vehicles_1step_ratio"]) and 0 <= metrics["collision_auc"] <= 1


def kinematics_rows_of(w, i):
    """Window i's first Kinematics rows (the state a policy saw)."""
    return data.kinematics_rows(w.rows[i, 0])


@needs_highway
def test_continuous_cem_stays_in_the_box_and_steers_around_an_imminent_crash():
    """The stopped car 20 m ahead on the continuous scene: the zero action hits it, the planner's
    [acceleration, steering] does not (a toy model that moves the ego less sideways than the env)."""
    name = "highway-continuous"
    assert _crashes_after(np.zeros(2), name)
    env, obs = _stopped_car_ahead(name)
    env.close()
    driver = mpc.MPCDriver(KinematicModel(continuous=True), name, seed=0)
    assert driver.planner.spec == ActionSpec(discrete=False, dim=2, bound=1.0)
    action = driver(obs)
    assert action.shape == (2,) and (np.abs(action) <= 1).all()
    assert abs(action[1]) > 0.5 and not _crashes_after(action, name), action
    # the random and zero drivers of the comparison act in the same box
    random = mpc.RandomDriver(2, continuous=True)
    assert all(a.shape == (2,) and (np.abs(a) <= 1).all() for a in (random(obs) for _ in range(20)))


def test_the_continuous_cost_is_the_highways_with_highway_envs_on_road_factor():
    states = np.zeros((3, 1, 2, 7))
    states[..., 0, 0], states[..., 0, 3] = 1.0, 25.0
    states[:, 0, 0, 2] = [8.0, 10.5, -2.5]  # the right lane; off the road right and left
    cost, discrete = mpc.driving_cost("highway-continuous"), mpc.driving_cost("highway")
    assert cost(states[:1], np.zeros((1, 1)))[0, 0] == pytest.approx(-(1 + 0.4 * 0.5 + 0.1) / 1.5)
    np.testing.assert_array_equal(cost(states[:1], np.zeros((1, 1))), discrete(states[:1], np.zeros((1, 1))))
    # off the road only the continuous cost loses the reward; the discrete one is as it was measured
    assert (cost(states[1:], np.zeros((2, 1))) == 0).all() and (discrete(states[1:], np.zeros((2, 1))) < 0).all()


@needs_highway
def test_a_continuous_egos_progress_counts_only_forward_and_on_the_road():
    # the same speed of 25 m/s: forward in the right lane, forward off the road, backwards in the lane,
    # across the road; with the progress term only the first earns more than without it
    states = np.zeros((4, 1, 2, 7))
    states[..., 0, 0] = 1.0
    states[:, 0, 0, 2] = [8.0, 12.0, 8.0, 8.0]
    states[:, 0, 0, 3:5] = [[25.0, 0.0], [25.0, 0.0], [-25.0, 0.0], [0.0, 25.0]]
    p = np.zeros((4, 1))
    gain = (mpc.driving_cost("highway-continuous")(states, p)
            - mpc.driving_cost("highway-continuous", progress_reward=1.0)(states, p))[:, 0]
    np.testing.assert_allclose(gain, [25.0 / 30.0, 0.0, 0.0, 0.0])
    # a meta-action ego follows its lane, so there the progress is its speed wherever the row puts it
    gain = (mpc.driving_cost("highway")(states, p) - mpc.driving_cost("highway", progress_reward=1.0)(states, p))[:, 0]
    np.testing.assert_allclose(gain, [25.0 / 30.0] * 4)
    # at the intersection the route turns, so any direction counts, but only on the road: the south
    # approach against the grass beside it, both at 4.5 m/s
    states = np.zeros((2, 1, 2, 7))
    states[..., 0, 0], states[..., 0, 4] = 1.0, -4.5
    states[:, 0, 0, 1:3] = [[2.0, 30.0], [30.0, 30.0]]
    p = np.zeros((2, 1))
    cost = functools.partial(mpc.driving_cost, "intersection-continuous")
    np.testing.assert_allclose((cost()(states, p) - cost(progress_reward=1.0)(states, p))[:, 0], [0.5, 0.0])

@needs_highway
def test_compare_runs_the_continuous_scene_and_refuses_what_it_cannot_run(tmp_path, monkeypatch, capsys):
    import json

    from gnn_agent import cli

    torch.set_num_threads(1)
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    out = tmp_path / "cont"
    argv = ["compare", "--scene", "highway-continuous", "--out", str(out), "--transitions", "40",
            "--test-transitions", "20", "--train-steps", "3", "--episodes", "2", "--population", "8",
            "--iterations", "1", "--horizon", "2"]
    for methods in (None, "random,oracle"):  # the default methods include DQN: refused before any recording
        assert cli.main(argv + (["--methods", methods] if methods else [])) != 0
        assert "pass --methods random,idle,ppo,gnn-mpc" in capsys.readouterr().err and not out.exists()
    assert cli.main(argv + ["--methods", "random,idle,ppo-30,gnn-mpc"]) == 0
    result = json.loads((out / "rows.json").read_text())
    assert [r["method"] for r in result["rows"]] == ["random", "idle", "ppo-30", "gnn-mpc"]
    from gnn_agent.driving import baselines  # PPO on the continuous scene acts in the box, 2-vectors

    driver = baselines.SB3Driver(baselines.load("ppo", "highway-continuous", 30, out / "ppo-30.safetensors"))
    env = baselines.make_env("highway-continuous")
    action = driver(env.reset(seed=0)[0])
    env.close()
    assert not driver.discrete and action.shape == (2,) and np.all(np.abs(action) <= 1)
    assert load_model(out / "model.safetensors").action_spec == ActionSpec(discrete=False, dim=2)
    assert "continuous [acceleration, steering]" in (out / "report.md").read_text()
    assert data.load(out / "highway-continuous-train.npz").actions.shape[-1] == 2


# ------------------------------------------------------------------ the continuous intersection (docs/driving.md section 3.4)
@needs_highway
def test_the_continuous_intersection_is_intersection_v0_with_continuous_action():
    from highway_env.envs.common.action import ContinuousAction
    from highway_env.vehicle.controller import ControlledVehicle

    from gnn_agent.driving.adapter import INTERSECTION_STEERING_RANGE

    s = scene("intersection-continuous")
    assert s.continuous and s.base == "intersection" and s.env_id == scene("intersection").env_id
    assert s.actions == 2 and s.absolute_axes == scene("intersection").absolute_axes
    assert s.steering_range == INTERSECTION_STEERING_RANGE
    env = make_env(s)
    env.reset(seed=0)
    u = env.unwrapped
    assert isinstance(u.action_type, ContinuousAction) and u.action_type.lateral and u.action_type.longitudinal
    assert u.action_type.steering_range == [-INTERSECTION_STEERING_RANGE, INTERSECTION_STEERING_RANGE]
    assert not isinstance(u.vehicle, ControlledVehicle)  # a plain kinematic ego: it steers itself through the junction
    env.close()


@needs_highway
@pytest.mark.parametrize("exit_", [1, 2, 3])
def test_the_continuous_intersections_data_policy_drives_each_route_to_its_exit(exit_, monkeypatch):
    """With the road to itself, a target speed near the limit and no noise, the pure pursuit of route k
    (left, straight, right) takes the ego onto exit k and arrives, on the road nearly all the way (the
    right turn, 1.7 s at 8.5 m/s on 1 s decisions, leaves its lane by 0.3 m for a step)."""
    monkeypatch.setattr(data, "INTERSECTION_SPEEDS", (8.0, 9.0))
    monkeypatch.setattr(data, "INTERSECTION_NOISE", 0.0)
    s = scene("intersection-continuous")
    routes = data.ego_routes(s.name)
    assert len(routes) == 3 and all(r.shape[1] == 2 for r in routes)
    env = make_env(s, initial_vehicle_count=0, spawn_probability=0.0)
    env.reset(seed=0)
    env.unwrapped.road.vehicles = [env.unwrapped.vehicle]  # intersection-v0 always sends one crossing car
    obs = env.unwrapped.observation_type.observe()
    policy = data.route_random(np.random.default_rng(exit_), s.steering_range, (routes[exit_ - 1],))
    done, t, last, lanes, road = False, 0, None, [], []
    while not done:
        last = policy(t, last, obs)
        obs, _, terminated, truncated, info = env.step(last)
        lanes.append(env.unwrapped.vehicle.lane_index)
        road.append(env.unwrapped.vehicle.on_road)
        t, done = t + 1, terminated or truncated
    u = env.unwrapped
    assert u.has_arrived(u.vehicle) and lanes[-1][:2] == (f"il{exit_}", f"o{exit_}"), lanes
    assert np.mean(road) >= 0.8, road
    env.close()


@needs_highway
def test_the_continuous_intersections_recording_and_its_on_road_cost():
    w = _recording("intersection-continuous", 60)
    assert w.meta["policy"] == "route-random" and w.actions.shape == (len(w), data.HORIZON, 2)
    assert (np.abs(w.actions) <= 1).all() and w.actions[:, 0].std(0).min() > 0.05
    ego = w.rows[:, 0, :1]  # (N, 1, n, 7): the ego's row is in road coordinates
    assert mpc.on_road(ego, "intersection-continuous").mean() > 0.9
    # the planner's on-road test agrees with highway-env's own on a spread of positions around the junction
    env = make_env("intersection-continuous")
    env.reset(seed=0)
    v, network = env.unwrapped.vehicle, env.unwrapped.road.network
    rng = np.random.default_rng(0)
    points = rng.uniform(-40, 40, (400, 2))
    states = np.zeros((400, 1, 10, 7))
    states[:, 0, 0, 1:3] = points
    ours = mpc.on_road(states, "intersection-continuous")[:, 0]
    theirs = []
    for p in points:
        v.position = p.copy()
        v.lane_index = network.get_closest_lane_index(v.position, v.heading)
        v.lane = network.get_lane(v.lane_index)
        theirs.append(v.on_road)
    env.close()
    assert 0.1 < ours.mean() < 0.9 and np.mean(ours == np.array(theirs)) > 0.97
    # the cost: the intersection's speed term where on the road, nothing off it; the discrete scene's unchanged
    states[:, 0, 0, 0], states[:, 0, 0, 3] = 1.0, 9.0
    cost, discrete = mpc.driving_cost("intersection-continuous"), mpc.driving_cost("intersection")
    none = np.zeros((400, 1))
    np.testing.assert_array_equal(cost(states[ours], none[ours]), discrete(states[ours], none[ours]))
    assert (cost(states[~ours], none[~ours]) == 0).all() and (discrete(states[~ours], none[~ours]) < 0).all()


@needs_highway
def test_compare_runs_the_continuous_intersection(tmp_path, monkeypatch):
    import json

    from gnn_agent import cli

    torch.set_num_threads(1)
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    out = tmp_path / "ic"
    argv = ["compare", "--scene", "intersection-continuous", "--out", str(out), "--transitions", "30",
            "--test-transitions", "15", "--train-steps", "3", "--episodes", "2", "--population", "8",
            "--iterations", "1", "--horizon", "2", "--methods", "random,idle,gnn-mpc", "--arrival-reward", "1",
            "--overlap"]
    assert cli.main(argv) == 0
    result = json.loads((out / "rows.json").read_text())
    assert [r["method"] for r in result["rows"]] == ["random", "idle", "gnn-mpc"]
    assert all(0 <= r["arrival_rate"] <= 1 for r in result["rows"])
    report = (out / "report.md").read_text()
    assert "route-random data policy" in report and "with the geometric overlap term" in report
    assert "not on the exit beside the ego's start" in report
    key = json.loads((out / "episodes-gnn-mpc.json.key.json").read_text())
    assert key["overlap"] is True and key["arrivals"] == "not-own-approach"
    assert load_model(out / "model.safetensors").action_spec == ActionSpec(discrete=False, dim=2)


@needs_highway
def test_a_continuous_ego_arrives_only_on_the_road():
    """highway-env's has_arrived reads the closest lane: 6 m beside the northern exit lane it says arrived,
    and the continuous scenes count that only on the road (as the env's reward pays it)."""
    for name in ("intersection", "intersection-continuous"):
        env = make_env(name)
        env.reset(seed=0)
        u = env.unwrapped
        lane = u.road.network.get_lane(("il2", "o2", 0))
        for lateral, on in ((0.0, True), (6.0, False)):
            u.vehicle.position = lane.position(40.0, lateral)
            u.vehicle.heading = lane.heading_at(40.0)
            u.vehicle.lane_index = u.road.network.get_closest_lane_index(u.vehicle.position, u.vehicle.heading)
            u.vehicle.lane = u.road.network.get_lane(u.vehicle.lane_index)
            assert u.has_arrived(u.vehicle) and u.vehicle.on_road == on
            assert mpc.has_arrived(env, name) == (on or not scene(name).continuous)
        env.close()
    env = make_env("highway")
    env.reset(seed=0)
    assert not mpc.has_arrived(env, "highway")  # no exits
    env.close()


@needs_highway
def test_a_continuous_ego_does_not_arrive_by_turning_back_onto_its_own_approach():
    """highway-env counts the exit beside the ego's start (il0 -> o0, the oncoming lane of its own approach)
    as an arrival; no destination is drawn there, and the continuous scene does not count it."""
    for name in ("intersection", "intersection-continuous"):
        env = make_env(name)
        env.reset(seed=0)
        u = env.unwrapped
        assert u.vehicle.lane_index[0] == mpc.EGO_APPROACH  # the ego starts on the approach the rule names
        lane = u.road.network.get_lane(("il0", mpc.EGO_APPROACH, 0))
        u.vehicle.position, u.vehicle.heading = lane.position(40.0, 0.0), lane.heading_at(40.0)
        u.vehicle.lane_index = u.road.network.get_closest_lane_index(u.vehicle.position, u.vehicle.heading)
        u.vehicle.lane = u.road.network.get_lane(u.vehicle.lane_index)
        assert u.has_arrived(u.vehicle) and u.vehicle.on_road
        assert mpc.has_arrived(env, name) == (not scene(name).continuous)
        env.close()
        # the planner's arrival term: every exit on the meta-action scene, all but that one on the continuous
        lanes = mpc.exit_lanes(name)
        start = np.asarray(lane.start, dtype=float)
        own = np.isclose(lanes[:, :2], start).all(1)
        assert len(lanes) == (4 if not scene(name).continuous else 3) and own.sum() == (0 if scene(name).continuous else 1)


@needs_highway
def test_the_continuous_intersections_ego_prior_is_highway_envs_kinematic_bicycle(tmp_path):
    """kinematic_prior with the parameters read from highway-env moves the ego as the env does under
    random actions (alone on the road: no contact); the scene's model carries it through its checkpoint,
    and the other continuous scene keeps constant velocity."""
    from gnn_agent.driving.adapter import kinematic_parameters
    from gnn_agent.driving.model import kinematic_prior, rows_to_frame

    params = kinematic_parameters("intersection-continuous")
    assert params[0] == 15 and params[1] == 5.0 and params[3] == 2.5
    with pytest.raises(ValueError, match="meta-actions"):
        kinematic_parameters("intersection")
    env = make_env("intersection-continuous")
    rng, worst = np.random.default_rng(0), 0.0
    for seed in range(3):
        env.reset(seed=seed)
        env.unwrapped.road.vehicles = [env.unwrapped.vehicle]
        obs = env.unwrapped.observation_type.observe()
        for _ in range(6):
            a = rng.uniform(-1, 1, 2)
            frame, _, origin = rows_to_frame(torch.as_tensor(obs[None], dtype=torch.float64))
            pred = kinematic_prior(frame, torch.as_tensor(a[None]), params, 1.0)[0].numpy()
            obs, *_ = env.step(a)
            nxt, _, new_origin = rows_to_frame(torch.as_tensor(obs[None], dtype=torch.float64))
            true = np.concatenate([(new_origin - origin)[0].numpy(), nxt[0, 0, 2:].numpy()])
            worst = max(worst, float(np.abs(pred - true).max()))
    env.close()
    assert worst < 1e-3, worst  # the rows are float32
    w = _recording("intersection-continuous", 30)
    net = train.train(w, train.TrainConfig(steps=2, batch=8, hidden=16), log=None)
    assert net.config.ego_kinematics == params
    # the network starts the ego from the prior: after two training steps its ego is far better than constant velocity
    metrics = train.evaluate(net, w)
    assert metrics["ego_1step_gnn_m"] < 0.1 * metrics["ego_1step_cv_m"], metrics
    save_model(net, tmp_path / "m.safetensors")
    assert load_model(tmp_path / "m.safetensors").net.config.ego_kinematics == params
    assert scene("highway-continuous").ego_kinematics is False


def test_the_continuous_intersections_data_policy_brakes_a_reversing_ego_forward(monkeypatch):
    """A plain Vehicle braked past 0 reverses: the policy reads the signed speed along the heading, so toward a
    target of 0 it accelerates forward (the unsigned speed would brake it backwards ever faster)."""
    monkeypatch.setattr(data, "INTERSECTION_SPEEDS", (0.0, 0.0))
    monkeypatch.setattr(data, "INTERSECTION_NOISE", 0.0)
    route = np.stack([np.full(50, 2.0), np.linspace(40.0, 15.0, 50)], 1)  # north along x = 2 (heading -pi/2)
    policy = data.route_random(np.random.default_rng(0), np.pi / 6, (route,))
    rows = np.zeros((10, 7))
    rows[0] = [1.0, 2.0, 30.0, 0.0, 5.0, 0.0, -1.0]  # facing north (-y), moving south at 5 m/s: reversing
    assert policy(0, None, rows)[0] == pytest.approx(0.5)  # (0 - (-5)) / 2 s / 5 m/s^2
    rows[0, 4] = -5.0  # forward at 5 m/s
    assert policy(1, None, rows)[0] == pytest.approx(-0.5)


def _two_vehicles(rel, ego_heading, other_heading, rel_velocity=(0.0, 0.0), present=1.0):
    """Rows of an ego and one other vehicle as the adapter gives them (the other's position and velocity
    relative to the ego, headings absolute)."""
    rows = np.zeros((2, 7))
    rows[:, 0] = 1.0, present
    rows[0, 5:7] = np.cos(ego_heading), np.sin(ego_heading)
    rows[1, 1:3], rows[1, 3:5] = rel, rel_velocity
    rows[1, 5:7] = np.cos(other_heading), np.sin(other_heading)
    return rows


@needs_highway
def test_overlap_probability_finds_every_overlap_of_highway_envs_boxes():
    from highway_env import utils
    from highway_env.vehicle.kinematics import Vehicle

    assert mpc.vehicle_size() == (Vehicle.LENGTH, Vehicle.WIDTH) == (5.0, 2.0)
    rng = np.random.default_rng(0)
    truth, ours = [], []
    for _ in range(2000):
        he, ho = rng.uniform(-np.pi, np.pi, 2)
        rel = rng.uniform(-7.0, 7.0, 2)
        a, b = Vehicle(None, np.zeros(2), he), Vehicle(None, rel, ho)
        truth.append(utils.are_polygons_intersecting(a.polygon(), b.polygon(), np.zeros(2), np.zeros(2))[0])
        ours.append(mpc.overlap_probability(_two_vehicles(rel, he, ho), times=(0.0,)) > 0.5)
    truth, ours = np.array(truth), np.array(ours)
    assert 0.2 < truth.mean() < 0.4
    assert ours[truth].all()  # no overlap missed
    assert ours[~truth].mean() < 0.12  # the bounding box's excess between parallel and perpendicular: 7% here
    # exact where the headings are parallel or perpendicular, 0 for an absent vehicle
    for rel, ho, touching in [((4.9, 0.0), 0.0, True), ((5.1, 0.0), 0.0, False), ((0.0, 1.9), np.pi, True),
                              ((0.0, 2.1), 0.0, False), ((3.4, 0.0), np.pi / 2, True), ((3.6, 0.0), np.pi / 2, False),
                              ((0.0, 3.4), np.pi / 2, True), ((0.0, 3.6), -np.pi / 2, False)]:
        assert (mpc.overlap_probability(_two_vehicles(rel, 0.0, ho)) > 0.5) == touching, (rel, ho)
    assert mpc.overlap_probability(_two_vehicles((0.0, 0.0), 0.0, 0.0, present=0.0)) == 0.0
    # the ego's heading turns the test with it
    assert mpc.overlap_probability(_two_vehicles((0.0, 4.9), np.pi / 2, np.pi / 2)) > 0.5
    assert mpc.overlap_probability(_two_vehicles((4.9, 0.0), np.pi / 2, np.pi / 2)) < 0.5


@needs_highway
def test_overlap_probability_finds_a_crossing_inside_the_step():
    # a car 8 m to the ego's left at the step's end, crossing at 16 m/s: it passed through the ego mid-step
    rows = _two_vehicles((0.0, 8.0), 0.0, np.pi / 2, rel_velocity=(0.0, 16.0))
    assert mpc.overlap_probability(rows, times=(0.0,)) < 1e-6
    assert mpc.overlap_probability(rows) > 1 - 1e-6
    # the same with a step of half the length: it was 4 m away at the step's start, and never touched
    assert mpc.overlap_probability(rows, dt=0.25) < 1e-3


@needs_highway
def test_overlap_term_counts_a_predicted_touch_as_a_crash_the_head_missed():
    touch = _two_vehicles((1.0, 0.0), 0.0, 0.0)
    apart = _two_vehicles((30.0, 0.0), 0.0, 0.0)
    states = np.stack([touch, apart])[:, None]  # (B, H = 1, n, 7)
    states[:, 0, 0, 3] = 9.0  # the ego at full speed: the speed term's reward 1
    head = np.zeros((2, 1))  # the collision head sees no crash
    plain = mpc.driving_cost("intersection", crash_cost=100)(states, head)
    both = mpc.driving_cost("intersection", crash_cost=100, overlap=True)(states, head)
    np.testing.assert_allclose(plain[:, 0], [-1.0, -1.0])
    np.testing.assert_allclose(both[:, 0], [100.0, -1.0], atol=1e-3)
    # where the head already says crash, the term adds nothing
    np.testing.assert_allclose(mpc.driving_cost("intersection", 100, overlap=True)(states, np.ones((2, 1))), 100.0)


@needs_highway
def test_overlap_probability_combines_every_present_vehicle_by_noisy_or():
    rng = np.random.default_rng(1)
    rows = np.zeros((5, 7))
    rows[:, 0] = 1.0
    rows[:, 5] = 1.0  # everyone heading east, the ego at the origin
    rows[1, 1:3] = 40.0, 0.0  # far ahead
    rows[2, 0] = 0.0  # absent, where it would overlap
    rows[3, 1:3] = 0.0, 2.1  # a graze beside the ego: q = 1.05, p about 0.27
    rows[4, 1:3] = 5.15, 0.0  # a graze ahead: q = 1.03, p about 0.35
    alone = [mpc.overlap_probability(rows[[0, k]]) for k in (3, 4)]
    assert all(0.1 < a < 0.5 for a in alone)
    np.testing.assert_allclose(mpc.overlap_probability(rows), 1 - (1 - alone[0]) * (1 - alone[1]), rtol=1e-12)
    # any (..., n, w) batch, history columns included, row by row the same
    batch = np.repeat(np.repeat(np.concatenate([rows, rows], axis=1)[None, None], 3, 0), 2, 1)  # (3, 2, 5, 14)
    batch[..., 1:3] += rng.normal(scale=0.5, size=batch[..., 1:3].shape) * (np.arange(5) > 0)[:, None]
    out = mpc.overlap_probability(batch)
    assert out.shape == (3, 2)
    for i in range(3):
        for j in range(2):
            assert out[i, j] == mpc.overlap_probability(batch[i, j])


@needs_highway
def test_the_driver_tests_overlap_over_its_models_step():
    class Half(KinematicModel):  # a model whose step is a quarter of a second
        config = type("Config", (), {"dt": 0.25})()

    rows = _two_vehicles((0.0, 8.0), 0.0, np.pi / 2, rel_velocity=(0.0, 16.0))[None, None]  # crossing within 1 s
    head = np.zeros((1, 1))
    one = mpc.MPCDriver(KinematicModel(continuous=True), "intersection-continuous", crash_cost=100, overlap=True)
    quarter = mpc.MPCDriver(Half(continuous=True), "intersection-continuous", crash_cost=100, overlap=True)
    assert one.planner.cost(rows, head)[0, 0] > 99 and abs(quarter.planner.cost(rows, head)[0, 0]) < 1


def test_episode_keys_name_the_arrival_rule_only_where_the_ego_steers_at_exits():
    from gnn_agent.driving.report import episode_key

    for name in ("highway", "intersection", "highway-continuous"):
        assert episode_key(scene(name), 50) == {"scene": name, "episodes": 50}
    assert episode_key(scene("intersection-continuous"), 50) == {
        "scene": "intersection-continuous", "episodes": 50, "arrivals": mpc.ARRIVAL_RULE}


@needs_highway
def test_a_joint_plan_counts_an_overlap_in_either_cars_rows_as_the_pairs_crash():
    from gnn_agent.driving import multi

    apart, touch = _two_vehicles((30.0, 0.0), 0.0, 0.0), _two_vehicles((1.0, 0.0), 0.0, 0.0)
    states = np.stack([np.stack([apart, apart]), np.stack([apart, touch])])[:, :, None]  # (B, cars, H = 1, n, 7)
    head = np.zeros((2, 2, 1))
    plain = multi.JointDriver(KinematicModel(), crash_cost=100).planner.cost(states, head)
    both = multi.JointDriver(KinematicModel(), crash_cost=100, overlap=True).planner.cost(states, head)
    np.testing.assert_allclose(both[0], plain[0])  # nobody touches: the term adds nothing
    assert plain[1, 0] <= 0 and both[1, 0] > 99  # car 1 touches: the pair's crash, in both cars' costs


# ------------------------------------------------------------------ the planner's own trajectories (DAgger's first round)
@needs_highway
def test_a_recording_driven_by_a_policy_resets_it_each_episode_and_records_its_actions():
    class Steady:  # a driver as run_episode takes one
        def __init__(self):
            self.resets, self.calls = [], 0

        def reset(self, seed):
            self.resets.append(seed)

        def __call__(self, rows):
            self.calls += 1
            assert rows.shape == (scene("intersection-continuous").nodes, 7)
            return np.array([0.5, -0.25 * (self.calls % 2)])

    policy = Steady()
    w = data.record("intersection-continuous", 40, seed=7, policy=policy)
    assert len(w) == 40 == policy.calls and w.meta["policy"] == "Steady"
    assert policy.resets == list(range(7, 7 + w.meta["episodes"]))
    expect = np.array([[0.5, -0.25 * ((i + 1) % 2)] for i in range(40)])
    assert np.allclose(w.actions[w.valid][:5], expect[:5])  # the first window's steps are the policy's first
    with pytest.raises(ValueError, match="pair"):
        data.record("intersection", 10, policy=policy, pair=True)


@needs_highway
def test_planner_transitions_record_gnn_mpc_on_the_first_model_and_train_again_on_both(tmp_path, monkeypatch):
    import json

    from gnn_agent.driving import report
    from gnn_agent.storage import sha256_file

    torch.set_num_threads(1)
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    sizes, recorded = [], []
    train_fn, record_fn = train.train, data.record
    monkeypatch.setattr(train, "train", lambda w, *a, **kw: sizes.append(len(w)) or train_fn(w, *a, **kw))
    monkeypatch.setattr(data, "record", lambda *a, **kw: recorded.append(kw.get("policy")) or record_fn(*a, **kw))
    common = dict(scene="intersection-continuous", transitions=30, test_transitions=20, train_steps=3, episodes=1,
                  population=8, iterations=1, methods="gnn-mpc")
    plain = report.run(report.Settings(**common), tmp_path / "plain", log=lambda *_: None)
    cfg = report.Settings(**common, planner_transitions=25)
    out = tmp_path / "dagger"
    result = report.run(cfg, out, log=lambda *_: None)
    assert sizes == [30, 30, 55]  # the plain run's model; then the first model, and the one on both recordings
    drivers = [p for p in recorded if p is not None]
    assert len(drivers) == 1 and type(drivers[0]).__name__ == "MPCDriver" and drivers[0].planner.cfg.horizon == 5
    planner_w = data.load(out / "intersection-continuous-planner-train.npz")
    assert len(planner_w) == 25 and planner_w.meta["policy"] == "MPCDriver"
    assert planner_w.meta["seed"] == report.PLANNER_SEED
    key = json.loads((out / "model.safetensors.key.json").read_text())
    assert key["planner_transitions"] == 25 and "planner_transitions" not in json.loads(
        (out / "model-data.safetensors.key.json").read_text())
    # the first model is the plain run's (same data, same seed); the report's model differs from it
    def weights(path):
        return torch.cat([t.flatten() for t in load_model(path).net.state_dict().values()])

    assert torch.equal(weights(out / "model-data.safetensors"), weights(tmp_path / "plain" / "model.safetensors"))
    assert not torch.equal(weights(out / "model.safetensors"), weights(out / "model-data.safetensors"))
    assert "driven by GNN-MPC" in (out / "report.md").read_text()
    assert result["rows"][0]["episodes"] == 1 and plain["rows"][0]["episodes"] == 1
    sizes.clear()
    report.run(cfg, out, log=lambda *_: None)  # a rerun reuses every stage
    assert sizes == []
    # a second round: the first round's windows and model again (retrained under the round's name), then
    # 25 windows driven by that model on fresh seeds, and a model on all 80
    one_round = weights(out / "model.safetensors")
    report.run(report.Settings(**common, planner_transitions=25, planner_rounds=2), out, log=lambda *_: None)
    assert sizes == [55, 80]
    assert torch.equal(weights(out / "model-round1.safetensors"), one_round)
    second = data.load(out / "intersection-continuous-planner-train-2.npz")
    assert second.meta["seed"] == report.PLANNER_SEED + 2000 and len(second) == 25
    assert json.loads((out / "intersection-continuous-planner-train-2.npz.key.json").read_text())["model"] == \
        sha256_file(out / "model-round1.safetensors")
    assert len(json.loads((out / "model.safetensors.key.json").read_text())["planner_windows"]) == 2
    assert "2 such rounds of DAgger" in (out / "report.md").read_text()
    with pytest.raises(ValueError, match="--planner-transitions"):
        report.run(report.Settings(**common, planner_rounds=2), tmp_path / "no", log=lambda *_: None)
