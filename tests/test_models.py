"""World models: the interface, the true simulator and the GNN (gnn_agent.models)."""

import numpy as np
import pytest
import torch
from gnn_helpers import random_states, small_net, zero_output

from billiards_env import BilliardsEnv, get_config
from gnn_agent import SimulatorModel, WorldModel
from gnn_agent.models import GNNWorldModel, one_hot


def test_both_models_follow_the_interface():
    gnn = GNNWorldModel(small_net())
    sim = SimulatorModel("avoid-continuous")
    for model in (gnn, sim):
        assert isinstance(model, WorldModel)
        states = random_states(3, 5)
        actions = np.random.default_rng(0).uniform(-2, 2, size=(5, 7, 2))
        pred, p = model.rollout(states, actions)
        assert pred.shape == (5, 7, 3, 4) and p.shape == (5, 7)
        assert np.isfinite(pred).all() and ((p >= 0) & (p <= 1)).all()
        one, p1 = model.predict(states[0], actions[0, 0])
        assert one.shape == (3, 4) and 0 <= p1 <= 1
        with pytest.raises(ValueError, match="actions must have shape"):
            model.rollout(states, actions[:, :, :1])
        with pytest.raises(ValueError, match="finite"):
            model.rollout(states * np.nan, actions)


def test_gnn_batching_matches_one_by_one():
    model = GNNWorldModel(small_net())
    states = random_states(3, 6)
    actions = np.random.default_rng(1).uniform(-2, 2, size=(6, 5, 2))
    batched, pb = model.rollout(states, actions)
    for i in range(6):
        single, ps = model.rollout(states[i : i + 1], actions[i : i + 1])
        np.testing.assert_allclose(single[0], batched[i], atol=1e-5)
        np.testing.assert_allclose(ps[0], pb[i], atol=1e-6)


def test_gnn_is_permutation_equivariant_over_the_other_balls():
    model = GNNWorldModel(small_net(preset="avoid-crowded"))
    states = random_states(6, 4)
    actions = np.random.default_rng(2).uniform(-2, 2, size=(4, 3, 2))
    perm = np.array([0, 3, 1, 5, 2, 4])  # the ego stays first
    pred, p = model.rollout(states, actions)
    pred_perm, p_perm = model.rollout(states[:, perm], actions)
    np.testing.assert_allclose(pred_perm, pred[:, :, perm], atol=1e-4)
    np.testing.assert_allclose(p_perm, p, atol=1e-6)


def test_a_three_ball_model_runs_on_six_balls():
    model = GNNWorldModel(small_net())
    pred, p = model.rollout(random_states(6, 2), np.zeros((2, 4, 2)))
    assert pred.shape == (2, 4, 6, 4) and p.shape == (2, 4)


def test_discrete_actions_as_one_hot():
    model = GNNWorldModel(small_net("avoid-discrete"))
    actions = one_hot(np.array([[1, 2, 3], [0, 0, 8]]))
    pred, _ = model.rollout(random_states(3, 2), actions)
    assert pred.shape == (2, 3, 3, 4)
    np.testing.assert_array_equal(one_hot(np.array([2]))[0], np.eye(9, dtype=np.float32)[2])


@pytest.mark.parametrize("preset,balls", [("avoid-continuous", "passive"), ("avoid-discrete", "passive"),
                                           ("avoid-crowded", "passive"), ("avoid-continuous", "chaser")])
