"""Export a dataset to Minari, the Farama Foundation's format for offline RL.

Needs the optional extra: ``pip install "billiards-env[minari]"`` (Minari with
its HDF5 backend). Use it through :func:`billiards_env.datasets.export_minari`.

Each sequence i of the dataset becomes Minari episode i:

=====================  =====================================  ==========================================
Minari field           shape, dtype                           from
=====================  =====================================  ==========================================
``observations``       (T + 1, n, 4) float64                  ``initial_states[i]`` then ``states[i]``
``actions``            (T,) int64 (discrete) / (T, 2) float32 ``actions[i]`` (one-hot rows -> indices)
``rewards``            (T,) float32                           ``rewards[i, :, 0]``
``terminations``       (T,) bool                              ``dones[i, :, 0]`` (never set: nothing ends)
``truncations``        (T,) bool                              True at the last step: sequences are cut at T
=====================  =====================================  ==========================================

So Minari's convention (``actions[t]`` acts on ``observations[t]`` and leads to
``observations[t + 1]``) is the dataset's index convention shifted by the
reset state. The states keep their float64 values (bit-exact replay); the
Gymnasium env observes the same values as float32. With ``images=True`` the
observations are a Dict ``{"state", "pixels"}`` like ``observation_type="both"``,
stored without JPEG compression; the first frame (the reset state's) is drawn
with the same renderer that made the dataset's frames.

The environment recorded with the dataset is the Gymnasium id of the
dataset's preset with its ball policy and any config fields that differ from
the preset, so ``MinariDataset.recover_environment()`` rebuilds the world
that produced the data (after ``import billiards_env``).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

import numpy as np

from .adapters import ego_action_space, state_space
from .config import get_config
from .render import draw

if TYPE_CHECKING:  # pragma: no cover
    from .datasets import Dataset

INSTALL_HINT = 'Minari export needs the optional extra: pip install "billiards-env[minari]"'


def _import_minari():
    try:
        import minari
        from minari.data_collector import EpisodeBuffer
    except ImportError as exc:
        raise ImportError(f"{INSTALL_HINT} ({exc})") from exc
    return minari, EpisodeBuffer


def _env_spec(dataset: Dataset, images: bool, image_size: int | None):
    """The registered Gymnasium spec of the dataset's preset, with the arguments that made the data."""
    import gymnasium as gym

    from . import GYM_IDS

    meta = dataset.metadata
    preset = meta.get("preset")
    env_id = next((i for i, p in GYM_IDS.items() if p == preset), None)
    if env_id is None:
        return None
    base = get_config(preset).to_dict()
    overrides = {k: v for k, v in meta["config"].items() if base.get(k) != v}
    kwargs = {**gym.spec(env_id).kwargs, "ball_policy": meta.get("ball_policy", "passive"), **overrides}
    if images:
        kwargs.update(observation_type="both", image_size=image_size)
    return dataclasses.replace(gym.spec(env_id), kwargs=kwargs)


def _description(dataset: Dataset) -> str:
    m = dataset.metadata
    return (
        f"billiards-env dataset ({m.get('split')} split, preset {m.get('preset')}): {dataset.n_sequences} sequences "
        f"of {dataset.length} steps, ego policy {m.get('policy')}, ball policy {m.get('ball_policy')}, "
        f"seed {m.get('seed')}. Observations are the states [x, y, vx, vy] of every ball, ego first, as float64; "
        "the first one is the reset state. Sequences are cut at T (truncated), never terminated."
    )


def export_minari(
    dataset: Dataset,
    dataset_id: str,
    *,
    images: bool = False,
    description: str | None = None,
    author: str | None = None,
    author_email: str | None = None,
    code_permalink: str | None = None,
    data_format: str | None = None,
):
    """Write ``dataset`` as the local Minari dataset ``dataset_id`` and return the ``MinariDataset``.

    ``dataset_id`` follows Minari's ``(namespace/)(env_name/)dataset_name-v(version)``,
    e.g. ``"billiards/avoid-discrete/monte-carlo-v0"``; the files go under
    Minari's root (``MINARI_DATASETS_PATH``, default ``~/.minari/datasets``) and
    load with ``minari.load_dataset(dataset_id)``. ``images=True`` adds the
    frames (the dataset must have them). ``author``, ``author_email`` and
    ``code_permalink`` go into Minari's metadata (it warns when they are missing).
    """
    from . import __version__

    minari, EpisodeBuffer = _import_minari()
    if dataset.initial_states is None:
        raise ValueError("Minari episodes start from the reset state: this dataset has no initial_states "
                         "(imported from STOVE's layout?)")
    if images and dataset.images is None:
        raise ValueError("images=True needs a dataset with images (generated without --no-images)")
    cfg = dataset.config
    discrete = cfg.action_mode == "discrete"
    states = state_space(cfg)
    obs_space = type(states)(states.low.astype(np.float64), states.high.astype(np.float64), dtype=np.float64)
    image_size = dataset.images.shape[2] if images else None
    first_frames = None
    if images:
        import gymnasium as gym

        pixels = gym.spaces.Box(0, 255, (image_size, image_size, 3), dtype=np.uint8)
        obs_space = gym.spaces.Dict({"state": obs_space, "pixels": pixels})
        first_frames = draw(dataset.initial_states[..., :2], cfg.radius, cfg.size, image_size)

    episodes = []
    for i in range(dataset.n_sequences):
        observations: Any = np.concatenate([dataset.initial_states[i][None], dataset.states[i]]).astype(np.float64)
        if images:
            frames = np.concatenate([first_frames[i][None], dataset.images[i]])
            observations = {"state": observations, "pixels": frames}
        actions = dataset.actions[i].argmax(axis=-1).astype(np.int64) if discrete else dataset.actions[i]
        terminations = dataset.dones[i, :, 0].astype(bool)
        truncations = np.zeros_like(terminations)
        truncations[-1] = not terminations[-1]
        episodes.append(EpisodeBuffer(id=i, observations=observations, actions=actions,
                                      rewards=dataset.rewards[i, :, 0], terminations=terminations,
                                      truncations=truncations))

    kwargs = {"data_format": data_format} if data_format else {}
    spec = _env_spec(dataset, images, image_size)
    return minari.create_dataset_from_buffers(
        dataset_id,
        episodes,
        env=spec,
        eval_env=spec,
        action_space=ego_action_space(cfg),
        observation_space=obs_space,
        algorithm_name=f"billiards-env scripted ego policy {dataset.metadata.get('policy')!r}",
        author=author,
        author_email=author_email,
        code_permalink=code_permalink,
        description=description or _description(dataset),
        requirements=[f"billiards-env>={__version__}"] if "unknown" not in __version__ else None,
        jpeg_encoding=False,
        **kwargs,
    )
