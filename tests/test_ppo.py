"""The PPO baseline: trains, saves, loads, and runs through the common evaluation."""

import json
import time

import numpy as np
import pytest

import gnn_agent.baselines.ppo as ppo
from gnn_agent.baselines.ppo import PPOPolicy, train_ppo
from gnn_agent.cli import main
from gnn_agent.evaluation import run_episodes
from gnn_agent.training import CheckpointError


@pytest.mark.parametrize("preset", ["avoid-continuous", "avoid-discrete"])
def test_ppo_trains_saves_and_loads(preset, tmp_path):
    path = train_ppo(preset, 512, tmp_path, n_envs=2, eval_freq=256, eval_episodes=1, checkpoint_freq=256,
                     progress=False, ppo_kwargs={"n_steps": 128, "batch_size": 64, "n_epochs": 1},
                     snapshots=[256])
    meta = json.loads(path.read_text())
    assert meta["timesteps"] >= 512 and meta["preset"] == preset and meta["train_seconds"] > 0
    snap = json.loads((tmp_path / "snapshot-256.json").read_text())
    # exported after the update on the first 256 samples, as learn(total_timesteps=256) would return it
    assert snap["timesteps"] == 256 and 0 < snap["train_seconds"] < meta["train_seconds"]
    from stable_baselines3 import PPO as SB3PPO

    untrained = SB3PPO("MlpPolicy", ppo.make_vec_env(preset, 1), seed=0).policy.state_dict()
    early, late = PPOPolicy(tmp_path / "snapshot-256.json"), PPOPolicy(path)
    for other in (untrained, late.policy.state_dict()):  # neither the start nor the end of the run
        assert any(not np.array_equal(a.detach().numpy(), b.detach().numpy()) for a, b in
                   zip(early.policy.state_dict().values(), other.values()))
    assert (tmp_path / "final.zip").is_file() and (tmp_path / "best_model.zip").is_file()
    assert (tmp_path / "evaluations.npz").is_file() and list((tmp_path / "checkpoints").glob("ppo_*.zip"))

    from stable_baselines3 import PPO

    sb3 = PPO.load(tmp_path / "final.zip", device="cpu")
    ours = PPOPolicy(path)  # from safetensors, no unpickling
    obs = np.random.default_rng(0).uniform(1, 9, size=(5, 3, 4)).astype(np.float32)
    a_sb3, _ = sb3.predict(obs.reshape(5, -1), deterministic=True)
    a_ours, _ = ours.predict(obs)
    np.testing.assert_array_equal(a_sb3, a_ours)
    single, _ = ours.predict(obs[0])
    np.testing.assert_allclose(single, a_ours[0], atol=1e-5)
    result = run_episodes(ours, preset, 2, seed=0, batch=2, steps=20)
    assert result.rates.shape == (2,)


def test_ppo_eval_cli(tmp_path, capsys):
    path = train_ppo("avoid-discrete", 256, tmp_path / "run", n_envs=1, eval_freq=10_000, progress=False,
                     ppo_kwargs={"n_steps": 128, "batch_size": 64, "n_epochs": 1})
    assert main(["ppo", "eval", "--model", str(path), "--preset", "avoid-discrete", "--episodes", "2", "--batch", "2",
                 "--out", str(tmp_path / "eval"), "-q"]) == 0
    assert "| ppo |  | 2 |" in (tmp_path / "eval" / "table.md").read_text()
    assert main(["evaluate", "--policy", "ppo", "--out", str(tmp_path / "x")]) == 2
    assert "--ppo-model" in capsys.readouterr().err
    # policy.json keeps the hash of its weights: a flipped bit is refused, as is a missing or bad field
    meta = json.loads(path.read_text())
    assert len(meta["weights_sha256"]) == 64 and meta["weights"].startswith("policy-")
    weights = path.with_name(meta["weights"])
    data = bytearray(weights.read_bytes())
    data[len(data) // 2] ^= 0x01
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="does not match its policy config"):
        PPOPolicy(path)
    for key, value, match in (("obs_dim", None, "obs_dim must be a positive int"),
                              ("weights", "../policy.safetensors", "weights must be a .safetensors file name"),
                              ("action", {"type": "box"}, "action must be"),
                              ("format_version", None, "PPO policy format None")):
        broken = {**meta, key: value} if value is not None or key != "obs_dim" else \
            {k: v for k, v in meta.items() if k != key}
        path.write_text(json.dumps(broken))
        with pytest.raises(CheckpointError, match=match):
            PPOPolicy(path)


