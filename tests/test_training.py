"""Training of the GNN: data windows, augmentation, metrics, the trainer and resume (gnn_agent.training)."""

import json

import numpy as np
import pytest
import torch
from gnn_helpers import random_states, small_net, tiny_dataset

from billiards_env import datasets, get_config
from gnn_agent import SimulatorModel, load_model
from gnn_agent.models import one_hot
from gnn_agent.training import TrainConfig, Windows, constant_velocity, evaluate, train, trainer
from gnn_agent.training.checkpoint import load_network


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    return tiny_dataset(tmp_path_factory.mktemp("data"))


def test_free_ego_stats_leave_out_contact_steps(tiny_data):
    w = Windows(datasets.load(tiny_data / "train.npz"))
    net = small_net()
    free = w.stats(net.targets)
    n = w.seq.shape[2]
    every = net.targets(w.seq[:, :-1].reshape(-1, n, 4), w.actions.reshape(-1, w.actions.shape[-1]),
                        w.seq[:, 1:].reshape(-1, n, 4)).reshape(*w.seq[:, 1:].shape)
    others_std = every[:, :, 1:].reshape(-1, 4).std(0).clamp_min(1e-3)
    np.testing.assert_allclose(free["delta_std"][1], others_std.tolist(), rtol=1e-6)
    assert free["loss_std"] == [free["delta_std"][1]] * 2  # one unit for every ball: the other balls' std
    # off contacts the ego's velocity is the bounced commanded one: nothing left to learn
    assert max(free["delta_std"][0][2:]) < 0.01 < float(every[:, :, 0, 2:].reshape(-1, 2).std(0).min())


@pytest.mark.parametrize("preset", ["avoid-continuous", "avoid-discrete", "avoid-crowded"])
def test_symmetry_augmentation_is_a_symmetry_of_the_physics(preset):
    """Simulating the mapped start state with the mapped actions gives the mapped targets."""
    from gnn_agent.training.data import augment_symmetry

    cfg = get_config(preset)
    sim = SimulatorModel(cfg)
    rng = np.random.default_rng(0)
    b, k = 24, 8
    s0 = np.stack([sim.world.sample_initial_state(rng) for _ in range(b)])
    if cfg.action_mode == "discrete":
        actions = one_hot(rng.integers(0, 9, size=(b, k)))
    else:
        actions = rng.uniform(-2, 2, size=(b, k, 2)).astype(np.float32)
    targets, contacts = sim.rollout(s0, actions)
    batch = [torch.as_tensor(x, dtype=torch.float64) for x in (s0, actions, targets, contacts)]
    m0, m_actions, m_targets, m_contacts = augment_symmetry(batch, cfg, torch.Generator().manual_seed(1))
    assert np.abs(m_targets.numpy() - targets).max() > 1.0  # the windows really moved
    again, again_contacts = sim.rollout(m0.numpy(), m_actions.numpy().astype(np.float32))
    np.testing.assert_allclose(again, m_targets.numpy(), atol=1e-9)
    assert np.array_equal(again_contacts, m_contacts.numpy())


def test_constant_velocity_baseline_bounces_off_walls():
    cfg = get_config("avoid-continuous")
    s0 = torch.tensor([[[8.5, 5.0, 1.0, 0.0], [5.0, 5.0, 0.0, 0.0], [2.0, 2.0, -0.5, -0.5]]])
    out = constant_velocity(s0, 3, cfg)
    np.testing.assert_allclose(out[0, 0, 0].numpy(), [8.5, 5.0, -1.0, 0.0])  # 9.5 -> reflected at 9: 8.5
    np.testing.assert_allclose(out[0, 1, 0].numpy(), [7.5, 5.0, -1.0, 0.0])
    np.testing.assert_allclose(out[0, 0, 2].numpy(), [1.5, 1.5, -0.5, -0.5])
    np.testing.assert_allclose(out[0, 2, 2].numpy(), [1.5, 1.5, 0.5, 0.5])  # 0.5 -> reflected at 1: 1.5
    np.testing.assert_allclose(out[0, 2, 1].numpy(), [5.0, 5.0, 0.0, 0.0])


