"""``billiards-env`` command line."""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from . import MAX_EPISODE_STEPS, __version__
from .arguments import ArgumentParser
from .arguments import fps as _fps
from .arguments import nonnegative_int as _nonnegative_int
from .arguments import positive_int as _positive_int
from .config import CONTACT_RULES, PRESETS, BilliardsConfig, InvalidConfigError, get_config
from .files import atomic_write, write_gif
from .gym_env import BilliardsEnv
from .policies import BALL_POLICIES, DEFAULT_DATA_POLICY, EGO_POLICIES, make_ego_policy
from .render import VIDEO_SIZE, video_frames
from .stats import CONFIDENCE, rate_interval


def run_episode(env: BilliardsEnv, policy_name: str, seed: int, trace: list | None = None) -> float:
    """One episode with a scripted ego policy; returns its collision rate. ``trace`` collects
    (positions, contact) of the reset state and of every step, for :func:`episode_video`."""
    policy = make_ego_policy(policy_name, env.config)
    rng = np.random.default_rng(seed + 1_000_003)
    obs, _ = env.reset(seed=seed)
    policy.reset(rng)
    hits = 0
    if trace is not None:
        trace.append((env.world.get_state()[:, :2], False))
    for _ in range(MAX_EPISODE_STEPS):
        obs, reward, _, _, _ = env.step(policy(obs, rng))
        hits += reward < 0
        if trace is not None:
            trace.append((env.world.get_state()[:, :2], reward < 0))
    return hits / MAX_EPISODE_STEPS


def episode_video(trace: list, config: BilliardsConfig, label: str, size: int = VIDEO_SIZE) -> np.ndarray:
    """The video frames of a :func:`run_episode` trace."""
    positions, contacts = zip(*trace)
    return video_frames(np.stack(positions), config.radius, config.size, size, label=label, contacts=np.array(contacts),
                        total_steps=len(trace) - 1)