def test_simulator_model_matches_env_step_exactly(preset, balls):
    cfg = get_config(preset)
    env = BilliardsEnv(preset, ball_policy=balls)
    env.reset(seed=4)
    env.action_space.seed(4)
    start = env.world.get_state()
    raw = [env.action_space.sample() for _ in range(30)]
    rewards, states = [], []
    for a in raw:
        obs, r, *_ = env.step(a)
        rewards.append(r)
        states.append(env.world.get_state())
    actions = one_hot(np.array(raw)) if cfg.action_mode == "discrete" else np.array(raw, dtype=np.float32)
    pred, contact = SimulatorModel(cfg, ball_policy=balls).rollout(start[None], actions[None])
    assert np.array_equal(pred[0], np.array(states))
    if balls != "passive":  # the scripted balls really act: the passive model differs
        assert not np.array_equal(SimulatorModel(cfg).rollout(start[None], actions[None])[0], pred)
    assert np.array_equal(-contact[0], np.array(rewards))


@pytest.mark.parametrize("preset", ["avoid-continuous", "avoid-discrete"])
def test_ego_prior_is_the_envs_action_rule(preset):
    """With zero network output, the model is exact free flight from the commanded velocity:
    it equals the true simulator wherever the ego meets no ball and no wall."""
    cfg = get_config(preset)
    discrete = cfg.action_mode == "discrete"
    net = zero_output(small_net(preset, hidden=16))
    rng = np.random.default_rng(3)
    b = 50
    states = np.zeros((b, 3, 4))
    states[:, 0, :2] = rng.uniform(4.2, 5.8, size=(b, 2))
    states[:, 0, 2:] = rng.uniform(-1.4, 1.4, size=(b, 2))
    states[:, 1, :2], states[:, 2, :2] = [1.5, 1.5], [8.5, 8.5]  # far away, at rest
    actions = one_hot(rng.integers(0, 9, size=(b, 1))) if discrete else rng.uniform(-2, 2, (b, 1, 2)).astype(np.float32)
    pred, _ = GNNWorldModel(net).rollout(states, actions)
    truth, contact = SimulatorModel(cfg).rollout(states, actions)
    assert not contact.any()
    np.testing.assert_allclose(pred, truth, atol=1e-5)
    # free flight at the current velocity is far off: the commanded velocity is what did it
    assert np.abs(states[:, 0, :2] + states[:, 0, 2:] - truth[:, 0, 0, :2]).max() > 0.1


@pytest.mark.parametrize("preset", ["avoid-continuous", "avoid-discrete"])
def test_wall_prior_is_free_flight_with_wall_bounces(preset):
    """With zero network output, the model bounces every ball off the walls as the simulator
    does (the ego within one substep of its path, STOVE's rule)."""
    cfg = get_config(preset)
    discrete = cfg.action_mode == "discrete"
    rng = np.random.default_rng(5)
    b = 60
    states = np.zeros((b, 3, 4))
    # every ball starts within reach of a wall and heads for it, far from the others
    states[:, 0, :2] = rng.uniform([1.1, 4.5], [1.6, 5.5], size=(b, 2))
    states[:, 1, :2] = rng.uniform([8.5, 8.5], [8.9, 8.9], size=(b, 2))
    states[:, 2, :2] = rng.uniform([8.4, 1.1], [8.9, 1.5], size=(b, 2))
    states[:, 1, 2:] = rng.uniform(0.3, 0.6, size=(b, 2))
    states[:, 2, 2:] = rng.uniform([0.3, -0.6], [0.6, -0.3], size=(b, 2))
    if discrete:
        from billiards_env.physics import DISCRETE_DIRECTIONS

        left = int(np.flatnonzero((DISCRETE_DIRECTIONS == [-1.0, 0.0]).all(1))[0])
        actions = one_hot(np.full((b, 1), left))
    else:
        states[:, 0, 2:] = rng.uniform([-1.9, -0.3], [-1.0, 0.3], size=(b, 2))
        actions = np.zeros((b, 1, 2), np.float32)
    truth, contact = SimulatorModel(cfg).rollout(states, actions)
    assert not contact.any()
    net = zero_output(small_net(preset, hidden=16))
    pred, _ = GNNWorldModel(net).rollout(states, actions)
    err = np.abs(pred - truth)[:, 0]
    # velocities exact; positions within two substeps of travel (the ego's reflection
    # and pymunk's wall contacts are resolved at substep resolution)
    np.testing.assert_allclose(pred[..., 2:], truth[..., 2:], atol=1e-6)
    substep = np.linalg.norm(truth[:, 0, :, 2:], axis=-1) / cfg.substeps
    assert (np.linalg.norm(err[..., :2], axis=-1) <= 2 * substep + 1e-6).all()
    assert np.linalg.norm(err[..., :2], axis=-1).max() > 1e-4  # (so the bound is what is tested)
    # plain free flight keeps the velocities: the walls are what the prior adds
    assert np.abs(states[:, 1:, 2:] - truth[:, 0, 1:, 2:]).max() > 0.5


