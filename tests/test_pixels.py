"""The pixel world model (docs/pixels.md): hard-mode rendering, slot matching and swap
rate on constructed cases, training that never reads states, and a pixel policy that
uses its frame history."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from billiards_env import BilliardsEnv, datasets
from billiards_env.render import COLORS, ball_colors, draw
from gnn_agent.models.perception import (
    PerceptionConfig,
    SlotEncoder,
    best_permutation,
    encode_frames,
    estimate_states,
    refine_positions,
    render_discs,
    track,
    velocity_step,
)
from gnn_agent.training.pixel_metrics import finite_difference_states, match_sequences, perception_metrics


# ------------------------------------------------------------------ hard mode
def _old_draw(positions, radius, box_size, image_size=32):
    """The renderer as it was before ``colors`` existed (the reference for the default)."""
    pos = np.asarray(positions, dtype=np.float32)
    n = pos.shape[-2]
    px = box_size / image_size
    centres = (np.arange(image_size, dtype=np.float32) + 0.5) * px
    dx = centres[:, None] - pos[..., None, :, 0]
    dy = centres[::-1, None] - pos[..., None, :, 1]
    dist = np.sqrt(dx[..., None, :, :] ** 2 + dy[..., :, None, :] ** 2)
    cover = np.clip((radius - dist) * np.float32(1.0 / px) + np.float32(0.5), 0.0, 1.0)
    frame = cover @ COLORS[np.arange(n) % len(COLORS)]
    return (np.minimum(frame, 255.0) + 0.5).astype(np.uint8)


def test_default_render_unchanged_bit_for_bit():
    rng = np.random.default_rng(0)
    pos = rng.uniform(1, 9, (5, 9, 2))
    assert np.array_equal(draw(pos, 1.0, 10.0), _old_draw(pos, 1.0, 10.0))
    assert np.array_equal(draw(pos, 1.0, 10.0, 32, "distinct"), _old_draw(pos, 1.0, 10.0))
    env = BilliardsEnv("avoid-discrete", observation_type="pixels")
    obs, _ = env.reset(seed=3)
    state = env.world.get_state()
    assert np.array_equal(obs, _old_draw(state[:, :2], 1.0, 10.0))
    ds = datasets.generate("avoid-discrete", "random", 2, 5, seed=1)
    assert "ball_colors" not in ds.metadata
    assert np.array_equal(ds.images, _old_draw(ds.states[..., :2], 1.0, 10.0))


def test_same_colors_hard_mode():
    colors = ball_colors(6, "same")
    assert np.array_equal(colors[0], COLORS[0]) and (colors[1:] == colors[1]).all()
    env = BilliardsEnv("avoid-discrete", observation_type="pixels", ball_colors="same")
    obs, _ = env.reset(seed=0)
    # swapping two non-ego balls gives the same frame
    state = env.world.get_state()
    swapped = state[[0, 2, 1], :2]
    assert np.array_equal(obs, draw(swapped, 1.0, 10.0, 32, "same"))
    assert not np.array_equal(draw(swapped, 1.0, 10.0), draw(state[:, :2], 1.0, 10.0))
    ds = datasets.generate("avoid-discrete", "random", 2, 4, seed=1, ball_colors="same")
    assert ds.metadata["ball_colors"] == "same"
    with pytest.raises(ValueError, match="ball_colors"):
        BilliardsEnv(ball_colors="grey")


@pytest.mark.parametrize("view", ["global", "agent"])
def test_pettingzoo_view_has_hard_mode_too(view):
    from pettingzoo.test import parallel_api_test

    from billiards_env import billiards_v1

    env = billiards_v1.parallel_env(preset="avoid-discrete", observation_type="pixels", ball_colors="same",
                                    observation_view=view, render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    state = env.state()
    for i, agent in enumerate(env.agents):  # each agent's frame: itself red with "agent", the ego red with "global"
        rows = [i, *(j for j in range(3) if j != i)] if view == "agent" else [0, 1, 2]
        assert np.array_equal(obs[agent], draw(state[rows, :2], 1.0, 10.0, 32, "same")), agent
    assert np.array_equal(env.render(), draw(state[:, :2], 1.0, 10.0, 256, "same"))
    assert not np.array_equal(obs["ego"], draw(state[:, :2], 1.0, 10.0, 32))  # not the distinct colours
    parallel_api_test(billiards_v1.parallel_env(observation_type="pixels", ball_colors="same"), num_cycles=20)
    with pytest.raises(ValueError, match="ball_colors"):
        billiards_v1.parallel_env(ball_colors="grey")


def test_torch_renderer_matches_env_renderer():
    pos = np.array([[[2.0, 3.0], [5.5, 7.25], [8.0, 1.5]]])
    colors = torch.tensor(COLORS[:3] / 255.0)
    img = torch.clamp(render_discs(torch.tensor(pos), colors, 1.0, 10.0, 32).sum(1), 0, 1)
    ref = draw(pos[0], 1.0, 10.0).astype(np.float64) / 255
    assert np.abs(img[0].permute(1, 2, 0).numpy() - ref).max() < 1 / 255 + 1e-6


def _same_color_encoder():
    """An untrained encoder whose slot colours are the hard-mode frames' (ego red, others one green)."""
    from billiards_env import get_config

    enc = SlotEncoder(PerceptionConfig(env=get_config("avoid-discrete").to_dict(), channels=4))
    green = torch.tensor(ball_colors(3, "same")[1] / 255.0, dtype=torch.float32).clamp(1e-3, 1 - 1e-3)
    with torch.no_grad():
        enc.color_logits[:] = torch.logit(green)
    return enc


def test_refinement_moves_positions_onto_their_balls():
    enc = _same_color_encoder()
    true = np.array([[[2.0, 3.0], [5.5, 7.25], [7.0, 6.0]], [[8.0, 8.0], [3.0, 2.5], [4.9, 2.6]]])
    frames = np.stack([draw(p, enc.radius, enc.box_size, colors="same") for p in true])
    image = enc.to_float(torch.as_tensor(frames))
    offset = np.array([[0.3, -0.2], [-0.25, 0.3], [0.2, 0.25]])  # about 1 px off, touching balls included
    for scale, before, after in ((0.1, 0.04, 0.005), (1.0, 0.4, 0.05)):  # the CNN's typical error, and worse
        start = torch.tensor(true + scale * offset, dtype=torch.float32)
        refined = refine_positions(enc, image, start, 40).numpy()
        assert np.linalg.norm(start.numpy() - true, axis=-1).max() > 0.8 * before
        assert np.linalg.norm(refined - true, axis=-1).max() < after
    assert np.allclose(refine_positions(enc, image, start, 0).numpy(), start.numpy())
    # each frame's result is the same alone as in the batch (Adam is per coordinate)
    alone = refine_positions(enc, image[1:], start[1:], 40).numpy()
    assert np.abs(alone - refined[1:]).max() < 1e-5


