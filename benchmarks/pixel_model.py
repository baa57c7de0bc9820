"""Figures of a pixel world model on held-out sequences (docs/pixels.md).

    python benchmarks/pixel_model.py --model RUN --data DIR [--sequences 50] [--first 0] [--windows 2000]
                                     [--against RUN2]

Perception (the image model alone, tracked): aligned position error after the
per-sequence matching on the first frames, identity-swap rate, velocity error, each
beside the CNN's positions without refinement (and the velocity beside the plain finite
difference). Prediction: 1/5/10-step position RMSE of pixel-model rollouts from
inferred states against the true states, beside the state GNN (the shipped model of
the action mode, or --state-model) rolled out from the true states of the same
windows, with a 95% interval of the ratio (a bootstrap over the test sequences, whose windows
overlap), and the 10-step frame MSE of the rendered rollouts beside the constant-velocity
baseline's. With --against, a second pixel model on the same windows (each from its own inferred
start states) and the paired ratio of the two models' RMSE, with its interval. True states are read
for scoring only. A few windows carry most of
the squared error, so on 200 windows the 10-step ratio's interval spans about -0.2 / +0.3 to -0.3 / +0.6
(docs/pixels.md).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from billiards_env import datasets
from billiards_env.stats import bootstrap_ratio_interval
from gnn_agent import load_model, load_pretrained
from gnn_agent.models.perception import encode_frames, estimate_states, track
from gnn_agent.models.pixel import load_pixel_model
from gnn_agent.training.metrics import constant_velocity
from gnn_agent.training.pixel_metrics import finite_difference_states, match_sequences, perception_metrics


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True, help="run directory of `gnn-agent train --model pixel`")
    ap.add_argument("--data", required=True, help="dataset directory (its test.npz) or a .npz")
    ap.add_argument("--sequences", type=int, default=50)
    ap.add_argument("--first", type=int, default=0, help="index of the first test sequence scored")
    ap.add_argument("--windows", type=int, default=2000, help="10-step windows for the prediction figures")
    ap.add_argument("--state-model", help="state GNN checkpoint (default: the shipped one of the action mode)")
    ap.add_argument("--against", help="a second pixel model: its rollouts on the same windows, paired with --model's")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    path = Path(args.data) / "test.npz" if Path(args.data).is_dir() else Path(args.data)
    ds = datasets.load(path)
    model = load_pixel_model(args.model)
    if not 0 <= args.first < ds.n_sequences:
        raise SystemExit(f"--first {args.first}: {path} has {ds.n_sequences} sequences")
    k = min(args.sequences, ds.n_sequences - args.first)
    use = slice(args.first, args.first + k)
    images, actions, true = ds.images[use], ds.actions[use], ds.states[use]
    t0 = time.perf_counter()
    inferred = model.infer(images, actions)
    seconds = time.perf_counter() - t0
    m = perception_metrics(inferred, true)
    cnn = perception_metrics(estimate_states(track(encode_frames(model.encoder, images, refine=0)),
                                             actions, ds.config, ball_contacts=model.ball_contacts), true)
    fd = perception_metrics(finite_difference_states(inferred[..., :2]), true)
    colors = ds.metadata.get("ball_colors", "distinct")
    print(f"{path} ({colors} colours), {k} sequences ({args.first}..{args.first + k - 1}) of {ds.length} frames, inference {seconds:.1f} s "
          f"({model.encoder.config.refine_steps} refinement steps; the other balls' contacts "
          f"{'resolved' if model.ball_contacts else 'not resolved'})")
    print("| figure | value | without refinement (the CNN's positions) | target |\n|---|---|---|---|")
    print(f"| aligned position error (box units) | {m['pos_err']:.4f} (RMSE {m['pos_rmse']:.4f}) | "
          f"{cnn['pos_err']:.4f} (RMSE {cnn['pos_rmse']:.4f}) | <= 0.05 |")
    print(f"| identity-swap rate (sequences) | {m['swap_rate']:.3f} | {cnn['swap_rate']:.3f} | <= 0.01 |")
    print(f"| velocity error vs true velocity | {m['vel_err']:.4f} | {cnn['vel_err']:.4f} | <= 0.05 |")
    print(f"| ... the plain finite difference of the positions instead | {fd['vel_err']:.4f} | | |")
    pos_true = true[..., :2]
    floor = np.linalg.norm(np.diff(pos_true, axis=1) - true[:, 1:, :, 2:], axis=-1).mean()
    best = np.linalg.norm(estimate_states(pos_true, actions, ds.config, ball_contacts=model.ball_contacts)
                          [:, 1:, :, 2:] - true[:, 1:, :, 2:], axis=-1).mean()
    print(f"| from the true positions: finite difference / the estimator, vs true velocity | "
          f"{floor:.4f} / {best:.4f} | | |")

    # prediction: windows starting at frame t >= 1 (frame 0 has no velocity of its own)
    h = 10
    rng = np.random.default_rng(0)
    seq = rng.integers(0, k, args.windows)
    start = rng.integers(1, ds.length - h, args.windows)
    def aligned_starts(states):  # ball i is slot perm[i]; -> the windows' start states in the balls' order
        perm = match_sequences(states[..., :2], true[..., :2])
        return perm, np.take_along_axis(states, perm[:, None, :, None], axis=2)[seq, start]

    perm, s0 = aligned_starts(inferred)
    acts = np.stack([actions[i, s + 1 : s + 1 + h] for i, s in zip(seq, start)])
    target = np.stack([true[i, s + 1 : s + 1 + h] for i, s in zip(seq, start)])
    pred, _ = model.rollout(s0, acts)
    state_gnn = load_model(args.state_model) if args.state_model else load_pretrained(f"avoid-{ds.config.action_mode}")
    pred_state, _ = state_gnn.rollout(true[seq, start], acts)

    def squared(p):  # (windows, steps): squared position error summed over the balls
        return ((p[..., :2] - target[..., :2]) ** 2).sum(-1).sum(-1)

    def rmse(p):
        return np.sqrt(squared(p).mean(axis=0) / n_balls)

    n_balls = target.shape[2]
    rp, rs = rmse(pred), rmse(pred_state)
    # per test sequence: the sums of its windows' squared errors, resampled in pairs
    groups, group_of = np.unique(seq, return_inverse=True)
    per_seq = []
    for p in (pred, pred_state):
        sums = np.zeros((len(groups), h))
        np.add.at(sums, group_of, squared(p))
        per_seq.append(sums)
    cv = constant_velocity(torch.as_tensor(s0), h, ds.config).numpy()
    rc = rmse(cv)
    print(f"\nprediction: {args.windows} windows of {h} steps from {k} test sequences")
    print("| steps | pixel model RMSE | state GNN RMSE (true start) | ratio [95% interval] | constant velocity "
          "(inferred start) |")
    print("|---|---|---|---|---|")
    for j in (1, 5, 10):
        lo, hi = bootstrap_ratio_interval(per_seq[0][:, j - 1], per_seq[1][:, j - 1])
        print(f"| {j} | {rp[j - 1]:.4f} | {rs[j - 1]:.4f} | {rp[j - 1] / rs[j - 1]:.2f} [{np.sqrt(lo):.2f}, "
              f"{np.sqrt(hi):.2f}] | {rc[j - 1]:.4f} |")
    if args.against:
        other = load_pixel_model(args.against)
        # the same image model and estimator infer the same states: only a different one infers again
        mine, theirs = model.encoder.state_dict(), other.encoder.state_dict()
        same = (other.ball_contacts == model.ball_contacts and mine.keys() == theirs.keys()
                and all(mine[k].shape == theirs[k].shape and torch.equal(mine[k], theirs[k]) for k in mine))
        pred_other, _ = other.rollout(aligned_starts(inferred if same else other.infer(images, actions))[1], acts)
        sums = np.zeros((len(groups), h))
        np.add.at(sums, group_of, squared(pred_other))
        ro = rmse(pred_other)
        print(f"\npaired with --against {args.against} on the same windows (RMSE ratio, model / against, "
              "95% interval over the test sequences):")
        print("| steps | model RMSE | against RMSE | ratio [95% interval] | against / state GNN |\n|---|---|---|---|---|")
        for j in (1, 5, 10):
            lo, hi = bootstrap_ratio_interval(per_seq[0][:, j - 1], sums[:, j - 1])
            print(f"| {j} | {rp[j - 1]:.4f} | {ro[j - 1]:.4f} | {rp[j - 1] / ro[j - 1]:.3f} [{np.sqrt(lo):.3f}, "
                  f"{np.sqrt(hi):.3f}] | {ro[j - 1] / rs[j - 1]:.2f} |")
    frames = np.stack([images[i, s + 1 : s + 1 + h] for i, s in zip(seq, start)]).astype(np.float64) / 255
    # the rendered rollout, its slots back in the model's own order
    inv = np.argsort(perm[seq], axis=1)
    own = np.take_along_axis(pred, inv[:, None, :, None], axis=2)
    own_cv = np.take_along_axis(cv, inv[:, None, :, None], axis=2)
    mse = ((model.render(own).astype(np.float64) / 255 - frames) ** 2).mean(axis=(0, 2, 3, 4))
    mse_cv = ((model.render(own_cv).astype(np.float64) / 255 - frames) ** 2).mean(axis=(0, 2, 3, 4))
    print(f"\n10-step frame MSE: pixel model {mse[-1]:.5f}, constant velocity {mse_cv[-1]:.5f} "
          f"(1-step {mse[0]:.5f} / {mse_cv[0]:.5f})")


if __name__ == "__main__":
    main()