@torch.no_grad()
def test_ego_stop_branch_follows_the_contact_probability():
    """With ego_stop the ego's next state mixes free flight and a stop by q: the contact head's
    probability, or in training the recorded contact."""
    net = zero_output(small_net(hidden=16))
    state = torch.tensor([[[5.0, 5.0, 1.0, 0.0], [7.3, 5.0, 0.0, 0.0], [2.0, 8.0, 0.0, 0.0]]])
    action = torch.tensor([[0.4, 0.0]])  # commanded velocity (1.2, 0)
    free, _ = net.step(state, action, torch.zeros(1))
    np.testing.assert_allclose(free[0, 0].numpy(), [6.2, 5.0, 1.2, 0.0], atol=1e-6)
    stopped, _ = net.step(state, action, torch.ones(1))  # zero output: tau = 1/2
    np.testing.assert_allclose(stopped[0, 0].numpy(), [5.6, 5.0, 0.0, 0.0], atol=1e-6)
    torch.testing.assert_close(stopped[:, 1:], free[:, 1:])  # the other balls do not mix
    net.contact_mlp[-1].bias.fill_(30.0)  # the head is sure of a contact with every ball in reach
    sure, log_nc = net.step(state, action)
    assert float(log_nc[0]) < -20
    torch.testing.assert_close(sure, stopped)
    net.contact_mlp[-1].bias.fill_(0.0)
    net.contact_mlp[-1].weight.zero_()  # p = 1/2 for ball 1 (in reach), 0 for ball 2: q = 1/2
    half, _ = net.step(state, action)
    torch.testing.assert_close(half, (free + stopped) / 2)


@torch.no_grad()
def test_stopped_branch_bounces_off_walls_and_uses_loss_units():
    std = [[0.1, 0.1, 0.2, 0.2], [0.05, 0.05, 0.07, 0.07]]
    net = zero_output(small_net(hidden=16, delta_std=[[1e-3] * 4, std[1]], loss_std=std))
    state = torch.tensor([[[8.6, 5.0, 1.0, 0.0], [5.0, 8.0, 0.0, 0.0], [2.0, 2.0, 0.0, 0.0]]])
    action = torch.tensor([[0.4, 0.0]])  # commanded (1.2, 0): half a step ends at 9.2, bounced 8.8
    stopped, _ = net.step(state, action, torch.ones(1))
    np.testing.assert_allclose(stopped[0, 0].numpy(), [8.8, 5.0, 0.0, 0.0], atol=1e-6)
    net.node_mlp[-1].bias[5:7] = torch.tensor([1.0, -2.0])  # c_stop, in the loss's units
    stopped, _ = net.step(state, action, torch.ones(1))
    np.testing.assert_allclose(stopped[0, 0, :2].numpy(), [8.9, 4.8], atol=1e-6)


