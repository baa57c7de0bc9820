"""``billiards-env`` command line."""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from . import __version__
from .config import PRESETS, InvalidConfigError
from .gym_env import BilliardsEnv
from .policies import BALL_POLICIES, EGO_POLICIES, make_ego_policy


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def write_gif(path: Path, frames: Sequence[np.ndarray], fps: float = 10) -> None:
    """Write frames to a GIF atomically (imageio)."""
    import io

    import imageio.v3 as iio

    buf = io.BytesIO()
    iio.imwrite(buf, np.stack(frames), extension=".gif", duration=1000 / fps, loop=0)
    _atomic_write_bytes(path, buf.getvalue())


def run_episode(env: BilliardsEnv, policy_name: str, seed: int, frames: list | None = None) -> float:
    """One episode with a scripted ego policy; returns its collision rate."""
    policy = make_ego_policy(policy_name, env.config)
    rng = np.random.default_rng(seed + 1_000_003)
    obs, _ = env.reset(seed=seed)
    policy.reset(rng)
    hits = 0
    steps = 100
    if frames is not None:
        frames.append(env.render())
    for _ in range(steps):
        obs, reward, _, _, _ = env.step(policy(obs, rng))
        hits += reward < 0
        if frames is not None:
            frames.append(env.render())
    return hits / steps


def cmd_demo(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    t0 = time.perf_counter()
    for preset in args.presets:
        env = BilliardsEnv(preset, ball_policy=args.ball_policy, render_mode="rgb_array", render_size=128)
        for policy in args.policies:
            rates = np.array([run_episode(env, policy, args.seed + e) for e in range(args.episodes)])
            se = rates.std(ddof=1) / np.sqrt(len(rates)) if len(rates) > 1 else float("nan")
            rows.append((preset, policy, rates.mean(), se))
            if not args.quiet:
                print(f"{preset:18s} {policy:12s} collision rate {rates.mean():.4f} +- {se:.4f}")
        env.close()
    frames: list = []
    gif_env = BilliardsEnv(args.presets[0], ball_policy=args.ball_policy, render_mode="rgb_array", render_size=128)
    run_episode(gif_env, args.policies[0], args.seed, frames)
    gif = out / "episode.gif"
    write_gif(gif, frames)
    lines = [
        "# billiards-env demo",
        "",
        f"billiards-env {__version__}; {args.episodes} episodes of 100 steps per row, seeds "
        f"{args.seed}..{args.seed + args.episodes - 1}, other balls: {args.ball_policy}.",
        "Collision rate = fraction of steps in which the ego touches another ball (mean +- standard error).",
        "",
        "| preset | ego policy | collision rate | s.e. |",
        "|---|---|---|---|",
        *[f"| {p} | {pol} | {m:.4f} | {se:.4f} |" for p, pol, m, se in rows],
        "",
        f"GIF of one episode ({args.presets[0]}, {args.policies[0]} ego): `{gif.name}`",
        f"Wall time: {time.perf_counter() - t0:.1f} s",
        "",
    ]
    report = out / "report.md"
    _atomic_write_bytes(report, "\n".join(lines).encode())
    print(f"report: {report}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="billiards-env", description="pymunk billiards world for RL")
    parser.add_argument("--version", action="version", version=f"billiards-env {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="run scripted and random ego policies, print collision rates, save a GIF")
    demo.add_argument("--presets", nargs="+", default=["avoid-discrete", "avoid-continuous"], choices=sorted(PRESETS))
    demo.add_argument("--policies", nargs="+", default=["random", "passive", "monte-carlo"], choices=sorted(EGO_POLICIES))
    demo.add_argument("--ball-policy", default="passive", choices=sorted(BALL_POLICIES))
    demo.add_argument("--episodes", type=_positive_int, default=20)
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--out", default="reports/env-demo")
    demo.add_argument("-q", "--quiet", action="store_true")
    demo.set_defaults(func=cmd_demo)
    return parser


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (InvalidConfigError, ValueError, OSError) as exc:
        print(f"billiards-env: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("billiards-env: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