def test_refinement_is_adam_on_the_autograd_gradient():
    """The written-out gradient and update are torch's autograd and torch.optim.Adam."""
    enc = _same_color_encoder()
    rng = np.random.default_rng(0)
    true = rng.uniform(1.5, 8.5, (4, 3, 2))
    true[0, 2] = true[0, 1] + [1.2, 0.5]  # two green discs overlapping: the clamp at 1 is active
    image = enc.to_float(torch.as_tensor(np.stack([draw(p, enc.radius, enc.box_size, colors="same") for p in true])))
    start = torch.tensor(true + rng.normal(0, 0.1, true.shape), dtype=torch.float32)
    p = start.clone().requires_grad_(True)
    opt = torch.optim.Adam([p], lr=0.02)
    for _ in range(15):
        drawn = render_discs(p, enc.colors().detach(), enc.radius, enc.box_size, 32).sum(1)
        loss = ((torch.clamp(drawn, 0.0, 1.0) - image) ** 2).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert torch.allclose(refine_positions(enc, image, start, 15, lr=0.02), p.detach(), atol=1e-5)


def test_encode_frames_refines_by_the_model_setting():
    enc = _same_color_encoder()
    frames = np.stack([draw(p, enc.radius, enc.box_size) for p in [[[2.0, 3.0], [5.5, 7.25], [7.0, 6.0]]]])
    raw = encode_frames(enc, frames, refine=0)
    assert enc.config.refine_steps == 40
    np.testing.assert_array_equal(encode_frames(enc, frames), encode_frames(enc, frames, refine=40))
    assert np.abs(encode_frames(enc, frames) - raw).max() > 1e-3
    enc.config.refine_steps = 0
    np.testing.assert_array_equal(encode_frames(enc, frames), raw)
    with pytest.raises(ValueError, match="refine_steps"):
        PerceptionConfig.from_dict({**enc.config.to_dict(), "refine_steps": -1})


# ------------------------------------------------------------------ assignment, matching, swaps
def test_best_permutation_is_exact():
    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 5):
        cost = rng.uniform(size=(20, n, n))
        perm = best_permutation(cost)
        for c, p in zip(cost, perm):
            brute = min(itertools.permutations(range(n)), key=lambda q: sum(c[i, q[i]] for i in range(n)))
            assert np.isclose(c[np.arange(n), p].sum(), c[np.arange(n), list(brute)].sum())
    cost = np.array([[5.0, 0.0, 9.0], [0.0, 5.0, 9.0], [9.0, 9.0, 0.0]])
    assert best_permutation(cost).tolist() == [1, 0, 2]


def _sequences(n_seq=6, t=30, n=3, seed=0):
    rng = np.random.default_rng(seed)
    pos = np.cumsum(rng.normal(0, 0.1, (n_seq, t, n, 2)), axis=1) + rng.uniform(2, 8, (n_seq, 1, n, 2))
    return finite_difference_states(pos)


def test_matching_and_swap_rate_known_answers():
    true = _sequences()
    perm = [2, 0, 1]
    pred = true[:, :, perm].copy()  # slots are the balls in another order: no error, no swap
    m = perception_metrics(pred, true)
    assert m["pos_err"] < 1e-12 and m["swap_rate"] == 0.0
    assert (match_sequences(pred[..., :2], true[..., :2]) == np.argsort(perm)).all()
    # swap slots 1 and 2 from frame 15 on in sequences 0 and 3: 2 of 6 sequences swapped
    swapped = pred.copy()
    for i in (0, 3):
        swapped[i, 15:, [1, 2]] = swapped[i, 15:, [2, 1]]
    m = perception_metrics(swapped, true)
    assert m["swap_rate"] == pytest.approx(2 / 6)
    assert m["pos_err"] > 0.1
    # a constant offset of 0.03 in x: the error is 0.03, no swaps
    off = pred.copy()
    off[..., 0] += 0.03
    m = perception_metrics(off, true)
    assert m["pos_err"] == pytest.approx(0.03) and m["swap_rate"] == 0.0


def test_track_undoes_per_frame_shuffles():
    true = _sequences(n=4)
    rng = np.random.default_rng(1)
    shuffled = true[..., :2].copy()
    for i in range(shuffled.shape[0]):
        for t in range(shuffled.shape[1]):
            shuffled[i, t, 1:] = shuffled[i, t, 1 + rng.permutation(3)]
    tracked = track(shuffled)
    m = perception_metrics(finite_difference_states(tracked), true)
    assert m["swap_rate"] == 0.0 and m["pos_err"] < 1e-12
    assert perception_metrics(finite_difference_states(shuffled), true)["swap_rate"] > 0.5


# ------------------------------------------------------------------ velocities
def test_velocity_step_unfolds_wall_bounces():
    from billiards_env import DISCRETE_DIRECTIONS, get_config

    cfg = get_config("avoid-discrete")  # radius 1, box 10: centres bounce at 1 and 9
    # ball 1 flies left at 0.8 from x = 1.5: to 0.7, reflected to 1.3, now moving right at 0.8;
    # ball 2 flies up at 0.5 in open space; the ego commanded right at action_force bounces off x = 9
    prev = np.array([[[8.8, 5.0], [1.5, 4.0], [5.0, 5.0]]])
    f = cfg.action_force
    pos = np.array([[[9.0 - (8.8 + f - 9.0), 5.0], [1.3, 4.0], [5.0, 5.5]]])
    prev_vel = np.array([[[0.0, 0.0], [-0.8, 0.0], [0.0, 0.5]]])
    right = int(np.flatnonzero((DISCRETE_DIRECTIONS == [1, 0]).all(1))[0])
    action = np.eye(9)[[right]]
    vel = velocity_step(prev, pos, prev_vel, action, cfg)
    np.testing.assert_allclose(vel, [[[-f, 0.0], [0.8, 0.0], [0.0, 0.5]]], atol=1e-9)
    # without the action the ego's bounce is missed: its finite difference
    diff = pos - prev
    assert velocity_step(prev, pos, prev_vel, None, cfg)[0, 0, 0] == pytest.approx(diff[0, 0, 0])
    # a row with no previous velocity (NaN) expects its own finite difference: ball 1 is then taken unbounced
    fresh = velocity_step(prev, pos, np.full_like(prev_vel, np.nan), action, cfg)
    assert fresh[0, 1, 0] == pytest.approx(diff[0, 1, 0]) and fresh[0, 0, 0] == pytest.approx(-f)