def test_short_training_beats_the_constant_velocity_baseline(tiny_data, tmp_path):
    cfg = TrainConfig(epochs=3, steps_per_epoch=100, batch_size=64, rollout=2, hidden=48, lr=3e-3, eval_windows=300)
    result = train(tiny_data, tmp_path / "run", cfg, progress=False, gifs=1, log=lambda s: None)
    assert result["rmse_1"] < result["cv_rmse_1"], result
    assert result["rmse_10"] < result["cv_rmse_10"], result
    assert result["coll_auc"] > 0.8
    rows = (tmp_path / "run" / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("epoch,split,step,lr,loss,pos_err,vel_err,coll_bce,coll_auc,rmse_1")
    assert len(rows) == 1 + 2 * 3  # train and test rows for each epoch
    for name in ("best.json", "last.json", "curves.png", "rollout_0.gif"):
        assert (tmp_path / "run" / name).is_file(), name
    for name in ("best", "last"):  # the tensor files each checkpoint names
        files = json.loads((tmp_path / "run" / f"{name}.json").read_text())["files"]
        assert files["weights"].startswith(f"{name}-") and files["optim"].endswith(".optim.safetensors")
        assert (tmp_path / "run" / files["weights"]).is_file() and (tmp_path / "run" / files["optim"]).is_file()


def test_interrupt_leaves_a_checkpoint_and_resume_continues_exactly(tiny_data, tmp_path):
    cfg = TrainConfig(epochs=2, steps_per_epoch=15, batch_size=32, rollout=2, hidden=32, eval_windows=100, noise=0.1)
    quiet = {"progress": False, "gifs": 0, "log": lambda s: None}
    straight = train(tiny_data, tmp_path / "a", cfg, **quiet)

    def interrupt_at_20(step):
        if step == 20:
            raise KeyboardInterrupt

    stopped = train(tiny_data, tmp_path / "b", cfg, on_step=interrupt_at_20, **quiet)
    assert stopped["interrupted"] and stopped["global_step"] == 20
    usable = load_model(tmp_path / "b" / "last.json")  # Ctrl-C left a usable checkpoint
    assert usable.rollout(random_states(3, 1), np.zeros((1, 2, 2)))[0].shape == (1, 2, 3, 4)
    resumed = train(tiny_data, tmp_path / "b", cfg, resume=True, **quiet)
    assert resumed["global_step"] == 30 and not resumed["interrupted"]
    a, _ = load_network(tmp_path / "a" / "last.json")
    b, _ = load_network(tmp_path / "b" / "last.json")
    for (name, ta), tb in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(ta, tb), name
    assert resumed["loss"] == straight["loss"]
    rows = (tmp_path / "b" / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 2  # the interrupted epoch was not logged twice


def test_windows_follow_the_dataset_index_convention(tiny_data):
    ds = datasets.load(tiny_data / "train.npz")
    w = Windows(ds)
    s0, actions, targets, contacts = w.gather(torch.tensor([3]), torch.tensor([0]), 2)
    np.testing.assert_array_equal(s0[0].numpy(), ds.initial_states[3].astype(np.float32))
    np.testing.assert_array_equal(targets[0, 1].numpy(), ds.states[3, 1].astype(np.float32))
    np.testing.assert_array_equal(actions[0, 0].numpy(), ds.actions[3, 0])
    assert contacts[0, 0].item() == float(ds.rewards[3, 0, 0] < 0)


def test_evaluate_reports_the_figures(tiny_data):
    m = evaluate(small_net(), Windows(datasets.load(tiny_data / "test.npz")), count=50)
    for key in ("loss", "pos_err", "vel_err", "coll_bce", "coll_auc", "rmse_1", "rmse_5", "rmse_10", "rmse_20",
                "cv_rmse_10", "rmse_10_ego", "rmse_10_others"):
        assert np.isfinite(m[key]), key


def test_resume_after_an_interrupted_evaluation_reproduces_the_metrics(tiny_data, tmp_path, monkeypatch):
    """Ctrl-C during an end-of-epoch evaluation: --resume does that evaluation first, so
    metrics.csv (all but the wall-clock column) and the weights equal the uninterrupted run's."""
    from gnn_agent.training import trainer

    cfg = TrainConfig(epochs=3, steps_per_epoch=10, batch_size=16, rollout=2, hidden=16, eval_windows=40)
    quiet = {"progress": False, "gifs": 0, "log": lambda s: None}
    train(tiny_data, tmp_path / "a", cfg, **quiet)
    real, calls = trainer.evaluate, []

    def stopped_in_the_second_epochs_test_evaluation(*args, **kwargs):
        calls.append(1)
        if len(calls) == 4:  # epoch 1: train, test; epoch 2: train, then Ctrl-C in its test evaluation
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(trainer, "evaluate", stopped_in_the_second_epochs_test_evaluation)
    assert train(tiny_data, tmp_path / "b", cfg, **quiet)["interrupted"]
    monkeypatch.setattr(trainer, "evaluate", real)
    assert len((tmp_path / "b" / "metrics.csv").read_text().splitlines()) == 1 + 2  # epoch 1 only
    train(tiny_data, tmp_path / "b", cfg, resume=True, **quiet)

    def rows(run):
        lines = [line.split(",") for line in (tmp_path / run / "metrics.csv").read_text().splitlines()]
        return [line[:-1] for line in lines]  # the last column is train_seconds

    assert rows("b") == rows("a") and len(rows("a")) == 1 + 2 * 3
    a, _ = load_network(tmp_path / "a" / "last.json")
    b, _ = load_network(tmp_path / "b" / "last.json")
    for (name, ta), tb in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(ta, tb), name


def test_a_loss_that_is_not_finite_stops_the_run_with_a_clear_error(tiny_data, tmp_path, monkeypatch):
    from gnn_agent.training import TrainingError, trainer

    real = trainer.rollout_loss
    steps = []

    def diverging(*args, **kwargs):
        steps.append(1)
        loss = real(*args, **kwargs)
        return loss * float("nan") if len(steps) > 12 else loss

    monkeypatch.setattr(trainer, "rollout_loss", diverging)
    cfg = TrainConfig(epochs=2, steps_per_epoch=10, batch_size=16, rollout=1, hidden=16, eval_windows=40)
    with pytest.raises(TrainingError, match="the loss became nan at step 13: training diverged"):
        train(tiny_data, tmp_path, cfg, progress=False, gifs=0, log=lambda s: None)
    net, meta = load_network(tmp_path / "last.json")  # the epoch-1 checkpoint is kept, finite
    assert meta["state"]["global_step"] == 10
    assert all(torch.isfinite(t).all() for t in net.state_dict().values())


def test_the_fused_rollout_feeds_each_step_the_prediction_moved_toward_the_window(tiny_data):
    """Each step after the first starts from pred + gain (label - pred), the gains per component
    (positions, velocities); the loss still scores every prediction against its label."""
    w = Windows(datasets.load(tiny_data / "train.npz"))
    net = small_net()
    batch = w.sample(8, 3, torch.Generator().manual_seed(0))
    s0, actions, targets, contacts = batch
    cfg = TrainConfig(rollout=3, fuse_positions=0.9, fuse_velocities=0.5)
    inputs, real_step = [], net.step

    def step(state, action, contact=None):
        inputs.append(state.detach().clone())
        return real_step(state, action, contact)

    net.step = step
    with torch.no_grad():
        loss = trainer.rollout_loss(net, batch, cfg)
        preds = []
        for k in range(3):
            pred, _ = real_step(inputs[k], actions[:, k], contacts[:, k])
            preds.append(pred)
    assert torch.equal(inputs[0], s0)
    gain = torch.tensor([0.9, 0.9, 0.5, 0.5])
    for k in (1, 2):
        torch.testing.assert_close(inputs[k], preds[k - 1] + gain * (targets[:, k - 1] - preds[k - 1]))
        assert (inputs[k] - preds[k - 1]).abs().max() > 1e-3  # the fusion moved it
    # gains of 1: every step starts from the label, so the loss is the mean of one-step losses
    net.step = real_step
    with torch.no_grad():
        teacher = trainer.rollout_loss(net, batch, TrainConfig(rollout=3, fuse_positions=1, fuse_velocities=1))
        starts = [s0, targets[:, 0], targets[:, 1]]
        one_step = sum(trainer.rollout_loss(net, (starts[k], actions[:, k:k + 1], targets[:, k:k + 1],
                                                  contacts[:, k:k + 1]), TrainConfig(rollout=1)) for k in range(3)) / 3
        free = trainer.rollout_loss(net, batch, TrainConfig(rollout=3))
    torch.testing.assert_close(teacher, one_step)
    assert not torch.isclose(loss, free) and not torch.isclose(teacher, free)


@pytest.mark.parametrize(("field", "value"), [("threads", -1), ("threads", 0), ("device", "foo"), ("max_minutes", -1.0),
                                              ("lr", 1e30), ("lr", float("nan")), ("seed", -1), ("hidden", 10**6),
                                              ("contact_weight", float("inf")), ("fuse_positions", 1.5),
                                              ("fuse_velocities", -0.1), ("fuse_velocities", float("nan"))])
def test_train_config_refuses_bad_values(field, value):
    with pytest.raises(ValueError, match=field if field != "device" else "cpu, cuda"):
        TrainConfig(**{field: value}).validate()


def _metrics_rows(epochs, loss, auc):
    return [{"epoch": str(e), "split": split, "loss": str(loss(e)), "rmse_1": str(0.3 / e), "rmse_10": str(2 / e**0.3),
             "cv_rmse_1": "0.43", "cv_rmse_10": "2.73", "coll_auc": str(auc(e))}
            for e in range(1, epochs + 1) for split in ("train", "test")]


def _tick_labels(ax, axis):
    lo, hi = (ax.get_ylim() if axis == "y" else ax.get_xlim())
    ticks = ax.get_yticks() if axis == "y" else ax.get_xticks()
    return [t for t in ticks if lo <= t <= hi]


@pytest.mark.parametrize("epochs", [3, 40])
def test_curves_have_integer_epochs_readable_axes_and_the_baseline(epochs):
    import matplotlib.pyplot as plt

    # a loss within less than a decade (log ticks would label one or two values) and a flat AUC near 1
    fig = trainer.curves_figure(_metrics_rows(epochs, lambda e: 0.08 - 0.001 * e, lambda e: 0.996 + 0.001 * (e > 1)))
    loss, rmse, auc = fig.axes
    fig.canvas.draw()
    for ax in fig.axes:
        assert all(float(t).is_integer() for t in _tick_labels(ax, "x"))
    assert len(_tick_labels(loss, "y")) >= 3
    labels = [line.get_label() for line in rmse.get_lines()]
    assert "constant velocity 10-step (test)" in labels and "constant velocity 1-step (test)" in labels
    lo, hi = auc.get_ylim()
    assert hi >= 1.0 and hi - lo >= trainer.AUC_AXIS_SPAN
    assert any("test AUC 0.9970" in t.get_text() for t in auc.texts)
    plt.close(fig)


def test_curves_use_a_log_axis_with_labels_over_decades():
    import matplotlib.pyplot as plt

    fig = trainer.curves_figure(_metrics_rows(40, lambda e: 2.0 * e**-1.5, lambda e: 0.9))
    loss = fig.axes[0]
    fig.canvas.draw()
    assert loss.get_yscale() == "log" and len(_tick_labels(loss, "y")) >= 5
    plt.close(fig)


def test_auc_counts_ties_half_weights_as_multiplicities_and_is_nan_without_a_class():
    from gnn_agent.training.metrics import auc

    rng = np.random.default_rng(3)
    scores = np.round(rng.normal(size=300), 1)  # many ties
    labels = rng.random(300) < 0.2
    scores[labels] += 1.0
    pos, neg = scores[labels], scores[~labels]
    pairs = (pos[:, None] > neg[None]).sum() + 0.5 * (pos[:, None] == neg[None]).sum()
    assert auc(scores, labels) == pytest.approx(pairs / (len(pos) * len(neg)), abs=1e-12)
    assert auc([0.1, 0.9, 0.5], [0, 1, 0]) == 1.0 and auc([0.9, 0.1], [0, 1]) == 0.0 and auc([1, 1], [0, 1]) == 0.5
    # a weight is the sample repeated; rows of weights give one AUC each
    w = rng.integers(0, 4, 300)
    rep = np.repeat(np.arange(300), w)
    assert auc(scores, labels, w) == pytest.approx(auc(scores[rep], labels[rep]), abs=1e-12)
    both = auc(scores, labels, np.stack([np.ones(300), w]))
    assert both.shape == (2,) and both[1] == pytest.approx(auc(scores[rep], labels[rep]), abs=1e-12)
    assert np.isnan(auc([0.1, 0.2], [0, 0])) and np.isnan(auc([0.1, 0.2], [1, 1]))


def test_auc_interval_resamples_whole_groups():
    from gnn_agent.training.metrics import auc, auc_interval

    rng = np.random.default_rng(4)
    scores = rng.normal(size=60)
    labels = rng.random(60) < 0.3
    scores[labels] += 1.5
    lo, hi = auc_interval(scores, labels, np.arange(60))
    assert lo < auc(scores, labels) < hi and hi - lo > 0.05
    assert auc_interval(scores, labels, np.arange(60)) == (lo, hi)  # seeded
    # ten copies of each sample in one group each: the same resamples, so the same interval
    copies = np.repeat(np.arange(60), 10)
    assert auc_interval(scores[copies], labels[copies], copies) == pytest.approx((lo, hi), abs=1e-12)
    # the copies taken as independent samples would give a far narrower interval
    lo_i, hi_i = auc_interval(scores[copies], labels[copies], np.arange(600))
    assert hi_i - lo_i < 0.5 * (hi - lo)