def test_ppo_resume_continues_from_the_interrupted_checkpoint(tmp_path, monkeypatch):
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    small = {"n_steps": 64, "batch_size": 32, "n_epochs": 1}

    class CtrlC(BaseCallback):  # a Ctrl-C after 128 steps
        def _on_step(self):
            if self.num_timesteps >= 128:
                raise KeyboardInterrupt
            return True

    original = PPO.learn
    monkeypatch.setattr(PPO, "learn", lambda self, total_timesteps, callback=None, **kw:
                        original(self, total_timesteps, callback=[*callback, CtrlC()], **kw))
    with pytest.raises(KeyboardInterrupt):
        train_ppo("avoid-discrete", 512, tmp_path, n_envs=1, eval_freq=10_000, progress=False, ppo_kwargs=small)
    monkeypatch.setattr(PPO, "learn", original)
    assert (tmp_path / "interrupted.zip").is_file() and not (tmp_path / "policy.json").exists()
    interrupted = PPO.load(tmp_path / "interrupted.zip")
    assert interrupted.num_timesteps == 128 and interrupted.train_seconds > 0
    interrupted.train_seconds = 1000.0  # as if the first call had taken 1000 s
    interrupted.save(tmp_path / "interrupted")
    t0 = time.perf_counter()
    path = train_ppo("avoid-discrete", 512, tmp_path, n_envs=1, eval_freq=10_000, progress=False, ppo_kwargs=small,
                     resume=True)
    meta = json.loads(path.read_text())
    assert meta["timesteps"] == 512  # 128 before the interruption + 384 after it
    # the training time counts both calls: the first call's seconds carry over in the zip
    assert 1000.0 < meta["train_seconds"] < 1000.0 + (time.perf_counter() - t0)
    assert PPO.load(tmp_path / "final.zip").train_seconds == pytest.approx(meta["train_seconds"])
    assert not (tmp_path / "interrupted.zip").exists()  # superseded by final.zip
    assert ppo.latest_checkpoint(tmp_path) == tmp_path / "final.zip"


def test_ppo_from_pixels_replays_the_frame_stack_of_training(tmp_path, monkeypatch):
    """PPO on 4 stacked 32x32 frames: the exported policy keeps the same frame history as SB3's
    VecFrameStack did (zeros before an episode's first frame) and gives the same action
    distribution as the SB3 model on it, frame by frame, across an episode boundary."""
    import tempfile

    import torch
    from stable_baselines3 import PPO as SB3PPO

    temp = tmp_path / "temp"
    temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp))  # where SB3's default logger makes SB3-<date> folders

    path = train_ppo("avoid-discrete", 128, tmp_path, n_envs=1, eval_freq=10_000, progress=False,
                     ppo_kwargs={"n_steps": 64, "batch_size": 32, "n_epochs": 1}, observation="pixels")
    assert not list(temp.glob("SB3-*"))  # training logs nothing unless asked (tensorboard)
    meta = json.loads(path.read_text())
    assert (meta["observation"], meta["obs_shape"], meta["frame_stack"]) == ("pixels", [12, 32, 32], 4)
    ours = PPOPolicy(path)
    assert ours.observation_type == "pixels"
    sb3 = SB3PPO.load(tmp_path / "final.zip", device="cpu")
    venv = ppo.make_vec_env("avoid-discrete", 1, seed=3, observation="pixels")  # the training wrappers

    def logits(policy, stacked):  # stacked: (1, 32, 32, 12) as VecFrameStack gives it
        with torch.no_grad():
            obs, _ = policy.obs_to_tensor(stacked)
            return policy.get_distribution(obs).distribution.logits.numpy()

    stacked, ours_frames, ends = venv.reset(), [], 0
    ours.reset()
    for _ in range(130):  # an episode is 100 steps: the stack restarts once
        action, _ = ours.predict(stacked[0, ..., -3:])  # the newest frame only
        ours_frames.append(ours.frames.copy())
        np.testing.assert_array_equal(ours.frames, stacked)
        np.testing.assert_allclose(logits(ours.policy, ours.frames), logits(sb3.policy, stacked), atol=1e-5)
        stacked, _, done, _ = venv.step(np.array([action]))
        if done[0]:
            ends += 1
            ours.reset()
    assert ends == 1 and not ours_frames[0][..., :9].any() and ours_frames[5][..., :9].any()
    venv.close()
    result = run_episodes(ours, "avoid-discrete", 2, seed=0, batch=2, steps=5)  # pixel envs, from the policy
    assert result.rates.shape == (2,)
    with pytest.raises(ValueError, match="unknown observation"):
        ppo.make_vec_env("avoid-discrete", 1, observation="rgb")


