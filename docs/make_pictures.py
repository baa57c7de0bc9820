"""Draw the pictures of the package READMEs (docs/*.png); run from the checkout:

    .venv/bin/python docs/make_pictures.py

billiards-env.png: frames that the env itself renders (``render_mode="rgb_array"``)
along one episode of the crowded preset, the box outlined in grey around each.
gnn-agent.png: the shipped GNN's 10-step open-loop prediction (the planners'
horizon) beside the simulator's, from the env's reset state for seed 0 with
uniform random ego actions (matplotlib).
"""

from pathlib import Path

import gymnasium as gym
import imageio.v3 as iio
import numpy as np

import billiards_env  # noqa: F401  (registers the ids)

OUT = Path(__file__).resolve().parent


def env_strip(steps=(0, 8, 16, 24), size=160, pad=6) -> np.ndarray:
    env = gym.make("Billiards-AvoidCrowded-v0", render_mode="rgb_array", render_size=size, ball_policy="random")
    env.reset(seed=4)
    env.action_space.seed(4)
    frames = []
    for t in range(max(steps) + 1):
        if t in steps:
            frames.append(env.render())
        env.step(env.action_space.sample())
    tiles = []
    for f in frames:
        tile = np.full((size + 2 * pad, size + 2 * pad, 3), 255, np.uint8)  # white margin
        tile[pad - 2:pad + size + 2, pad - 2:pad + size + 2] = 150  # grey box outline
        tile[pad:pad + size, pad:pad + size] = f
        tiles.append(tile)
    return np.concatenate(tiles, axis=1)


def gnn_plot(path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import gnn_agent

    model = gnn_agent.load_pretrained("avoid-continuous")
    truth = gnn_agent.SimulatorModel("avoid-continuous")
    env = gym.make("Billiards-Avoid-v0")
    env.reset(seed=0)
    state = env.unwrapped.world.get_state()[None]
    actions = np.random.default_rng(0).uniform(-2, 2, size=(1, 10, 2))
    real, _ = truth.rollout(state, actions)
    pred, _ = model.rollout(state, actions)
    colors = ["#e00000", "#00a000", "#2858ff"]
    fig, ax = plt.subplots(figsize=(4.2, 4.2), dpi=110)
    for k, c in enumerate(colors):
        r = np.concatenate([state[0, k:k + 1, :2], real[0, :, k, :2]])
        p = np.concatenate([state[0, k:k + 1, :2], pred[0, :, k, :2]])
        ax.plot(r[:, 0], r[:, 1], "o-", color=c, lw=3, ms=4, alpha=0.35, label="simulator" if k == 0 else None)
        ax.plot(p[:, 0], p[:, 1], "x--", color=c, lw=1.2, ms=4, label="GNN" if k == 0 else None)
        ax.add_patch(plt.Circle(r[0], 1.0, color=c, alpha=0.25))
    ax.set(xlim=(0, 10), ylim=(0, 10), aspect="equal", xticks=[0, 5, 10], yticks=[0, 5, 10])
    ax.set_title("10 steps from one state: GNN prediction vs simulator", fontsize=9)
    ax.legend(loc="upper left", fontsize=8, frameon=False)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    iio.imwrite(OUT / "billiards-env.png", env_strip())
    gnn_plot(OUT / "gnn-agent.png")
    print("wrote", OUT / "billiards-env.png", OUT / "gnn-agent.png")
