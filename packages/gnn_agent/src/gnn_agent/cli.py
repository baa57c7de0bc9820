"""``gnn-agent`` command line."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from billiards_env.cli import _positive_int

from . import PRETRAINED, __version__
from .extras import MissingExtraError, require


def cmd_train(args: argparse.Namespace) -> int:
    from .training import TrainConfig, train

    cfg = TrainConfig(
        epochs=args.epochs, steps_per_epoch=args.steps_per_epoch, batch_size=args.batch_size, rollout=args.rollout,
        noise=args.noise, lr=args.lr, hidden=args.hidden, seed=args.seed, eval_windows=args.eval_windows,
        max_minutes=args.max_minutes, device=args.device, threads=args.threads,
        augment=not args.no_augment, geometry_features=not args.no_geometry_features, ego_prior=not args.no_ego_prior,
        local_messages=not args.no_local_messages, wall_prior=not args.no_wall_prior, ego_stop=not args.no_ego_stop,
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


def cmd_export(args: argparse.Namespace) -> int:
    """Copy a run's best weights (no optimizer state) under a name, by default into the package."""
    from .training.checkpoint import load_network, save_checkpoint

    run = Path(args.run)
    src = run / "best.json" if run.is_dir() else run
    net, meta = load_network(src)
    into = Path(args.into) if args.into else Path(__file__).parent / "pretrained"
    state = {"source": str(src), "train_config": meta["state"].get("train_config"),
             "global_step": meta["state"].get("global_step"), "train_seconds": meta["state"].get("train_seconds")}
    path = save_checkpoint(into, args.name, net, None, state)
    size = sum(p.stat().st_size for p in into.glob(f"{args.name}.*"))
    print(f"exported {src} -> {path} ({size / 1024:.0f} KB)")
    return 0


POLICIES = ("gnn-mpc", "gt-mpc", "random", "ppo")


def make_policy(name: str, preset: str, horizon: int, args: argparse.Namespace):
    from billiards_env import get_config
    from billiards_env.adapters import ego_action_space

    from . import SimulatorModel, load_model, pretrained_path
    from .policies import MPCPolicy, RandomPolicy

    if name == "random":
        return RandomPolicy(ego_action_space(get_config(preset)), seed=args.seed)
    if name == "ppo":
        from .baselines.ppo import PPOPolicy

        if not args.ppo_model:
            raise ValueError("--policy ppo needs --ppo-model (a policy.json written by `gnn-agent ppo train`)")
        return PPOPolicy(args.ppo_model)
    if name == "gt-mpc":
        model = SimulatorModel(preset, ball_policy=args.ball_policy, seed=args.seed)
    else:
        # without --model: the shipped model of the preset, or the one for its action mode (any ball count)
        source = args.model or (preset if preset in PRETRAINED else f"avoid-{get_config(preset).action_mode}")
        if source not in PRETRAINED and not Path(source).exists():
            raise ValueError(f"no GNN for preset {preset}: pass --model (a run directory or checkpoint .json)")
        model = load_model(pretrained_path(source) if source in PRETRAINED else source)
        if model.config.action_mode != get_config(preset).action_mode:
            raise ValueError(f"model {source} was trained for {model.config.action_mode} actions, "
                             f"preset {preset} has {get_config(preset).action_mode}")
    if args.planner == "mcts":  # the horizon is the depth of the tree
        kwargs = {"depth": horizon, "expansions": args.expansions, "rollout_steps": args.rollout_steps}
    else:
        kwargs = {"horizon": horizon, "population": args.population, "elites": args.elites,
                  "iterations": args.iterations}
    return MPCPolicy(model, args.planner, seed=args.seed, **kwargs)