def test_state_loss_trains_the_branches_not_the_contact_head():
    torch.manual_seed(0)
    net = small_net()
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(0.0, 0.3)
    state = torch.tensor(random_states(3, 16, seed=2), dtype=torch.float32)
    action = torch.rand(16, 2) * 4 - 2
    last = net.node_mlp[-1].weight
    for label, stop_rows in ((None, True), (torch.ones(16), True), (torch.zeros(16), False)):
        net.zero_grad()
        nxt, _ = net.step(state, action, label)
        nxt.square().sum().backward()
        assert all(p.grad is None or not p.grad.any() for p in net.contact_mlp.parameters())  # q is detached
        # tau (row 4) and c_stop (rows 5, 6) learn from the stopped branch only
        assert bool(last.grad[4].any()) == stop_rows and bool(last.grad[5:].any()) == stop_rows
        assert last.grad[:4].any()


@pytest.mark.parametrize("preset", ["avoid-continuous", "avoid-discrete"])
@torch.no_grad()
def test_targets_invert_the_free_branch(preset):
    """Fed its normalized targets as output, the network reproduces the next state exactly."""
    cfg = get_config(preset)
    discrete = cfg.action_mode == "discrete"
    rng = np.random.default_rng(7)
    states = random_states(3, 40, seed=7)
    states[:, 0, 2:] = rng.uniform(-1.5, 1.5, size=(40, 2))
    actions = one_hot(rng.integers(0, 9, (40, 1))) if discrete else rng.uniform(-2, 2, (40, 1, 2)).astype(np.float32)
    nxt = torch.tensor(SimulatorModel(cfg).rollout(states, actions)[0][:, 0], dtype=torch.float32)
    state, action = torch.tensor(states, dtype=torch.float32), torch.tensor(actions[:, 0])
    net = small_net(preset, hidden=16, delta_mean=[[0.01, -0.02, 0.03, 0.0], [0.0, 0.01, 0.0, -0.01]],
                    delta_std=[[0.3, 0.2, 0.5, 0.4], [0.05, 0.06, 0.07, 0.08]])
    target = (net.targets(state, action, nxt) - net.node_mean(3)) / net.node_std(3)
    original = net.outputs

    def fed(s, a):
        delta, logits, moving = original(s, a)
        return torch.cat([target, delta[..., 4:]], dim=-1), logits, moving

    net.outputs = fed
    pred, _ = net.step(state, action, torch.zeros(40))
    torch.testing.assert_close(pred, nxt, atol=2e-5, rtol=0)


def test_local_messages_ignore_balls_out_of_reach():
    """Balls that cannot reach anyone within the step change nothing, so adding them keeps the prediction."""
    cfg = get_config("avoid-continuous")
    near = np.array([[[5.0, 5.0, 0.5, 0.0], [7.2, 5.0, -0.3, 0.0], [3.0, 6.0, 0.0, 0.2]]])
    far = np.concatenate([near, [[[1.2, 1.2, 0.0, 0.0], [8.8, 8.8, 0.0, 0.0], [1.2, 8.8, 0.0, 0.0]]]], axis=1)
    action = np.array([[[0.5, 0.0]]], np.float32)
    net = small_net(hidden=16)
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(0.0, 0.3)  # outputs that depend on the messages
    model = GNNWorldModel(net)
    p3, c3 = model.rollout(near, action)
    p6, c6 = model.rollout(far, action)
    np.testing.assert_allclose(p6[:, :, :3], p3, atol=1e-6)
    np.testing.assert_allclose(c6, c3, atol=1e-6)
    close = far.copy()
    close[0, 3, :2] = [5.0, 7.3]  # one of them within reach of the ego: now it counts
    p_close, c_close = model.rollout(close, action)
    assert np.abs(p_close[:, :, :3] - p3).max() > 1e-3 and np.abs(c_close - c3).max() > 1e-3
    mask = net.edge_mask(torch.tensor(far, dtype=torch.float32), torch.tensor(action[:, 0]))
    assert mask[0, 0, 1] == 1 and mask[0, 0, 3] == 0 and mask[0, 3, 4] == 0
    # a wall bounce mid-step turns the ego back onto a ball it was moving away from: still within reach
    bounce = np.array([[8.99, 5.0, 2.0, 0.0], [4.42, 5.0, 0.6, 0.0], [2.0, 8.0, 0.0, 0.0]])
    assert SimulatorModel(cfg).rollout(bounce[None], np.zeros((1, 1, 2)))[1][0, 0] == 1.0
    assert net.edge_mask(torch.tensor(bounce[None], dtype=torch.float32), torch.zeros(1, 2))[0, 0, 1] == 1