def test_ppo_from_pixels_in_hard_mode_trains_on_same_coloured_frames_and_says_so(tmp_path, monkeypatch):
    """``ppo train --ball-colors same`` builds its training and evaluation envs with hard mode's
    frames, records the colours in policy.json and the snapshots, resumes only with the same
    colours, and the evaluation refuses the policy on frames of the other scheme (and the reverse)."""
    from gnn_agent.evaluation import make_policy

    same = ppo.make_vec_env("avoid-discrete", 1, seed=3, observation="pixels", ball_colors="same")
    distinct = ppo.make_vec_env("avoid-discrete", 1, seed=3, observation="pixels")
    a, b = same.reset()[0, ..., -3:], distinct.reset()[0, ..., -3:]
    same.close()
    distinct.close()
    assert a.shape == b.shape == (32, 32, 3) and not np.array_equal(a, b)  # the same start, other colours
    assert len(np.unique(a.reshape(-1, 3), axis=0)) < len(np.unique(b.reshape(-1, 3), axis=0))

    built, make = [], ppo.make_vec_env

    def spy(*args, **kwargs):
        built.append(args[5] if len(args) > 5 else kwargs.get("ball_colors"))
        return make(*args, **kwargs)

    monkeypatch.setattr(ppo, "make_vec_env", spy)
    monkeypatch.setitem(ppo.PPO_DEFAULTS, "pixels", {**ppo.PPO_DEFAULTS["pixels"], "n_steps": 64, "batch_size": 32,
                                                      "n_epochs": 1})
    run = tmp_path / "same"
    assert main(["ppo", "train", "--preset", "avoid-discrete", "--observation", "pixels", "--ball-colors", "same",
                 "--timesteps", "64", "--envs", "1", "--out", str(run), "-q"]) == 0
    assert built == ["same", "same"]  # the training and the evaluation envs
    path = run / "policy.json"
    assert json.loads(path.read_text())["ball_colors"] == "same"
    with pytest.raises(ValueError, match="trained on 'same' ball colours; resume it with --ball-colors same"):
        train_ppo("avoid-discrete", 128, run, n_envs=1, progress=False, observation="pixels", resume=True)
    snap = train_ppo("avoid-discrete", 128, tmp_path / "snap", n_envs=1, eval_freq=10_000, progress=False,
                     observation="pixels", ball_colors="same", snapshots=(64,))
    assert json.loads((tmp_path / "snap" / "snapshot-64.json").read_text())["ball_colors"] == "same"
    policy = make_policy("ppo", "avoid-discrete", ppo_model=snap, ball_colors="same")
    assert policy.ball_colors == "same"
    assert run_episodes(policy, "avoid-discrete", 1, steps=2).rates.shape == (1,)  # its own colours by default
    with pytest.raises(ValueError, match="trained on 'same' ball colours, the evaluation renders 'distinct'"):
        run_episodes(policy, "avoid-discrete", 1, steps=2, ball_colors="distinct")
    assert main(["ppo", "eval", "--model", str(path), "--preset", "avoid-discrete", "--ball-colors", "same",
                 "--episodes", "2", "--batch", "2", "--out", str(tmp_path / "eval"), "-q", "--no-gifs"]) == 0
    assert "(same colours)" in (tmp_path / "eval" / "table.md").read_text()
    assert main(["ppo", "eval", "--model", str(path), "--preset", "avoid-discrete", "--episodes", "1",
                 "--out", str(tmp_path / "eval2"), "-q", "--no-gifs"]) == 2  # distinct frames: refused
    distinct_path = train_ppo("avoid-discrete", 64, tmp_path / "distinct", n_envs=1, eval_freq=10_000,
                              progress=False, observation="pixels")
    with pytest.raises(ValueError, match="trained on 'distinct' ball colours, the evaluation renders 'same'"):
        run_episodes(PPOPolicy(distinct_path), "avoid-discrete", 1, steps=2, ball_colors="same")