def cmd_demo(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    t0 = time.perf_counter()
    for preset in args.presets:
        env = BilliardsEnv(preset, ball_policy=args.ball_policy)
        for policy in args.policies:
            rates = np.array([run_episode(env, policy, args.seed + e) for e in range(args.episodes)])
            se = rates.std(ddof=1) / np.sqrt(len(rates)) if len(rates) > 1 else float("nan")
            rows.append((preset, policy, rate_interval(rates, MAX_EPISODE_STEPS), se))
            if not args.quiet:
                print(f"{preset:18s} {policy:12s} collision rate {rows[-1][2]}")
        env.close()
    trace: list = []
    gif_env = BilliardsEnv(args.presets[0], ball_policy=args.ball_policy)
    run_episode(gif_env, args.policies[0], args.seed, trace)
    gif = out / "episode.gif"
    write_gif(gif, episode_video(trace, gif_env.config, f"{args.policies[0]} ego, {args.presets[0]}"))
    lines = [
        "# billiards-env demo",
        "",
        f"billiards-env {__version__}; {args.episodes} episodes of 100 steps per row, seeds "
        f"{args.seed}..{args.seed + args.episodes - 1}, other balls: {args.ball_policy}.",
        "Collision rate = fraction of steps in which the ego touches another ball: the mean over the episodes, "
        f"its {CONFIDENCE:.0%} interval (a bootstrap over the episodes, widened to contain the exact "
        "Clopper-Pearson interval on the count of contact steps: `billiards_env.stats.rate_interval`) and "
        "its standard error.",
        "",
        f"| preset | ego policy | collision rate | {CONFIDENCE:.0%} interval | s.e. |",
        "|---|---|---|---|---|",
        *[f"| {p} | {pol} | {ci.rate:.4f} | [{ci.low:.4f}, {ci.high:.4f}] | {se:.4f} |" for p, pol, ci, se in rows],
        "",
        f"GIF of one episode ({args.presets[0]}, {args.policies[0]} ego): `{gif.name}`",
        f"Wall time: {time.perf_counter() - t0:.1f} s",
        "",
    ]
    report = out / "report.md"
    atomic_write(report, "\n".join(lines))
    print(f"report: {report}")
    return 0


def cmd_generate(args: argparse.Namespace) -> int:
    from . import datasets

    cfg = get_config(args.preset, contact_rule=args.contact_rule)
    policy = args.policy or DEFAULT_DATA_POLICY[cfg.action_mode]
    if args.train == 0 and args.test == 0:
        raise ValueError("--train and --test are both 0: nothing to generate")
    cpus = os.cpu_count() or 1
    if args.workers > cpus:
        print(f"billiards-env: --workers {args.workers} capped to {cpus} (the CPU count)", file=sys.stderr)
        args.workers = cpus
    out = Path(args.out)
    rows = []
    t0 = time.perf_counter()
    for split, count in (("train", args.train), ("test", args.test)):
        if count == 0:
            continue
        ds = datasets.generate(
            args.preset, policy, count, args.length, seed=args.seed, split=split, images=not args.no_images,
            image_size=args.image_size, ball_policy=args.ball_policy, workers=args.workers, progress=not args.quiet,
            contact_rule=args.contact_rule, ball_colors=args.ball_colors,
        )
        path = datasets.save(ds, out / f"{split}.npz")
        rows.append((split, ds.table1_row(), path))
    print(f"{args.preset}, ego policy {policy}, {args.length} steps per sequence ({time.perf_counter() - t0:.1f} s)")
    print("| split | sequences | action space | action dtype | mean reward / sequence | s.e. | file |")
    print("|---|---|---|---|---|---|---|")
    for (split, row, path), count in zip(rows, [c for c in (args.train, args.test) if c]):
        print(f"| {split} | {count} | {row['action_space']} | {row['action_dtype']} | {row['mean_reward']:.2f} "
              f"| {row['se_reward']:.2f} | {path} |")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from . import datasets

    ds = datasets.load(args.file, images=False)
    meta = ds.metadata
    with np.load(args.file, allow_pickle=False) as npz:
        shapes = {k: (npz[k].shape, str(npz[k].dtype)) for k in npz.files if k != "metadata"}
    row = ds.table1_row()
    print(f"{args.file}: {ds.n_sequences} sequences x {ds.length} steps, split {meta['split']}")
    print(f"preset {meta.get('preset')}, ego policy {meta['policy']}, balls {meta['ball_policy']}, seed {meta['seed']}")
    for key, (shape, dtype) in shapes.items():
        print(f"  {key:15s} {str(shape):28s} {dtype}")
    print(f"action space {row['action_space']}; mean reward per sequence {row['mean_reward']:.2f} "
          f"+- {row['se_reward']:.2f}; collision rate {-ds.rewards.mean():.4f}")
    print(f"index convention: {meta['index_convention']}")
    print(f"versions: {meta['versions']}")
    return 0


def cmd_record(args: argparse.Namespace) -> int:
    from . import datasets

    out = Path(args.out)
    if args.data:
        ds = datasets.load(args.data, images=False)
        if not 0 <= args.index < ds.n_sequences:
            raise ValueError(f"--index must be in [0, {ds.n_sequences}), got {args.index}")
        cfg = ds.config
        states = ds.states[args.index]
        contacts = ds.rewards[args.index, :, 0] < 0
        first = 1
        if ds.initial_states is not None:  # frame 0: the reset state, before any step
            states = np.concatenate([ds.initial_states[args.index][None], states])
            contacts, first = np.concatenate([[False], contacts]), 0
        label = f"{ds.metadata['policy']} ego, sequence {args.index}"
        frames = video_frames(states[:, :, :2], cfg.radius, cfg.size, args.size, label=label, contacts=contacts,
                              first_step=first, total_steps=ds.length)
    else:
        cfg = get_config(args.preset)
        env = BilliardsEnv(args.preset, ball_policy=args.ball_policy)
        policy = args.policy or DEFAULT_DATA_POLICY[cfg.action_mode]
        trace: list = []
        run_episode(env, policy, args.seed, trace)
        frames = episode_video(trace, cfg, f"{policy} ego, {args.preset}", args.size)
    write_gif(out, frames, fps=args.fps)
    print(f"wrote {out} ({len(frames)} frames)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(prog="billiards-env", description="pymunk billiards world for RL")
    parser.add_argument("--version", action="version", version=f"billiards-env {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="run scripted and random ego policies, print collision rates, save a GIF")
    demo.add_argument("--presets", nargs="+", default=["avoid-discrete", "avoid-continuous"], choices=sorted(PRESETS),
                      help="env presets to run (the GIF shows the first)")
    demo.add_argument("--policies", nargs="+", default=["random", "passive", "monte-carlo"], choices=sorted(EGO_POLICIES),
                      help="scripted ego policies to measure (the GIF shows the first)")
    demo.add_argument("--ball-policy", default="passive", choices=sorted(BALL_POLICIES), help="script of the other balls")
    demo.add_argument("--episodes", type=_positive_int, default=20, help="100-step episodes per preset and policy")
    demo.add_argument("--seed", type=int, default=0, help="episode e uses reset(seed=seed+e)")
    demo.add_argument("--out", default="reports/env-demo", help="report directory (report.md, episode.gif)")
    demo.add_argument("-q", "--quiet", action="store_true", help="print only the report's path")
    demo.set_defaults(func=cmd_demo)

    gen = sub.add_parser("generate", help="generate train/test datasets (compressed .npz) for world models")
    gen.add_argument("--preset", default="avoid-discrete", choices=sorted(PRESETS), help="env preset")
    gen.add_argument("--policy", choices=sorted(EGO_POLICIES),
                     help="ego policy (default: monte-carlo for discrete, random for continuous presets)")
    gen.add_argument("--ball-policy", default="passive", choices=sorted(BALL_POLICIES), help="script of the other balls")
    gen.add_argument("--contact-rule", default=BilliardsConfig.contact_rule, choices=CONTACT_RULES,
                     help="ego contact rule: stove (the paper's, v0 envs) or elastic (v1 envs)")
    gen.add_argument("--train", type=_nonnegative_int, default=1000, help="train sequences")
    gen.add_argument("--test", type=_nonnegative_int, default=300, help="test sequences")
    gen.add_argument("--length", type=_positive_int, default=100, help="steps per sequence")
    gen.add_argument("--seed", type=int, default=0, help="sequence i of a split uses default_rng([seed, split, i])")
    gen.add_argument("--workers", type=_positive_int, default=min(2, os.cpu_count() or 1),
                     help="worker processes, at most the CPU count (default: 2, or 1 on one CPU)")
    gen.add_argument("--no-images", action="store_true", help="store states only")
    gen.add_argument("--image-size", type=_positive_int, default=32, help="side of the stored images in pixels")
    gen.add_argument("--ball-colors", default="distinct", choices=["distinct", "same"],
                     help="image colours: one per ball, or 'same' (hard mode: all non-ego balls alike)")
    gen.add_argument("--out", required=True, help="output directory (train.npz, test.npz)")
    gen.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    gen.set_defaults(func=cmd_generate)

    info = sub.add_parser("info", help="summarize a dataset file")
    info.add_argument("file", help="a .npz written by `billiards-env generate`")
    info.set_defaults(func=cmd_info)

    rec = sub.add_parser("record", help="write a GIF (or MP4) of a stored sequence or of a live episode")
    src = rec.add_mutually_exclusive_group()
    src.add_argument("--data", help="dataset file to replay (default: a live episode of --preset)")
    src.add_argument("--preset", default="avoid-discrete", choices=sorted(PRESETS), help="live episode preset")
    rec.add_argument("--index", type=int, default=0, help="sequence index in --data")
    rec.add_argument("--policy", choices=sorted(EGO_POLICIES),
                     help="ego policy of a live episode (default: as generate's --policy)")
    rec.add_argument("--ball-policy", default="passive", choices=sorted(BALL_POLICIES),
                     help="script of the other balls in a live episode")
    rec.add_argument("--seed", type=int, default=0, help="reset seed of a live episode")
    rec.add_argument("--size", type=_positive_int, default=VIDEO_SIZE, help="side of the box in pixels")
    rec.add_argument("--fps", type=_fps, default=10, help="frames per second, in (0, 100]")
    rec.add_argument("--out", required=True, help="output .gif or .mp4")
    rec.set_defaults(func=cmd_record)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (InvalidConfigError, ValueError, OSError) as exc:  # DatasetError is a ValueError
        print(f"billiards-env: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("billiards-env: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