def test_velocity_step_unfolds_only_toward_a_wall_the_ball_was_heading_for():
    """A ball drifting away from the low wall (x 1.854 -> 1.938, +0.084 a step) whose previous
    estimate is wrong (+1.632, after a misread collision) must get its finite difference back, not
    the low wall's unfolding (x_t + x_{t-1} - 2 r = 1.792, which the wrong estimate flies to): the
    ball was not heading for that wall. Before this rule such an estimate was kept step after step,
    growing by 0.17 a step (docs/pixels-log.md, "The wall-unfolding fix")."""
    from billiards_env import get_config

    cfg = get_config("avoid-continuous")  # radius 1, box 10
    prev = np.array([[[5.0, 5.0], [1.854, 4.0], [5.0, 8.0]]])
    pos = np.array([[[5.3, 5.0], [1.938, 4.0], [5.0, 8.0]]])
    wrong = np.array([[[0.3, 0.0], [1.632, 0.0], [0.0, 0.0]]])
    vel = velocity_step(prev, pos, wrong, None, cfg)
    assert vel[0, 1, 0] == pytest.approx(0.084)
    # heading for that wall, the same frames are a bounce: the unfolding is taken
    assert velocity_step(prev, pos, -wrong, None, cfg)[0, 1, 0] == pytest.approx(1.854 + 1.938 - 2.0)
    # and so for the high wall, mirrored
    mirror = velocity_step(10.0 - prev, 10.0 - pos, -wrong, None, cfg)
    assert mirror[0, 1, 0] == pytest.approx(-0.084)


@pytest.mark.parametrize("preset", ["avoid-discrete", "avoid-continuous"])
def test_velocity_step_reads_the_ego_contact_rule(preset):
    """The env stops the ego at a contact (billiards_env.physics): from the env's own positions the
    estimator gives the ego velocity 0 after a step into a ball, and after a free step (a wall
    bounce included) exactly the env's velocity, not a difference of positions."""
    from billiards_env import DISCRETE_DIRECTIONS, World, get_config

    cfg = get_config(preset)
    right = int(np.flatnonzero((DISCRETE_DIRECTIONS == [1, 0]).all(1))[0])
    action = np.eye(9)[right] if preset == "avoid-discrete" else np.array([2.0, 0.0])
    ego_vel = [0.0, 0.0] if preset == "avoid-discrete" else [0.3, 0.0]
    cases = {  # the ego at (x, 5) heading right; ball 1 ahead of it or out of the way, ball 2 far off
        "contact": [[4.0, 5.0, *ego_vel], [6.4, 5.0, 0.0, 0.0], [5.0, 1.5, 0.1, 0.0]],
        "free": [[4.0, 5.0, *ego_vel], [4.0, 8.5, 0.0, 0.0], [5.0, 1.5, 0.1, 0.0]],
        "wall": [[8.7, 5.0, *ego_vel], [4.0, 8.5, 0.0, 0.0], [5.0, 1.5, 0.1, 0.0]],
    }
    for name, start in cases.items():
        world = World(cfg)
        world.set_state(np.array(start))
        touched = world.step(int(np.argmax(action)) if preset == "avoid-discrete" else action)
        end = world.get_state()
        assert (touched > 0) == (name == "contact"), name
        prev, pos = np.array(start)[None, :, :2], end[None, :, :2]
        vel = velocity_step(prev, pos, np.array(start)[None, :, 2:], action[None], cfg)
        if name == "contact":
            assert np.all(end[0, 2:] == 0.0) and np.all(vel[0, 0] == 0.0)
        else:
            np.testing.assert_allclose(vel[0, 0], end[0, 2:], atol=1e-12, err_msg=name)
        if name == "wall":
            assert end[0, 2] < 0  # it did bounce
        # a contact known from the rewards overrides the reading either way
        told = velocity_step(prev, pos, np.array(start)[None, :, 2:], action[None], cfg, contact=[name != "contact"])
        assert np.all(told[0, 0] == 0.0) == (name != "contact"), name
    # the finite difference of a step into a ball is short of the command, not zero: the rule is what reads it
    world = World(cfg)
    world.set_state(np.array(cases["contact"]))
    world.step(int(np.argmax(action)) if preset == "avoid-discrete" else action)
    assert np.linalg.norm(world.get_state()[0, :2] - np.array(cases["contact"])[0, :2]) > 0.05


@pytest.mark.parametrize("case", ["two balls", "off the ego"])
def test_velocity_step_resolves_the_other_balls_contacts_inside_a_step(case):
    """A contact inside the step blends the velocities before and after it in the frames' difference;
    from the env's own positions and the previous velocities the estimator gives the env's velocity
    after the contact (docs/pixels.md, "Velocities"), and without ``ball_contacts`` the blend."""
    from billiards_env import World, get_config

    cfg = get_config("avoid-continuous")
    start = {  # ego, ball 1, ball 2: the two balls meet obliquely at about s = 0.6 of the step
        "two balls": [[2.0, 2.0, 0.0, 0.0], [4.0, 5.0, 0.5, 0.0], [6.4, 5.6, -0.3, 0.0]],
        # ball 1 runs into the ego (moving right at 0.3) at about s = 0.45; ball 2 far off
        "off the ego": [[4.0, 5.0, 0.3, 0.0], [6.3, 5.2, -0.4, 0.0], [5.0, 8.5, 0.1, 0.0]],
    }[case]
    world = World(cfg)
    world.set_state(np.array(start))
    touched = world.step(np.zeros(2))
    end = world.get_state()
    assert (touched > 0) == (case == "off the ego")
    prev, pos, prev_vel = np.array(start)[None, :, :2], end[None, :, :2], np.array(start)[None, :, 2:]
    hit = [1, 2] if case == "two balls" else [1]
    assert np.linalg.norm(end[hit, 2:] - np.array(start)[hit, 2:], axis=-1).min() > 0.3  # a real contact
    vel = velocity_step(prev, pos, prev_vel, np.zeros((1, 2)), cfg, ball_contacts=True)
    blend = velocity_step(prev, pos, prev_vel, np.zeros((1, 2)), cfg)  # off by default
    np.testing.assert_allclose(vel[0, hit], end[hit, 2:], atol=0.01)
    np.testing.assert_allclose(blend[0, hit], (pos - prev)[0, hit], atol=1e-12)
    assert np.linalg.norm(blend[0, hit] - end[hit, 2:], axis=-1).min() > 0.1
    np.testing.assert_array_equal(vel[0, 0], blend[0, 0])  # the ego keeps its own rule
    # a row without a previous velocity has no expectation to fly: left as it was
    fresh = velocity_step(prev, pos, np.full_like(prev_vel, np.nan), np.zeros((1, 2)), cfg, ball_contacts=True)
    np.testing.assert_array_equal(fresh, velocity_step(prev, pos, np.full_like(prev_vel, np.nan), np.zeros((1, 2)),
                                                       cfg))