def test_gathered_edges_match_the_dense_all_pairs_computation():
    """The network gathers only the masked pairs into a flat edge list; it must equal the
    plain dense (B, n, n) computation with masked messages (receiver/sender not swapped)."""
    torch.manual_seed(3)
    for all_in_reach in (False, True):
        net = small_net("avoid-crowded", hidden=16)
        with torch.no_grad():
            for p in net.parameters():
                p.normal_(0.0, 0.3)  # break the zero-init output layers' symmetry
        states = random_states(6, 8, seed=4)
        if all_in_reach:  # fast balls: every pair can touch within the step (the dense layout's full mask)
            states[..., 2:] *= 30
        state = torch.tensor(states, dtype=torch.float32)
        action = torch.rand(8, 2) * 2 - 1
        delta, logits, moving = net.outputs(state, action)
        (delta.square().sum() + logits.sum()).backward()
        grads = [p.grad.clone() for p in net.parameters()]
        net.zero_grad()
        mask = net.edge_mask(state, action)
        assert all_in_reach != bool((~mask & ~torch.eye(6, dtype=torch.bool)).any())  # some pairs out of reach?
        nodes = net.node_features(state, action, moving)
        pos = state[..., :2]
        edges = net.edge_features(pos[:, None] - pos[:, :, None], moving[:, None] - moving[:, :, None])
        pre = net.w_recv(nodes)[:, :, None] + net.w_send(nodes)[:, None] + net.w_edge(edges)
        msg = net.edge_mlp(torch.relu(pre))  # (B, receiver i, sender j, H)
        dense = net.node_mlp(torch.cat([nodes, (msg * mask[..., None]).sum(2)], dim=-1))
        dense_logits = torch.where(mask[:, 0, 1:], net.contact_mlp(msg[:, 0, 1:]).squeeze(-1), torch.tensor(-30.0))
        torch.testing.assert_close(delta, dense, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(logits, dense_logits, atol=1e-5, rtol=1e-5)
        assert delta.abs().max() > 0.1 and dense_logits.std() > 0.1
        (dense.square().sum() + dense_logits.sum()).backward()  # training sees the same gradients
        for g, p in zip(grads, net.parameters(), strict=True):
            torch.testing.assert_close(g, p.grad, atol=1e-4, rtol=1e-4)


def test_time_to_contact_feature():
    from gnn_agent.models.gnn import MAX_CONTACT_TIME, time_to_contact

    rel_p = torch.tensor([[3.0, 0.0], [3.0, 0.0], [1.5, 0.0], [0.0, 2.5], [3.0, 0.0]])
    rel_v = torch.tensor([[-1.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, -2.0], [-0.1, 0.0]])
    dot = (rel_p * rel_v).sum(-1, keepdim=True)
    t = time_to_contact(rel_p, rel_v, dot, torch.tensor(2.0))[:, 0]
    # closing head-on from gap 1 at speed 1; moving apart; already overlapping; closing at 2 from gap 0.5;
    # closing too slowly to touch within the clip
    np.testing.assert_allclose(t.numpy(), [1.0, MAX_CONTACT_TIME, 0.0, 0.25, MAX_CONTACT_TIME], atol=1e-6)
    rel_p.requires_grad_(True)  # grazing and resting pairs must not give NaN gradients in rollout training
    time_to_contact(rel_p, torch.zeros_like(rel_v), torch.zeros_like(dot), torch.tensor(2.0)).sum().backward()
    assert torch.isfinite(rel_p.grad).all()