def cmd_evaluate(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from .evaluation import run_episodes, write_report

    methods = [m.strip() for m in args.policy.split(",")]
    unknown = [m for m in methods if m not in POLICIES]
    if unknown:
        raise ValueError(f"unknown policy {unknown}; choose from {list(POLICIES)}")
    if "ppo" in methods:
        require("ppo")
    horizons = [int(h) for h in args.horizons.split(",")]
    if any(h < 1 for h in horizons):
        raise ValueError("horizons must be positive")
    results = []
    for method in methods:
        for h in ([None] if method in ("random", "ppo") else horizons):
            policy = make_policy(method, args.preset, h or 1, args)
            bar = None if args.quiet else tqdm(total=args.episodes, desc=f"{method} H={h or '-'}", unit="episode",
                                               leave=False)
            res = run_episodes(policy, args.preset, args.episodes, args.seed, batch=args.batch,
                               ball_policy=args.ball_policy, record=not args.no_gifs, method=method, horizon=h,
                               progress=bar.update if bar else None)
            if bar:
                bar.close()
            r = res.row
            if not args.quiet:
                print(f"{method:8s} H={h if h else '-':>3} collision rate {r['collision_rate']:.4f} +- {r['se']:.4f} "
                      f"latency {r['latency_median_ms']:.1f} ms (p95 {r['latency_p95_ms']:.1f}), "
                      f"{r['decisions_per_s']:.0f} decisions/s with K={r['batch']}")
            results.append(res)
    title = f"{args.preset}, balls {args.ball_policy}, {args.episodes} episodes, seed {args.seed}, planner {args.planner}"
    md = write_report(results, args.out, title)
    print(f"report: {md}")
    return 0


def cmd_ppo_train(args: argparse.Namespace) -> int:
    from .baselines.ppo import train_ppo

    require("ppo")
    path = train_ppo(args.preset, args.timesteps, args.out, seed=args.seed, n_envs=args.envs,
                     ball_policy=args.ball_policy, eval_freq=args.eval_freq, checkpoint_freq=args.checkpoint_freq,
                     tensorboard=args.tensorboard, progress=not args.quiet, resume=args.resume)
    print(f"PPO policy: {path}")
    return 0


def cmd_ppo_eval(args: argparse.Namespace) -> int:
    args.policy, args.ppo_model, args.horizons = "ppo", args.model, "1"
    args.planner, args.population, args.elites, args.iterations, args.model = "cem", 1, 1, 1, None
    return cmd_evaluate(args)


def cmd_compare(args: argparse.Namespace) -> int:
    from .compare import run_compare

    report = run_compare(args.out, quick=not args.full, seed=args.seed, presets=args.presets)
    print(f"report: {report}")
    return 0


def _episode_output_args(parser: argparse.ArgumentParser, out: str) -> None:
    """The batching, seeding and output options shared by `evaluate` and `ppo eval`."""
    parser.add_argument("--batch", type=_positive_int, default=10, help="environments planned side by side (K)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=out)
    parser.add_argument("--no-gifs", action="store_true")
    parser.add_argument("-q", "--quiet", action="store_true")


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
    tr.add_argument("--no-augment", action="store_true",
                    help="do not map training windows through random symmetries of the square box")
    tr.add_argument("--no-geometry-features", action="store_true",
                    help="leave out the wall-gap node features and the time-to-contact edge feature")
    tr.add_argument("--no-ego-prior", action="store_true",
                    help="learn the ego's action rule too, instead of starting it from its commanded velocity")
    tr.add_argument("--no-local-messages", action="store_true",
                    help="let every pair of balls exchange messages, however far apart")
    tr.add_argument("--no-wall-prior", action="store_true",
                    help="start from plain free flight, so the network also learns the wall bounces")
    tr.add_argument("--no-ego-stop", action="store_true",
                    help="no stopped branch for the ego: the network learns its contact stops unaided")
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

    ev2 = sub.add_parser("evaluate", help="collision rate and latency of policies; writes table, CSV, plot, GIFs")
    ev2.add_argument("--policy", default="gnn-mpc,gt-mpc,random", help=f"comma-separated, from {list(POLICIES)}")
    ev2.add_argument("--preset", default="avoid-continuous")
    ev2.add_argument("--ball-policy", default="passive", choices=["passive", "random", "chaser"])
    ev2.add_argument("--episodes", type=_positive_int, default=100)
    ev2.add_argument("--horizons", default="10",
                     help="comma-separated planning horizons, e.g. 10,20,50 (MCTS: the depth of its tree)")
    ev2.add_argument("--planner", default="cem", choices=["cem", "mcts"], help="mcts: discrete presets only")
    ev2.add_argument("--population", type=_positive_int, default=64, help="CEM")
    ev2.add_argument("--elites", type=_positive_int, default=8, help="CEM")
    ev2.add_argument("--iterations", type=_positive_int, default=3, help="CEM")
    ev2.add_argument("--expansions", type=_positive_int, default=100, help="MCTS: expansions per decision")
    ev2.add_argument("--rollout-steps", type=int, default=20, help="MCTS: random-rollout steps from each new leaf")
    ev2.add_argument("--model", help="GNN checkpoint or run directory (default: the pretrained one of the preset)")
    ev2.add_argument("--ppo-model", help="policy.json of a PPO run (for --policy ppo)")
    _episode_output_args(ev2, "reports/evaluate")
    ev2.set_defaults(func=cmd_evaluate)

    ppo = sub.add_parser("ppo", help="the PPO baseline (stable-baselines3)")
    ppo_sub = ppo.add_subparsers(dest="ppo_command", required=True)
    pt = ppo_sub.add_parser("train", help="train PPO on the Gymnasium view")
    pt.add_argument("--preset", default="avoid-continuous", choices=["avoid-continuous", "avoid-discrete",
                                                                      "avoid-crowded"])
    pt.add_argument("--timesteps", type=_positive_int, default=100_000)
    pt.add_argument("--envs", type=_positive_int, default=2, help="SubprocVecEnv workers")
    pt.add_argument("--ball-policy", default="passive", choices=["passive", "random", "chaser"])
    pt.add_argument("--eval-freq", type=_positive_int, default=10_000)
    pt.add_argument("--checkpoint-freq", type=_positive_int, default=50_000)
    pt.add_argument("--seed", type=int, default=0)
    pt.add_argument("--out", required=True)
    pt.add_argument("--tensorboard", action="store_true")
    pt.add_argument("--resume", action="store_true",
                    help="continue from the newest checkpoint in --out (interrupted.zip after Ctrl-C)")
    pt.add_argument("-q", "--quiet", action="store_true")
    pt.set_defaults(func=cmd_ppo_train)
    pe = ppo_sub.add_parser("eval", help="evaluate a trained PPO policy like the MPC policies")
    pe.add_argument("--model", required=True, help="policy.json written by `gnn-agent ppo train`")
    pe.add_argument("--preset", default="avoid-continuous")
    pe.add_argument("--ball-policy", default="passive", choices=["passive", "random", "chaser"])
    pe.add_argument("--episodes", type=_positive_int, default=100)
    _episode_output_args(pe, "reports/ppo-eval")
    pe.set_defaults(func=cmd_ppo_eval)

    cmp_ = sub.add_parser("compare", help="PPO vs MPC: collision rate against environment samples")
    mode = cmp_.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="small budgets, a few minutes (the default)")
    mode.add_argument("--full", action="store_true", help="PPO up to 1e6 steps, GNN datasets up to 1e5 transitions")
    cmp_.add_argument("--presets", nargs="+", default=["avoid-continuous", "avoid-discrete"],
                      choices=["avoid-continuous", "avoid-discrete"])
    cmp_.add_argument("--seed", type=int, default=0)
    cmp_.add_argument("--out", default="reports/compare")
    cmp_.set_defaults(func=cmd_compare)

    ex = sub.add_parser("export", help="store a run's best weights as a named model (default: the pretrained set)")
    ex.add_argument("--run", required=True, help="run directory or checkpoint .json")
    ex.add_argument("--name", required=True, help="e.g. avoid-continuous")
    ex.add_argument("--into", help="target directory (default: gnn_agent/pretrained in the source tree)")
    ex.set_defaults(func=cmd_export)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, OSError, MissingExtraError) as exc:  # DatasetError and CheckpointError are ValueErrors
        print(f"gnn-agent: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("gnn-agent: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