def test_resolved_contacts_cut_the_velocity_error_at_contacts_and_leave_the_rest():
    """On env data from its own positions: the other balls' velocity error at the steps where their
    true velocity changes (contacts, walls included) falls with ``ball_contacts``, and barely moves elsewhere."""
    ds = datasets.generate("avoid-continuous", "random", 8, 100, seed=5, split="test")
    true = ds.states
    change = np.zeros(true.shape[:3], bool)
    change[:, 1:] = np.linalg.norm(np.diff(true[..., 2:], axis=1), axis=-1) > 0.05
    change, rest = change[:, 2:, 1:], ~change[:, 2:, 1:]
    errs = {}
    for on in (True, False):
        est = estimate_states(true[..., :2], ds.actions, ds.config, ball_contacts=on)
        errs[on] = np.linalg.norm(est[:, 2:, 1:, 2:] - true[:, 2:, 1:, 2:], axis=-1)
    assert change.sum() > 50
    assert errs[True][change].mean() < 0.6 * errs[False][change].mean(), (errs[True][change].mean(),
                                                                          errs[False][change].mean())
    assert errs[True][rest].mean() < 1.1 * errs[False][rest].mean() + 1e-3


def test_the_gnn_trains_on_the_ego_stops_the_rewards_report(tmp_path):
    """inferred_windows reads the ego's contacts from the rewards (the env stops the ego at a
    contact): with every step rewarded -1 every ego velocity of the windows is 0, and none is with none."""
    from gnn_agent.models.perception import PerceptionConfig, SlotEncoder
    from gnn_agent.training.pixel_trainer import inferred_windows, load_frames

    data = load_frames(_tiny_data(tmp_path) / "train.npz")
    torch.manual_seed(0)
    encoder = SlotEncoder(PerceptionConfig(env=data.config.to_dict(), channels=4, refine_steps=0))
    for reward, all_zero in ((-1.0, True), (0.0, False)):
        data.rewards = np.full_like(data.rewards, reward)
        ego = inferred_windows(encoder, data).seq[:, :, 0, 2:]
        assert bool((ego == 0).all()) == all_zero


def test_estimated_velocities_beat_finite_differences_on_env_data():
    """From the env's own positions the estimator's velocities are far nearer the env's than the
    finite difference's (docs/pixels.md: 0.010 against 0.074 on the discrete test split, 0.019
    against 0.107 continuous)."""
    for name in ("avoid-discrete", "avoid-continuous"):
        ds = datasets.generate(name, "random", 6, 100, seed=5, split="test")
        true = ds.states
        est = estimate_states(true[..., :2], ds.actions, ds.config)
        err = np.linalg.norm(est[:, 1:, :, 2:] - true[:, 1:, :, 2:], axis=-1).mean()
        fd = np.linalg.norm(np.diff(true[..., :2], axis=1) - true[:, 1:, :, 2:], axis=-1).mean()
        np.testing.assert_allclose(est[..., :2], true[..., :2])
        # 0.19x / 0.18x here; continuous was 0.32x when an unfolding could be taken away from its wall
        assert err < 0.25 * fd, (name, err, fd)


# ------------------------------------------------------------------ training reads no states
def _tiny_data(tmp_path):
    for split, n in (("train", 4), ("test", 2)):
        ds = datasets.generate("avoid-discrete", "monte-carlo", n, 12, seed=0, split=split)
        datasets.save(ds, tmp_path / f"{split}.npz")
    return tmp_path


def _train_tiny(data, out, gifs=0, device="cpu", joint_rounds=0, resume=False, log=lambda s: None,
                ball_contacts=False, epochs=1, joint_first_epochs=None):
    from gnn_agent.training import TrainConfig
    from gnn_agent.training.pixel_trainer import PixelConfig, train_pixel

    cfg = PixelConfig(perception_steps=4, perception_batch=4, eval_every=2, eval_sequences=2, channels=4,
                      joint_rounds=joint_rounds, ball_contacts=ball_contacts, joint_first_epochs=joint_first_epochs)
    dyn = TrainConfig(epochs=epochs, steps_per_epoch=3, batch_size=8, hidden=8, eval_windows=8, threads=1, device=device)
    return train_pixel(data, out, cfg, dyn, progress=False, gifs=gifs, resume=resume, log=log)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU (--device cuda)")
def test_pixel_training_on_cuda_trains_both_stages_there_and_matches_the_cpu(tmp_path, monkeypatch):
    from gnn_agent.models import perception

    monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", False)  # float32 convolutions, as on the CPU
    seen = set()
    forward = perception.SlotEncoder.forward

    def recording(self, frames):
        seen.add(self.grid.device.type)
        return forward(self, frames)

    data = _tiny_data(tmp_path / "data")
    cpu = _train_tiny(data, tmp_path / "cpu")
    monkeypatch.setattr(perception.SlotEncoder, "forward", recording)
    gpu = _train_tiny(data, tmp_path / "cuda", device="cuda")
    assert seen == {"cuda"}  # the image model trained, was evaluated and inferred the states on the GPU
    for key in ("test_recon", "loss"):  # the image model's rows: the same batches, float rounding apart
        assert float(gpu["perception"][key]) == pytest.approx(float(cpu["perception"][key]), rel=1e-2)
    weights = _weights(tmp_path / "cuda")  # checkpoints saved from the GPU load on the CPU
    assert all(torch.isfinite(w).all() for w in weights)


def test_pixel_training_writes_curves_and_real_reconstructed_rollout_gifs(tmp_path):
    import imageio.v3 as iio

    from gnn_agent.training.pixel_trainer import load_frames

    data = _tiny_data(tmp_path / "data")
    _train_tiny(data, tmp_path / "run", gifs=1)
    assert (tmp_path / "run" / "perception" / "curves.png").is_file()
    assert (tmp_path / "run" / "dynamics" / "curves.png").is_file()
    gif = iio.imread(tmp_path / "run" / "frames_0.gif")
    real = load_frames(data / "test.npz").images[0]
    steps = real.shape[0] - 3  # from frame 2 to the last
    assert gif.shape == (steps + 1, 14 + 128, 3 * 128 + 2 * 3, 3)  # three 4x panels, a label band
    for t in (0, steps):  # the left panel is the test sequence itself, from frame 2
        np.testing.assert_array_equal(gif[t, 14:, :128], np.kron(real[2 + t], np.ones((4, 4, 1), np.uint8)))
    assert not (tmp_path / "run" / "frames_1.gif").exists()


def _weights(out):
    from gnn_agent.models.pixel import load_pixel_model

    model = load_pixel_model(out)
    return [p.detach().clone() for p in [*model.encoder.parameters(), *model.dynamics.net.parameters()]]


