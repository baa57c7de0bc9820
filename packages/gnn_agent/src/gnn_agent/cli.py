"""``gnn-agent`` command line."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from . import PRETRAINED, __version__


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def cmd_train(args: argparse.Namespace) -> int:
    from .training import TrainConfig, train

    cfg = TrainConfig(
        epochs=args.epochs, steps_per_epoch=args.steps_per_epoch, batch_size=args.batch_size, rollout=args.rollout,
        noise=args.noise, lr=args.lr, hidden=args.hidden, seed=args.seed, eval_windows=args.eval_windows,
        max_minutes=args.max_minutes, device=args.device, threads=args.threads,
    )
    result = train(args.data, args.out, cfg, resume=args.resume, tensorboard=args.tensorboard,
                   progress=not args.quiet, gifs=args.gifs)
    if result["interrupted"]:
        return 130
    print(f"run: {args.out} ({result['global_step']} steps, {result['train_seconds']:.0f} s of training)")
    print(f"test: 1-step RMSE {result.get('rmse_1', float('nan')):.4f}, 10-step RMSE "
          f"{result.get('rmse_10', float('nan')):.3f} (constant velocity {result.get('cv_rmse_10', float('nan')):.3f}), "
          f"contact AUC {result.get('coll_auc', float('nan')):.4f}")
    return 0


def cmd_evaluate_model(args: argparse.Namespace) -> int:
    from billiards_env import datasets

    from . import load_model, pretrained_path
    from .training import Windows, evaluate

    source = pretrained_path(args.model) if args.model in PRETRAINED else Path(args.model)
    model = load_model(source)
    data = datasets.load(Path(args.data) / f"{args.split}.npz" if Path(args.data).is_dir() else args.data,
                         images=False)
    m = evaluate(model.net, Windows(data), count=args.windows, seed=args.seed)
    print(f"model {source} on {args.data} ({args.split}, {args.windows} windows of 20 steps)")
    print("| figure | GNN | constant velocity | ratio | target |")
    print("|---|---|---|---|---|")
    targets = {1: "<= 0.02", 10: "<= 0.3 and <= 0.15 x baseline"}
    for k in (1, 5, 10, 20):
        if f"rmse_{k}" in m:
            cv = m.get(f"cv_rmse_{k}", float("nan"))
            print(f"| {k}-step position RMSE | {m[f'rmse_{k}']:.4f} | {cv:.4f} | {m[f'rmse_{k}'] / cv:.3f} "
                  f"| {targets.get(k, '')} |")
    print(f"| 10-step RMSE, ego / other balls | {m.get('rmse_10_ego', float('nan')):.4f} / "
          f"{m.get('rmse_10_others', float('nan')):.4f} | | | |")
    print(f"| 1-step velocity RMSE | {m['vel_err']:.4f} | | | |")
    print(f"| contact-head AUC | {m['coll_auc']:.4f} | | | >= 0.97 |")
    print(f"| contact-head BCE | {m['coll_bce']:.4f} | | | |")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="gnn-agent", description="GNN world models and planners for billiards-env")
    parser.add_argument("--version", action="version", version=f"gnn-agent {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)

    tr = sub.add_parser("train", help="train the GNN world model on a dataset directory (train.npz, test.npz)")
    tr.add_argument("--data", required=True, help="directory made by `billiards-env generate`")
    tr.add_argument("--out", required=True, help="run directory: checkpoints, metrics.csv, curves.png, GIFs")
    tr.add_argument("--epochs", type=_positive_int, default=20)
    tr.add_argument("--steps-per-epoch", type=_positive_int, default=300)
    tr.add_argument("--batch-size", type=_positive_int, default=128)
    tr.add_argument("--rollout", type=_positive_int, default=4, help="steps of the multi-step rollout loss")
    tr.add_argument("--noise", type=float, default=0.0, help="input noise, in units of the one-step change's std")
    tr.add_argument("--lr", type=float, default=2e-3)
    tr.add_argument("--hidden", type=_positive_int, default=128)
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--eval-windows", type=_positive_int, default=2000)
    tr.add_argument("--max-minutes", type=float, default=None, help="stop (with a checkpoint) after this long")
    tr.add_argument("--device", default="cpu", help="cpu (default) or cuda")
    tr.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    tr.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    tr.add_argument("--tensorboard", action="store_true", help="also log to --out/tensorboard")
    tr.add_argument("--gifs", type=int, default=2, help="real-vs-predicted rollout GIFs to write at the end")
    tr.add_argument("-q", "--quiet", action="store_true")
    tr.set_defaults(func=cmd_train)

    ev = sub.add_parser("evaluate-model", help="print a model's prediction figures on a dataset")
    ev.add_argument("--model", required=True, help=f"run directory, checkpoint .json, or one of {list(PRETRAINED)}")
    ev.add_argument("--data", required=True, help="dataset directory or .npz file")
    ev.add_argument("--split", default="test")
    ev.add_argument("--windows", type=_positive_int, default=3000)
    ev.add_argument("--seed", type=int, default=0)
    ev.set_defaults(func=cmd_evaluate_model)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, OSError) as exc:  # DatasetError and CheckpointError are ValueErrors
        print(f"gnn-agent: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("gnn-agent: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
