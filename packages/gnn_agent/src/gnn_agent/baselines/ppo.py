"""PPO from stable-baselines3 on the Gymnasium view: state observations (flattened,
``MlpPolicy``) or pixels (``observation="pixels"``: the env's 32x32x3 frames, ``CnnPolicy``
with :class:`~gnn_agent.baselines.cnn.SmallCNN`, the model-free baseline STOVE compared
against).

Training runs ``n_envs`` environments in subprocesses (``SubprocVecEnv``),
evaluates with ``EvalCallback`` (best model and ``evaluations.npz`` in the run
directory) and checkpoints periodically with ``CheckpointCallback`` (SB3's zip
format, for resuming with SB3). The final policy is also exported as
safetensors + JSON, which :class:`PPOPolicy` loads without unpickling, so a
trained PPO runs through the same evaluation as the MPC policies.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_bytes
from safetensors.torch import save as save_bytes

from billiards_env import GYM_IDS
from billiards_env.render import BALL_COLOR_SCHEMES

from ..storage import remove_stale_blobs, sha256_bytes, write_blob, write_json
from ..training.checkpoint import CheckpointError

PRESET_IDS = {preset: env_id for env_id, preset in GYM_IDS.items()}
POLICY_FORMAT = "gnn-agent-ppo-policy"
#: 2: the weights file is named by its hash and the JSON keeps that hash
POLICY_FORMAT_VERSION = 2


#: what PPO observes: the ball states (flattened) or the rendered frames
OBSERVATIONS = ("state", "pixels")
#: frames PPO from pixels sees at once (SB3's ``VecFrameStack``): one frame shows no velocity
FRAME_STACK = 4
#: PPO's settings unless ``ppo_kwargs`` says otherwise (``n_steps``: per env). Pixels: as states,
#: with rl-baselines3-zoo's Atari PPO settings for images (4 epochs, learning rate 2.5e-4, clip 0.1,
#: entropy 0.01; constant rates here)
PPO_DEFAULTS: dict[str, dict[str, Any]] = {
    "state": {"n_steps": 1024, "batch_size": 256},
    "pixels": {"n_steps": 1024, "batch_size": 256, "n_epochs": 4, "learning_rate": 2.5e-4, "clip_range": 0.1,
               "ent_coef": 0.01},
}


def _env_factory(preset: str, seed: int, ball_policy: str, observation: str = "state", ball_colors: str = "distinct"):
    def make():
        from stable_baselines3.common.monitor import Monitor

        import billiards_env  # noqa: F401  (registers the ids in a subprocess)

        with warnings.catch_warnings():
            # v0 (STOVE's contact rule, as the paper's datasets) on purpose: not the v1 that Gymnasium suggests
            warnings.filterwarnings("ignore", message=".*is out of date", category=DeprecationWarning)
            env = gym.make(PRESET_IDS[preset], ball_policy=ball_policy, observation_type=observation,
                           ball_colors=ball_colors)
        env = Monitor(gym.wrappers.FlattenObservation(env) if observation == "state" else env)
        env.reset(seed=seed)
        env.action_space.seed(seed)
        return env

    return make


def make_vec_env(preset: str, n_envs: int = 2, seed: int = 0, ball_policy: str = "passive", observation: str = "state",
                 ball_colors: str = "distinct"):
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    if preset not in PRESET_IDS:
        raise ValueError(f"unknown preset {preset!r}; choose one of {sorted(PRESET_IDS)}")
    if observation not in OBSERVATIONS:
        raise ValueError(f"unknown observation {observation!r}; choose one of {list(OBSERVATIONS)}")
    fns = [_env_factory(preset, seed + i, ball_policy, observation, ball_colors) for i in range(n_envs)]
    venv = SubprocVecEnv(fns, start_method="spawn") if n_envs > 1 else DummyVecEnv(fns)
    if observation == "pixels":
        from stable_baselines3.common.vec_env import VecFrameStack

        venv = VecFrameStack(venv, FRAME_STACK, channels_order="last")
    return venv


class _Clock:
    """Training seconds over every call that led to a policy (carried in the SB3 zips)."""

    def __init__(self, before: float = 0.0) -> None:
        self.before, self.t0 = before, time.perf_counter()

    def start(self) -> None:
        self.t0 = time.perf_counter()

    def seconds(self) -> float:
        return self.before + time.perf_counter() - self.t0


def _callbacks(out: Path, preset: str, timesteps: int, start: int, clock: _Clock, eval_env, *, observation: str,
               ball_colors: str, n_envs: int,
               eval_freq: int, eval_episodes: int, checkpoint_freq: int, progress: bool, snapshots) -> list:
    from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback

    class Clock(BaseCallback):
        """Keeps ``model.train_seconds`` current, so that every checkpoint zip carries it."""

        def _on_step(self) -> bool:
            self.model.train_seconds = clock.seconds()
            return True

    class Progress(BaseCallback):
        def _on_training_start(self) -> None:
            from tqdm import tqdm

            self.bar = tqdm(total=timesteps, desc=f"PPO {preset}", unit="step", disable=not progress)

        def _on_step(self) -> bool:
            self.bar.n = self.num_timesteps
            self.bar.refresh()
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    class Snapshots(BaseCallback):
        """Export when a budget is collected AND trained on: at the start of the next rollout
        (after PPO's update), which is the policy ``learn(total_timesteps=budget)`` returns."""

        def _on_training_start(self) -> None:
            self.todo = sorted(b for b in set(snapshots) if start < b <= timesteps)

        def _export_due(self) -> None:
            while self.todo and self.num_timesteps >= self.todo[0]:
                export_policy(self.model, out / f"snapshot-{self.todo[0]}", preset=preset, observation=observation,
                              ball_colors=ball_colors, timesteps=int(self.num_timesteps), train_seconds=clock.seconds())
                self.todo.pop(0)

        def _on_rollout_start(self) -> None:
            self._export_due()

        def _on_step(self) -> bool:
            return True

        def _on_training_end(self) -> None:
            self._export_due()

    return [
        Clock(),
        EvalCallback(eval_env, n_eval_episodes=eval_episodes, eval_freq=max(eval_freq // n_envs, 1),
                     best_model_save_path=str(out), log_path=str(out), deterministic=True, verbose=0),
        CheckpointCallback(save_freq=max(checkpoint_freq // n_envs, 1), save_path=str(out / "checkpoints"),
                           name_prefix="ppo"),
        Progress(),
        Snapshots(),
    ]


def _policy(observation: str) -> tuple[str, dict[str, Any]]:
    """SB3's policy name and ``policy_kwargs`` for an observation (one source for training and loading)."""
    if observation == "pixels":
        from .cnn import SmallCNN

        return "CnnPolicy", {"features_extractor_class": SmallCNN}
    return "MlpPolicy", {}


def _quiet(model):
    """No SB3 log output at all: SB3's default logger (``configure(None)``) makes an empty
    ``SB3-<date>`` folder in the temp directory on every ``learn``."""
    from stable_baselines3.common.logger import Logger

    if model.tensorboard_log is None:
        model.set_logger(Logger(None, []))
    return model


def _load_or_create(out: Path, venv, *, seed: int, resume: bool, tensorboard: bool, progress: bool,
                    ppo_kwargs: dict[str, Any] | None, observation: str = "state", ball_colors: str = "distinct"):
    """-> (model, seconds of training it carries): the newest checkpoint with ``resume``, else a new PPO.
    The model carries ``ball_colors`` in its zips, and a resume with other colours is refused (both
    schemes' frames have the same space, so SB3 would take them)."""
    from stable_baselines3 import PPO

    log_dir = str(out / "tensorboard") if tensorboard else None
    latest = latest_checkpoint(out) if resume else None
    if latest is None:
        name, policy_kwargs = _policy(observation)
        kwargs = {**PPO_DEFAULTS[observation], **(ppo_kwargs or {})}
        kwargs["policy_kwargs"] = {**policy_kwargs, **kwargs.get("policy_kwargs", {})}
        model = PPO(name, venv, seed=seed, verbose=0, tensorboard_log=log_dir, **kwargs)
    else:
        model = PPO.load(latest, env=venv, device="cpu", tensorboard_log=log_dir)
        trained_on = getattr(model, "ball_colors", None)  # None: a zip from before the colours were kept
        if trained_on not in (None, ball_colors):
            raise ValueError(f"{latest} was trained on {trained_on!r} ball colours; resume it with "
                             f"--ball-colors {trained_on}")
        if progress:
            print(f"resuming {latest} at step {model.num_timesteps:,}")
    model.ball_colors = ball_colors
    return _quiet(model), float(getattr(model, "train_seconds", 0.0))


def train_ppo(
    preset: str,
    timesteps: int,
    out: str | os.PathLike,
    *,
    seed: int = 0,
    n_envs: int = 2,
    ball_policy: str = "passive",
    eval_freq: int = 10_000,
    eval_episodes: int = 10,
    checkpoint_freq: int = 50_000,
    tensorboard: bool = False,
    progress: bool = True,
    ppo_kwargs: dict[str, Any] | None = None,
    snapshots: list[int] | tuple[int, ...] = (),
    resume: bool = False,
    observation: str = "state",
    ball_colors: str = "distinct",
) -> Path:
    """Train PPO for ``timesteps`` env steps; returns the exported policy's JSON path.

    ``snapshots``: also export the policy as ``snapshot-STEPS.json`` (and its weights)
    as soon as that many env steps were collected (PPO's learning curve from one
    run; each snapshot's JSON records the steps and the training seconds so far).
    ``resume``: continue from the newest of ``interrupted.zip`` (written on
    Ctrl-C), ``final.zip`` and the periodic checkpoints in ``out``, up to
    ``timesteps`` in all (the environments start new episodes, so this is not
    bit-identical to an uninterrupted run). ``train_seconds`` counts every call that
    led to the policy: it travels in the SB3 zips as the model attribute ``train_seconds``.
    ``observation``: ``"state"`` or ``"pixels"`` (:data:`OBSERVATIONS`); a resumed run keeps
    the observation of its checkpoint (SB3 refuses an env whose spaces differ).
    ``ball_colors``: how the frames draw the other balls (``"same"``: hard mode, the render
    option of the Gymnasium view); it is recorded in the policy's JSON, and the evaluation refuses
    a pixel policy on frames of other colours.
    """
    if timesteps < 1 or n_envs < 1:
        raise ValueError("timesteps and n_envs must be >= 1")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    venv = make_vec_env(preset, n_envs, seed, ball_policy, observation, ball_colors)
    from ..evaluation import EVAL_SEED_OFFSET

    eval_env = make_vec_env(preset, 1, seed + EVAL_SEED_OFFSET, ball_policy, observation, ball_colors)
    model, before = _load_or_create(out, venv, seed=seed, resume=resume, tensorboard=tensorboard, progress=progress,
                                    ppo_kwargs=ppo_kwargs, observation=observation, ball_colors=ball_colors)
    start, clock = int(model.num_timesteps), _Clock(before)
    callbacks = _callbacks(out, preset, timesteps, start, clock, eval_env, observation=observation,
                           ball_colors=ball_colors, n_envs=n_envs,
                           eval_freq=eval_freq,
                           eval_episodes=eval_episodes, checkpoint_freq=checkpoint_freq, progress=progress,
                           snapshots=snapshots)
    try:
        with warnings.catch_warnings():
            # a 1-process evaluation env beside the SubprocVecEnv is intended
            warnings.filterwarnings("ignore", message="Training and eval env are not of the same type")
            clock.start()
            model.learn(total_timesteps=max(timesteps - start, 0), callback=callbacks, reset_num_timesteps=start == 0)
            model.train_seconds = clock.seconds()
    except KeyboardInterrupt:
        model.train_seconds = clock.seconds()
        model.save(out / "interrupted")
        print(f"interrupted at step {model.num_timesteps:,}: saved {out / 'interrupted.zip'}; "
              "continue with --resume")
        raise
    finally:
        venv.close()
        eval_env.close()
    model.save(out / "final")
    (out / "interrupted.zip").unlink(missing_ok=True)  # superseded: --resume must not go back to it
    return export_policy(model, out / "policy", preset=preset, timesteps=int(model.num_timesteps),
                         train_seconds=model.train_seconds, observation=observation, ball_colors=ball_colors)


def latest_checkpoint(out: str | os.PathLike) -> Path | None:
    """The newest SB3 zip a run left: ``interrupted.zip``, ``final.zip`` or ``checkpoints/ppo_*_steps.zip``."""
    out = Path(out)
    found = [p for p in [out / "interrupted.zip", out / "final.zip", *out.glob("checkpoints/ppo_*_steps.zip")]
             if p.is_file()]
    return max(found, key=lambda p: p.stat().st_mtime_ns) if found else None


#: a CnnPolicy's actor and critic share ``features_extractor``; its state dict repeats those tensors
#: under these names, which safetensors refuses to store twice (loading fills them through the alias)
_SHARED_ALIASES = ("pi_features_extractor.", "vf_features_extractor.")


def export_policy(model, path: str | os.PathLike, **info: Any) -> Path:
    """The policy network as safetensors + JSON (spaces, architecture, the weights' hash), one
    atomic unit: the weights file is named by its hash, the JSON replaced last."""
    path = Path(path)
    directory, stem = path.parent, path.name
    data = save_bytes({k: v.detach().cpu().contiguous() for k, v in model.policy.state_dict().items()
                       if not k.startswith(_SHARED_ALIASES)})
    weights, sha = write_blob(directory, stem, ".safetensors", data)
    space = model.action_space
    meta = {
        "format": POLICY_FORMAT,
        "format_version": POLICY_FORMAT_VERSION,
        "obs_dim": int(np.prod(model.observation_space.shape)),
        "obs_shape": [int(d) for d in model.observation_space.shape],
        "frame_stack": FRAME_STACK if info.get("observation") == "pixels" else 1,
        "action": {"type": "discrete", "n": int(space.n)} if isinstance(space, gym.spaces.Discrete)
        else {"type": "box", "low": space.low.tolist(), "high": space.high.tolist()},
        "weights": weights,
        "weights_sha256": sha,
        **info,
    }
    js = write_json(path.with_suffix(".json"), meta)
    remove_stale_blobs(directory, stem, {weights})
    return js


def read_policy_meta(path: str | os.PathLike) -> dict[str, Any]:
    """The JSON of an exported policy, every field checked (CheckpointError naming the first bad one)."""
    path = Path(path)
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such policy") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{path}: policy config is not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != POLICY_FORMAT:
        raise CheckpointError(f"{path}: not an exported PPO policy")
    if meta.get("format_version") != POLICY_FORMAT_VERSION:
        raise CheckpointError(f"{path}: PPO policy format {meta.get('format_version')!r}; this gnn-agent reads "
                              f"format {POLICY_FORMAT_VERSION} only: export it again (`gnn-agent ppo train --resume`)")

    def bad(field: str, want: str):
        return CheckpointError(f"{path}: {field} must be {want}, got {meta.get(field)!r}")

    def count(x: object) -> bool:
        return isinstance(x, int) and not isinstance(x, bool) and x >= 1

    if not count(meta.get("obs_dim")):
        raise bad("obs_dim", "a positive int")
    meta.setdefault("observation", "state")  # policies exported before PPO from pixels
    meta.setdefault("obs_shape", [meta["obs_dim"]])
    if meta["observation"] not in OBSERVATIONS:
        raise bad("observation", f"one of {list(OBSERVATIONS)}")
    meta.setdefault("frame_stack", 1)
    meta.setdefault("ball_colors", "distinct")  # policies exported before hard mode's PPO
    if meta["ball_colors"] not in BALL_COLOR_SCHEMES:
        raise bad("ball_colors", f"one of {list(BALL_COLOR_SCHEMES)}")
    if not count(meta["frame_stack"]):
        raise bad("frame_stack", "a positive int")
    shape = meta["obs_shape"]
    if not (isinstance(shape, list) and all(count(d) for d in shape) and int(np.prod(shape)) == meta["obs_dim"]
            and len(shape) == (3 if meta["observation"] == "pixels" else 1)):
        raise bad("obs_shape", "the observation's shape (CxHxW for pixels), obs_dim values in all")
    a = meta.get("action")
    box = isinstance(a, dict) and a.get("type") == "box" and all(
        isinstance(a.get(k), list) and len(a[k]) >= 1 and all(isinstance(x, int | float) for x in a[k])
        for k in ("low", "high")) and len(a["low"]) == len(a["high"])
    if not (box or isinstance(a, dict) and a.get("type") == "discrete" and count(a.get("n"))):
        raise bad("action", "{'type': 'discrete', 'n': N} or {'type': 'box', 'low': [...], 'high': [...]}")
    name = meta.get("weights")
    if not isinstance(name, str) or Path(name).name != name or name.startswith(".") or \
            not name.endswith(".safetensors"):
        raise bad("weights", "a .safetensors file name beside the JSON")
    sha = meta.get("weights_sha256")
    if not (isinstance(sha, str) and len(sha) == 64 and all(c in "0123456789abcdef" for c in sha)):
        raise bad("weights_sha256", "64 hex digits")
    for key in ("timesteps",):
        if not (isinstance(meta.get(key), int) and meta[key] >= 0):
            raise bad(key, "an int >= 0")
    if not (isinstance(meta.get("train_seconds"), int | float) and meta["train_seconds"] >= 0):
        raise bad("train_seconds", "a number >= 0")
    return meta


class PPOPolicy:
    """A trained PPO policy with ``predict(obs, deterministic=True) -> (action, None)``.

    ``obs``: one (n, 4) state observation or a batch (K, n, 4); for a policy trained on
    pixels (``observation_type == "pixels"``), one HxWx3 uint8 frame or a batch (K, H, W, 3):
    the policy keeps the last ``frame_stack`` frames of each env as SB3's ``VecFrameStack``
    did in training (zeros before the episode's first frame), so call :meth:`reset` at every
    episode start and feed the frames in order.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        from stable_baselines3.common.policies import ActorCriticCnnPolicy, ActorCriticPolicy

        path = Path(path)
        meta = read_policy_meta(path)
        #: what the policy acts on (the evaluation builds its envs with this observation_type)
        self.observation_type = meta["observation"]
        a = meta["action"]
        act_space = (gym.spaces.Discrete(a["n"]) if a["type"] == "discrete"
                     else gym.spaces.Box(np.array(a["low"], np.float32), np.array(a["high"], np.float32)))
        _, kwargs = _policy(self.observation_type)
        if self.observation_type == "pixels":
            obs_space = gym.spaces.Box(0, 255, tuple(meta["obs_shape"]), np.uint8)
            self.policy = ActorCriticCnnPolicy(obs_space, act_space, lambda _: 0.0, **kwargs)
        else:
            obs_space = gym.spaces.Box(-np.inf, np.inf, (meta["obs_dim"],), np.float32)
            self.policy = ActorCriticPolicy(obs_space, act_space, lambda _: 0.0, **kwargs)
        weights = path.with_name(meta["weights"])
        try:
            data = weights.read_bytes()
        except FileNotFoundError:
            raise CheckpointError(f"{weights}: missing weights of the policy") from None
        if sha256_bytes(data) != meta["weights_sha256"]:
            raise CheckpointError(f"{weights}: does not match its policy config (corrupt or from another export)")
        try:
            missing, unexpected = self.policy.load_state_dict(load_bytes(data), strict=False)
            if unexpected or any(not k.startswith(_SHARED_ALIASES) for k in missing):
                raise ValueError(f"missing {missing}, unexpected {unexpected}")
        except (SafetensorError, RuntimeError, ValueError) as exc:
            raise CheckpointError(f"{path}: weights do not fit the policy config ({exc})") from None
        self.policy.set_training_mode(False)
        self.meta = meta
        #: the colours of the frames a pixel policy was trained on (None for states)
        self.ball_colors = meta["ball_colors"] if self.observation_type == "pixels" else None
        self.frames: np.ndarray | None = None  # (K, H, W, 3 * frame_stack), newest frame last

    def reset(self) -> None:
        self.frames = None

    def _stack(self, frames: np.ndarray) -> np.ndarray:
        """Push one frame per env; -> the stacked frames the network takes."""
        k, c = self.meta["frame_stack"], frames.shape[-1]
        if self.frames is None or self.frames.shape[0] != frames.shape[0]:
            self.frames = np.zeros((*frames.shape[:-1], c * k), np.uint8)
        self.frames = np.concatenate([self.frames[..., c:], frames], axis=-1)
        return self.frames

    def predict(self, obs: np.ndarray, state: Any = None, episode_start: Any = None, deterministic: bool = True):
        if self.observation_type == "pixels":
            obs = np.asarray(obs, dtype=np.uint8)
            single = obs.ndim == 3
            batch = self._stack(obs[None] if single else obs)  # SB3 moves HxWxC to its CxHxW space itself
        else:
            obs = np.asarray(obs, dtype=np.float32)
            single = obs.ndim == 2
            batch = obs.reshape(1 if single else obs.shape[0], -1)
        with torch.no_grad():
            actions, _ = self.policy.predict(batch, deterministic=deterministic)
        return (actions[0] if single else actions), None