def test_image_model_starts_keep_the_lowest_reconstruction_and_it_goes_on_as_one_run(tmp_path):
    """--starts 3: three starts of --start-steps steps, the one with the lowest test reconstruction
    loss (frames only) goes on, and it goes on exactly as a single run of its seed would; --starts 1
    is the single run of --seed itself."""
    import json

    from gnn_agent.training.pixel_trainer import PixelConfig, load_frames, train_perception

    data = _tiny_data(tmp_path / "data")
    train, test = load_frames(data / "train.npz"), load_frames(data / "test.npz")
    base = dict(perception_steps=6, perception_batch=4, eval_every=3, eval_sequences=2, channels=4)
    logs = []
    multi = train_perception(train, test, tmp_path / "multi", PixelConfig(starts=3, start_steps=2, **base), seed=1,
                             log=logs.append)
    state = json.loads((tmp_path / "multi" / "last.json").read_text())["state"]
    assert state["start_seeds"] == [3, 4, 5] and len(state["start_recon"]) == 3
    assert len(set(state["start_recon"])) == 3  # three different initial weights
    assert state["seed"] == state["start_seeds"][int(np.argmin(state["start_recon"]))]
    assert sum("perception start seed" in line for line in logs) == 3
    single = train_perception(train, test, tmp_path / "single", PixelConfig(starts=1, **base), seed=state["seed"],
                              log=lambda s: None)
    assert all(torch.equal(a, b) for a, b in zip(multi.state_dict().values(), single.state_dict().values()))
    assert json.loads((tmp_path / "single" / "last.json").read_text())["state"]["seed"] == state["seed"]


def test_pixel_training_never_reads_states(tmp_path, monkeypatch):
    """Both stages and a round of the joint objective give the same weights with every state
    replaced by garbage."""
    data = _tiny_data(tmp_path / "data")
    _train_tiny(data, tmp_path / "real", joint_rounds=1)
    reference = _weights(tmp_path / "real")

    from gnn_agent.training import pixel_trainer

    real_load = datasets.load

    def garbage_states(path, *, images=True):
        ds = real_load(path, images=images)
        ds.states = np.full_like(ds.states, np.nan)
        ds.initial_states = None if ds.initial_states is None else np.full_like(ds.initial_states, 1e6)
        return ds

    monkeypatch.setattr(pixel_trainer.datasets, "load", garbage_states)
    result = _train_tiny(data, tmp_path / "garbage", joint_rounds=1)
    monkeypatch.undo()
    garbage = _weights(tmp_path / "garbage")
    assert all(torch.equal(a, b) for a, b in zip(reference, garbage))
    assert np.isnan(float(result["perception"]["pos_err"]))  # the states only reach the evaluation rows


# ------------------------------------------------------------------ the joint objective
def _net_trajectories(net, ds):
    """Trajectories of the GNN itself (its steps from the first true states with the recorded actions,
    each step's contact label the one its contact head predicts), so that the dynamics term of the
    joint objective is exact on them and the labels agree with its contact head."""
    from gnn_agent.models.gnn import contact_probability

    seq, labels = [torch.as_tensor(ds.states[:, 0], dtype=torch.float32)], []
    actions = torch.as_tensor(ds.actions[:, 1:], dtype=torch.float32)
    with torch.no_grad():
        for t in range(actions.shape[1]):
            label = (contact_probability(net.step(seq[-1], actions[:, t])[1]) > 0.5).float()
            seq.append(net.step(seq[-1], actions[:, t], label)[0])
            labels.append(label)
    return torch.stack(seq, 1), actions, torch.stack(labels, 1)


def test_joint_smoothing_pulls_noisy_estimates_onto_the_dynamics():
    """Estimates = a trajectory of the GNN plus noise of the sizes the default gains assume (0.003 on
    positions, 0.008 per step on velocities: the one-step residual on such estimates is about three
    times the positions' noise, as a position gain of 0.9 says): the states that maximize the
    joint objective are nearer the trajectory than the estimates, the ego's velocity is held, the
    objective falls, its gradient vanishes there, the sequences are solved independently (chunks give the same states),
    and a gain near 1 keeps the estimates."""
    from gnn_agent import load_pretrained
    from gnn_agent.models.gnn import contact_bce
    from gnn_agent.training.data import Windows
    from gnn_agent.training.pixel_trainer import smooth_states

    net = load_pretrained("avoid-continuous").net
    ds = datasets.generate("avoid-continuous", "random", 6, 30, seed=3, split="test")
    clean, actions, contacts = _net_trajectories(net, ds)
    gen = torch.Generator().manual_seed(0)
    noisy = clean + torch.randn(clean.shape, generator=gen) * torch.tensor([0.003, 0.003, 0.008, 0.008])
    noisy[:, :, 0, 2:] = clean[:, :, 0, 2:]  # the ego's velocity estimate is the action rule's, exact
    windows = Windows.from_arrays(noisy, actions, contacts, ds.config)
    frozen = next(net.parameters())
    frozen.requires_grad_(False)
    net.train()
    smoothed, info = smooth_states(net, windows, chunk=6)
    assert net.training and not frozen.requires_grad  # the net is handed back as it came
    assert all(p.requires_grad for p in list(net.parameters())[1:])
    frozen.requires_grad_(True)
    net.eval()
    for bad in (0.0, 1.0):
        with pytest.raises(ValueError, match="strictly between 0 and 1"):
            smooth_states(net, windows, position_gain=bad)

    def rms(z, part):
        return float((z[..., part] - clean[..., part]).pow(2).mean().sqrt())

    vel, pos = slice(2, 4), slice(0, 2)
    assert rms(smoothed.seq, vel) < 0.6 * rms(noisy, vel), (rms(smoothed.seq, vel), rms(noisy, vel))
    assert rms(smoothed.seq, pos) < 0.95 * rms(noisy, pos)  # 0.90x: the positions are trusted (gain 0.9)
    assert info["objective_after"] < 0.5 * info["objective_before"]
    assert torch.equal(smoothed.actions, windows.actions) and torch.equal(smoothed.contacts, windows.contacts)
    assert torch.equal(smoothed.seq[:, :, 0, 2:], noisy[:, :, 0, 2:])  # held
    # the optimum: the objective's gradient in the states is near 0 there, and far from 0 at the estimates
    s_dyn, s_obs = (torch.as_tensor(info[k]) for k in ("s_dyn", "s_obs"))
    s_dyn = torch.cat([s_dyn[:1], s_dyn[1:].expand(ds.config.n_balls - 1, 4)])
    s_obs = torch.cat([s_obs[:1], s_obs[1:].expand(ds.config.n_balls - 1, 4)])

    def grad_norm(z):
        z = z.clone().requires_grad_(True)
        pred, log_nc = net.step(z[:, :-1].reshape(-1, *z.shape[2:]), actions.reshape(-1, actions.shape[-1]),
                                contacts.reshape(-1))
        r = (z[:, 1:] - pred.reshape(z[:, 1:].shape)) / s_dyn
        value = (0.5 * ((z - noisy) / s_obs).pow(2).sum() + 0.5 * r.pow(2).sum()
                 + contact_bce(log_nc, contacts.reshape(-1)) * log_nc.numel())
        (g,) = torch.autograd.grad(value, z)
        g[:, :, 0, 2:] = 0  # the held components are no variables
        return float((g * s_obs).norm())  # in the optimizer's unit scale

    # 1.4% with 200 iterations (the walls' clamps are kinks where the line search stops), 5% with the
    # default 50, whose objective is 0.5% above
    converged, _ = smooth_states(net, windows, chunk=6, iterations=200)
    assert grad_norm(converged.seq) < 0.03 * grad_norm(noisy)
    assert grad_norm(smoothed.seq) < 0.1 * grad_norm(noisy)
    chunked, _ = smooth_states(net, windows, chunk=2, iterations=200)
    # the same optimum up to where L-BFGS stops at a kink (0.0023 at one velocity, 0 at 99.9% of them);
    # sequences that leaked into each other's chunks would be off by the states' own scale
    torch.testing.assert_close(chunked.seq, converged.seq, atol=5e-3, rtol=0)
    kept, _ = smooth_states(net, windows, position_gain=0.9999, velocity_gain=0.9999, chunk=6)
    assert float((kept.seq - noisy).abs().max()) < 2e-3


def test_joint_first_epochs_shortens_only_the_stage_that_the_first_round_smooths_under(tmp_path):
    """With --joint-first-epochs 1 and --epochs 2, the stage before the round trains 1 epoch and
    the round's own stage 2; without joint rounds the option leaves the one stage at --epochs."""
    from gnn_agent.training.checkpoint import load_run

    data = _tiny_data(tmp_path / "data")
    _train_tiny(data, tmp_path / "joint", joint_rounds=1, epochs=2, joint_first_epochs=1)
    steps = {d: load_run(tmp_path / "joint" / d)[1]["state"]["global_step"] for d in ("dynamics", "joint-1/dynamics")}
    assert steps == {"dynamics": 3, "joint-1/dynamics": 6}
    _train_tiny(data, tmp_path / "plain", epochs=2, joint_first_epochs=1)
    assert load_run(tmp_path / "plain" / "dynamics")[1]["state"]["global_step"] == 6
    assert not (tmp_path / "plain" / "joint-1").exists()


def test_joint_rounds_train_the_gnn_again_on_their_states_and_resume(tmp_path, monkeypatch):
    """Two rounds: each smooths the image model's own estimates (not the last round's states)
    under the last round's GNN and trains the GNN stage again on them; the model rolls out the
    last round's GNN; a resumed run reuses the rounds' states and ends with the same weights."""
    import json

    from gnn_agent import load_model
    from gnn_agent.models.pixel import load_pixel_model
    from gnn_agent.training.pixel_trainer import inferred_windows, load_frames, load_perception, smooth_states

    data = _tiny_data(tmp_path / "data")
    result = _train_tiny(data, tmp_path / "run", joint_rounds=2)
    run = tmp_path / "run"
    assert json.loads((run / "pixel.json").read_text())["dynamics"] == "joint-2/dynamics"
    assert [info["dynamics"] for info in result["joint"]] == ["dynamics/best.json", "joint-1/dynamics/best.json"]
    assert all(info["objective_after"] < info["objective_before"] for info in result["joint"])
    estimates = inferred_windows(load_perception(run / "perception")[0], load_frames(data / "train.npz"))

    def states(k):
        with np.load(run / f"joint-{k}" / "states.npz") as f:
            return torch.as_tensor(f["seq"])

    assert states(1).shape == estimates.seq.shape and not torch.allclose(states(1), estimates.seq)
    for k, previous in ((1, "dynamics"), (2, "joint-1/dynamics")):
        again, _ = smooth_states(load_model(run / previous).net, estimates)
        torch.testing.assert_close(states(k), again.seq)
    model = load_pixel_model(run)
    last = load_model(run / "joint-2" / "dynamics").net
    assert all(torch.equal(a, b) for a, b in zip(model.dynamics.net.parameters(), last.parameters()))
    assert not all(torch.equal(a, b) for a, b in zip(last.parameters(), load_model(run / "dynamics").net.parameters()))
    before = _weights(run)
    logs = []
    _train_tiny(data, run, joint_rounds=2, resume=True, log=logs.append)
    assert sum("joint round states from" in m for m in logs) == 2
    assert all(torch.equal(a, b) for a, b in zip(before, _weights(run)))
    from gnn_agent.training import TrainConfig
    from gnn_agent.training.pixel_trainer import PixelConfig, train_pixel

    with pytest.raises(ValueError, match="gains .* against .* now"):  # other gains do not resume these states
        train_pixel(data, run, PixelConfig(perception_steps=4, channels=4, joint_rounds=1, joint_velocity_gain=0.7),
                    TrainConfig(epochs=1, steps_per_epoch=3, batch_size=8, hidden=8, eval_windows=8, threads=1),
                    resume=True, progress=False, gifs=0, log=lambda s: None)
    # nor does a round whose GNN has since trained on (a stage resumed with more steps)
    info = json.loads((run / "joint-1" / "states.json").read_text())
    (run / "joint-1" / "states.json").write_text(json.dumps({**info, "dynamics_step": info["dynamics_step"] - 1}))
    with pytest.raises(ValueError, match="dynamics_step"):
        _train_tiny(data, run, joint_rounds=2, resume=True)
    # interrupted while smoothing: the run returns interrupted, and nothing of the round is left half-written
    import shutil

    import gnn_agent.training.pixel_trainer as pt

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    shutil.rmtree(run / "joint-1")
    shutil.rmtree(run / "joint-2")
    monkeypatch.setattr(pt, "smooth_states", interrupt)
    logs = []
    result = _train_tiny(data, run, joint_rounds=2, resume=True, log=logs.append)
    assert result["interrupted"] and any("interrupted while smoothing" in m for m in logs)
    assert not (run / "joint-1" / "states.json").exists()


# ------------------------------------------------------------------ the policy keeps its history
class _StubModel:
    """encode() returns the positions hidden in a frame's first pixels (for the test)."""

    any_n = False
    ball_contacts = False

    def __init__(self):
        from billiards_env import get_config

        self.config = get_config("avoid-discrete")

    @property
    def action_dim(self):
        return 9

    def encode(self, frames):
        return frames[:, 0, :6, 0].reshape(-1, 3, 2).astype(np.float64) / 10


class _RecordingPlanner:
    def __init__(self):
        self.seen = []

    def reset(self):
        pass

    def plan(self, states):
        self.seen.append(states.copy())
        return np.zeros((len(states), 9))


def _frame(positions):
    f = np.zeros((32, 32, 3), np.uint8)
    f[0, :6, 0] = (np.asarray(positions) * 10).ravel()
    return f


def test_pixel_policy_uses_frame_history():
    from gnn_agent.policies import PixelMPCPolicy

    planner = _RecordingPlanner()
    policy = PixelMPCPolicy(_StubModel(), planner)
    p0, p1 = [[2, 2], [5, 5], [8, 8]], [[2.5, 2], [5, 5.5], [8, 7.5]]
    policy.reset()
    policy.predict(_frame(p0))
    policy.predict(_frame(p1))
    velocity = planner.seen[-1][0, :, 2:]
    assert np.allclose(velocity, np.subtract(p1, p0))
    # the same frame without the history: zero velocity, a different state for the planner
    policy.reset()
    policy.predict(_frame(p1))
    assert np.allclose(planner.seen[-1][0, :, 2:], 0.0)
    # identities follow the history: a frame whose slots 1 and 2 come out swapped is put back in order
    policy.reset()
    policy.predict(_frame(p0))
    policy.predict(_frame([p1[0], p1[2], p1[1]]))
    assert np.allclose(planner.seen[-1][0, :, :2], p1)


def test_pixel_policy_hands_its_actions_and_episode_starts_to_the_tracker():
    from billiards_env import DISCRETE_DIRECTIONS
    from gnn_agent.policies import PixelMPCPolicy

    right = int(np.flatnonzero((DISCRETE_DIRECTIONS == [1, 0]).all(1))[0])

    class Right(_RecordingPlanner):
        def plan(self, states):
            super().plan(states)
            return np.tile(np.eye(9)[right], (len(states), 1))

    policy = PixelMPCPolicy(_StubModel(), Right())
    seen = []
    update = policy.tracker.update
    policy.tracker.update = lambda frames, actions, starts: seen.append((actions, starts)) or update(frames, actions, starts)
    batch = np.stack([_frame([[2, 2], [5, 5], [8, 8]])] * 2)
    policy.reset()
    assert (policy.predict(batch)[0] == right).all()
    policy.predict(batch, episode_start=np.array([False, True]))
    assert seen[0][0] is None and np.array_equal(seen[1][0], np.tile(np.eye(9)[right], (2, 1)))
    assert list(seen[1][1]) == [False, True]


def test_frame_tracker_gives_the_states_infer_gives_and_restarts_per_env():
    """Acting sees the states training saw: frame by frame, the tracker's states are infer()'s
    (after the first frame, whose velocity infer takes from frame 1); an env whose episode
    restarts (SB3's episode_start) starts over alone."""
    from billiards_env import get_config
    from gnn_agent.models.pixel import FrameTracker, load_pixel_model

    model = load_pixel_model("avoid-discrete")
    ds = datasets.generate(get_config("avoid-discrete"), "random", 3, 10, seed=2, split="test")
    model.ball_contacts = False  # as the shipped discrete models were trained
    blended = model.infer(ds.images, ds.actions)
    model.ball_contacts = True
    ref = model.infer(ds.images, ds.actions)
    assert np.abs(ref[1, 4] - blended[1, 4]).max() > 0.1  # a contact between balls that env 1 plays
    tracker = FrameTracker(model)
    for t in range(10):  # envs 0 and 1 play sequences 0 and 1; env 1 switches to sequence 2 at t = 5
        seq = [0, 1] if t < 5 else [0, 2]
        t1 = t if t < 5 else t - 5
        acts = None if t == 0 else np.stack([ds.actions[0, t], ds.actions[seq[1], t1]])
        states = tracker.update(ds.images[seq, [t, t1]], acts, starts=np.array([False, t == 5]))
        if t > 0:
            np.testing.assert_allclose(states[0], ref[0, t], atol=1e-3)
        if t1 > 0:
            np.testing.assert_allclose(states[1], ref[seq[1], t1], atol=1e-3)
        else:
            assert np.all(states[1, :, 2:] == 0)


def test_encoder_shapes():
    from billiards_env import get_config

    enc = SlotEncoder(PerceptionConfig(env=get_config("avoid-discrete").to_dict(), channels=4))
    pos, recon = enc(torch.zeros(2, 32, 32, 3, dtype=torch.uint8))
    assert pos.shape == (2, 3, 2) and recon.shape == (2, 3, 32, 32)
    assert ((pos >= 0) & (pos <= 10)).all()


def test_windowed_softmax_picks_one_of_two_identical_peaks():
    from billiards_env import get_config

    class TwoPeaks(torch.nn.Module):
        def forward(self, x):
            maps = torch.zeros(x.shape[0], 3, 32, 32)
            maps[:, :, 10, 5] = maps[:, :, 10, 25] = 10.0
            return maps

    env = get_config("avoid-discrete").to_dict()
    for window, expect_x in ((0, 15.5 * 10 / 32), (4, 5.5 * 10 / 32)):
        enc = SlotEncoder(PerceptionConfig(env=env, channels=4, window=window))
        enc.cnn = TwoPeaks()
        pos, _ = enc(torch.zeros(1, 32, 32, 3, dtype=torch.uint8))
        assert pos[0, 1, 0].item() == pytest.approx(expect_x, abs=1e-3)


def test_exported_pixel_model_predicts_as_its_run(tmp_path, capsys):
    from gnn_agent.cli import main
    from gnn_agent.evaluation import make_policy, run_episodes
    from gnn_agent.models.pixel import load_pixel_model
    from gnn_agent.training.pixel_trainer import load_frames

    data = _tiny_data(tmp_path / "data")
    _train_tiny(data, tmp_path / "run")
    assert main(["export", "--run", str(tmp_path / "run"), "--name", "tiny", "--into", str(tmp_path / "ship")]) == 0
    files = sorted(f.name for f in (tmp_path / "ship" / "tiny").iterdir())
    assert "pixel.json" in files and not any(f.endswith(".optim.safetensors") for f in files)
    run, shipped = load_pixel_model(tmp_path / "run"), load_pixel_model(tmp_path / "ship" / "tiny")
    frames = load_frames(data / "test.npz")
    states = run.infer(frames.images[:1], frames.actions[:1])[0]
    np.testing.assert_array_equal(shipped.infer(frames.images[:1], frames.actions[:1])[0], states)
    a = run.rollout(states[2:3], frames.actions[:1, 3:8])
    b = shipped.rollout(states[2:3], frames.actions[:1, 3:8])
    np.testing.assert_array_equal(a[0], b[0])
    policy = make_policy("pixel-mpc", "avoid-discrete", pixel_model=tmp_path / "ship" / "tiny")
    assert policy.ball_colors == "distinct"
    with pytest.raises(ValueError, match="trained on 'distinct' ball colours, the evaluation renders 'same'"):
        run_episodes(policy, "avoid-discrete", 1, steps=1, ball_colors="same")
    # a new GNN stage on the exported image model, copied in as perception/last.json (which has no
    # metrics.csv beside it): the image model is reused as it is, and the run finishes
    import shutil

    from gnn_agent.training import TrainConfig
    from gnn_agent.training.pixel_trainer import PixelConfig, train_pixel

    (tmp_path / "again" / "perception").mkdir(parents=True)
    for f in (tmp_path / "ship" / "tiny").glob("perception*"):
        shutil.copy(f, tmp_path / "again" / "perception" / ("last.json" if f.suffix == ".json" else f.name))
    logs = []
    result = train_pixel(data, tmp_path / "again", PixelConfig(perception_steps=4, channels=4),
                         TrainConfig(epochs=1, steps_per_epoch=3, batch_size=8, hidden=8, eval_windows=8, threads=1),
                         resume=True, progress=False, gifs=0, log=logs.append)
    assert any("skipping stage 1" in m for m in logs) and result["perception"] == {}
    # the CLI's summary of such a run says the image model was reused, not a position error of nan
    capsys.readouterr()
    assert main(["train", "--model", "pixel", "--data", str(data), "--out", str(tmp_path / "again"), "--resume",
                 "--perception-steps", "4", "--channels", "4", "--epochs", "1", "--steps-per-epoch", "3",
                 "--batch-size", "8", "--hidden", "8", "--eval-windows", "8", "--threads", "1", "--gifs", "0",
                 "-q"]) == 0
    out = capsys.readouterr().out
    assert "reused as it is" in out and "nan" not in out.split("run:")[0]
    np.testing.assert_array_equal(load_pixel_model(tmp_path / "again").infer(frames.images[:1], frames.actions[:1])[0],
                                  states)


@pytest.mark.parametrize("version", [1, 2])
def test_a_pixel_model_of_an_old_format_is_refused(tmp_path, version):
    import json
    import shutil

    from gnn_agent.models.pixel import load_pixel_model, pretrained_pixel_path
    from gnn_agent.training.checkpoint import CheckpointError

    old = tmp_path / "old"
    shutil.copytree(pretrained_pixel_path("avoid-discrete").parent, old)
    meta = json.loads((old / "pixel.json").read_text())
    (old / "pixel.json").write_text(json.dumps({**meta, "format_version": version}))
    with pytest.raises(CheckpointError, match="Train the GNN stage again"):
        load_pixel_model(old)


def test_a_pixel_model_infers_with_the_velocities_its_gnn_was_trained_on(tmp_path):
    """Format 3 (before the other balls' contacts were resolved) is read with them off, format 4 as its
    index says (a missing flag refused), and infer() and the tracker follow the model's flag."""
    import json
    import shutil

    from billiards_env import get_config
    from gnn_agent.models.pixel import load_pixel_model, pretrained_pixel_path
    from gnn_agent.training.checkpoint import CheckpointError

    old = tmp_path / "old"
    shutil.copytree(pretrained_pixel_path("avoid-discrete").parent, old)
    meta = json.loads((old / "pixel.json").read_text())
    (old / "pixel.json").write_text(json.dumps({**meta, "format_version": 3}))
    assert load_pixel_model(old).ball_contacts is False
    for flag in (True, False):
        (old / "pixel.json").write_text(json.dumps({**meta, "format_version": 4, "ball_contacts": flag}))
        assert load_pixel_model(old).ball_contacts is flag
    (old / "pixel.json").write_text(json.dumps({**meta, "format_version": 4}))
    with pytest.raises(CheckpointError, match="ball_contacts"):
        load_pixel_model(old)
    (old / "pixel.json").write_text(json.dumps({**meta, "format_version": 4, "ball_contacts": True}))
    model = load_pixel_model(old)
    ds = datasets.generate(get_config("avoid-discrete"), "random", 6, 60, seed=3, split="test")
    on = model.infer(ds.images, ds.actions)
    model.ball_contacts = False
    off = model.infer(ds.images, ds.actions)
    assert np.abs(on[..., :2] - off[..., :2]).max() == 0 and np.abs(on[..., 2:] - off[..., 2:]).max() > 0.05


def test_a_pixel_run_records_its_velocity_rule_and_a_resume_keeps_to_it(tmp_path):
    import json

    from gnn_agent.models.pixel import load_pixel_model

    data = _tiny_data(tmp_path / "data")
    _train_tiny(data, tmp_path / "run", ball_contacts=True)
    assert json.loads((tmp_path / "run" / "pixel.json").read_text())["ball_contacts"] is True
    assert load_pixel_model(tmp_path / "run").ball_contacts is True
    with pytest.raises(ValueError, match="pass --ball-contacts"):
        _train_tiny(data, tmp_path / "run", resume=True)
    _train_tiny(data, tmp_path / "run", resume=True, ball_contacts=True)


def test_a_resumed_run_refuses_gnn_stages_trained_on_other_velocities(tmp_path):
    import json

    from gnn_agent.training.pixel_trainer import PixelConfig, _check_resumed_index

    (tmp_path / "dynamics").mkdir()
    (tmp_path / "pixel.json").write_text(json.dumps({"format_version": 3}))
    with pytest.raises(ValueError, match="leave out --ball-contacts"):
        _check_resumed_index(tmp_path, PixelConfig(ball_contacts=True), resume=True)
    _check_resumed_index(tmp_path, PixelConfig(), resume=True)
    _check_resumed_index(tmp_path, PixelConfig(ball_contacts=True), resume=False)  # a fresh run starts over
    (tmp_path / "pixel.json").write_text(json.dumps({"format_version": 4, "ball_contacts": True}))
    _check_resumed_index(tmp_path, PixelConfig(ball_contacts=True), resume=True)
    with pytest.raises(ValueError, match="pass --ball-contacts"):
        _check_resumed_index(tmp_path, PixelConfig(), resume=True)


@pytest.mark.parametrize("preset,colors", [("avoid-continuous", "distinct"), ("avoid-discrete", "distinct"),
                                           ("avoid-discrete", "same")])
def test_shipped_pixel_models_load_by_name_and_track_a_test_sequence(preset, colors):
    from billiards_env import MAX_EPISODE_STEPS, get_config
    from gnn_agent.models.pixel import PRETRAINED_PIXEL, load_pixel_model, shipped_pixel_name

    name = shipped_pixel_name(preset, colors)
    assert name in PRETRAINED_PIXEL and name.startswith(preset)
    model = load_pixel_model(name)
    assert model.config == get_config(preset) and model.ball_colors == colors
    ds = datasets.generate(preset, "random", 4, MAX_EPISODE_STEPS, seed=123, split="test", ball_colors=colors)
    m = perception_metrics(model.infer(ds.images, ds.actions), ds.states)
    assert m["pos_err"] < 0.02 and m["swap_rate"] == 0.0  # docs/pixels.md, with margin
    assert m["vel_err"] < (0.08 if preset == "avoid-continuous" else 0.03)  # 0.056 / 0.014 / 0.016 here
    with pytest.raises(ValueError, match="no shipped pixel model"):
        shipped_pixel_name("avoid-continuous", "same")
