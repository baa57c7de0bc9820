"""``gnn-agent`` command line: thin commands over the library. Options of the
config dataclasses (``TrainConfig``, ``CEMConfig``, ``MCTSConfig``) are derived
from their fields (:mod:`gnn_agent.options`), so defaults live there only."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path

from billiards_env import PRESETS, get_config
from billiards_env.arguments import ArgumentParser
from billiards_env.policies import BALL_POLICIES
from billiards_env.render import BALL_COLOR_SCHEMES

from . import PRETRAINED, __version__
from .extras import MissingExtraError, require
from .options import add_options, from_args, nonnegative_int, positive_int

#: presets with a controlled ego: the ones planners and PPO act in
AVOID_PRESETS = tuple(p for p in PRESETS if get_config(p).mode == "avoidance")


def cmd_train(args: argparse.Namespace) -> int:
    from .training import TrainConfig, train

    if args.model == "pixel":
        from .training.pixel_trainer import PixelConfig, train_pixel

        result = train_pixel(args.data, args.out, from_args(PixelConfig, args), from_args(TrainConfig, args),
                             resume=args.resume, progress=not args.quiet, gifs=args.gifs)
        p = result["perception"]
        if p:
            print(f"image model: position error {float(p.get('pos_err', 'nan')):.4f} box units, swap rate "
                  f"{float(p.get('swap_rate', 'nan')):.3f} (test sequences {p.get('sequences', '?')})")
        else:  # perception/ held a finished image model without evaluation rows (an exported one)
            print(f"image model: {Path(args.out) / 'perception'} reused as it is (it has no evaluation rows; "
                  "benchmarks/pixel_model.py scores it)")
    else:
        result = train(args.data, args.out, from_args(TrainConfig, args), resume=args.resume,
                       tensorboard=args.tensorboard, progress=not args.quiet, gifs=args.gifs)
    if result["interrupted"]:
        return 130
    nan = float("nan")
    print(f"run: {args.out} ({result['global_step']} steps, {result['train_seconds']:.0f} s of training)")
    print(f"test: 1-step RMSE {result.get('rmse_1', nan):.4f}, 10-step RMSE {result.get('rmse_10', nan):.3f} "
          f"(constant velocity {result.get('cv_rmse_10', nan):.3f}), contact AUC {result.get('coll_auc', nan):.4f}")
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
    nan = float("nan")
    print(f"model {source} on {args.data} ({args.split}, {args.windows} windows of 20 steps)")
    print("| figure | GNN | constant velocity | ratio | target |")
    print("|---|---|---|---|---|")
    targets = {1: "<= 0.02", 10: "<= 0.3 and <= 0.15 x baseline"}
    for k in (1, 5, 10, 20):
        if f"rmse_{k}" in m:
            cv = m.get(f"cv_rmse_{k}", nan)
            print(f"| {k}-step position RMSE | {m[f'rmse_{k}']:.4f} | {cv:.4f} | {m[f'rmse_{k}'] / cv:.3f} "
                  f"| {targets.get(k, '')} |")
    print(f"| 10-step RMSE, ego / other balls | {m.get('rmse_10_ego', nan):.4f} / "
          f"{m.get('rmse_10_others', nan):.4f} | | | |")
    print(f"| 1-step velocity RMSE | {m['vel_err']:.4f} | | | |")
    print(f"| contact-head AUC | {m['coll_auc']:.4f} | | | >= 0.97 |")
    print(f"| contact-head BCE | {m['coll_bce']:.4f} | | | |")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """Copy a run's best weights (no optimizer state) under a name, by default into the package."""
    from .training.checkpoint import load_network, read_meta, save_checkpoint

    run = Path(args.run)
    into = Path(args.into) if args.into else Path(__file__).parent / "pretrained"
    if (run / "pixel.json").is_file() or run.name == "pixel.json":  # a pixel model: into pretrained/pixel/NAME
        from .models.pixel import export_pixel_model

        path = export_pixel_model(run, into if args.into else into / "pixel", args.name)
        size = sum(f.stat().st_size for f in path.parent.iterdir())
        print(f"exported {run} -> {path} ({size / 1024:.0f} KB)")
        return 0
    src = run / "best.json" if run.is_dir() else run
    net, meta = load_network(src)
    state = {"source": str(src), **{k: meta["state"].get(k) for k in ("train_config", "global_step", "train_seconds")}}
    path = save_checkpoint(into, args.name, net, None, state)
    size = path.stat().st_size + (into / read_meta(path)[1]["files"]["weights"]).stat().st_size
    print(f"exported {src} -> {path} ({size / 1024:.0f} KB)")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from .evaluation import PLANNERS, evaluate_policies, write_report

    methods = [m.strip() for m in args.policy.split(",")]
    if "ppo" in methods:
        require("ppo")
    results = evaluate_policies(
        methods, args.preset, args.horizons, episodes=args.episodes, seed=args.seed, batch=args.batch,
        ball_policy=args.ball_policy, gifs=not args.no_gifs, progress=not args.quiet,
        log=None if args.quiet else print, planner=args.planner, planner_config=from_args(PLANNERS[args.planner], args),
        model=args.model, ppo_model=args.ppo_model, pixel_model=args.pixel_model, ball_colors=args.ball_colors)
    title = f"{_episodes_title(args)}, planner {args.planner}"
    print(f"report: {write_report(results, args.out, title)}")
    return 0


def cmd_ppo_train(args: argparse.Namespace) -> int:
    from .baselines.ppo import train_ppo

    require("ppo")
    path = train_ppo(args.preset, args.timesteps, args.out, seed=args.seed, n_envs=args.envs,
                     ball_policy=args.ball_policy, eval_freq=args.eval_freq, checkpoint_freq=args.checkpoint_freq,
                     tensorboard=args.tensorboard, progress=not args.quiet, resume=args.resume,
                     observation=args.observation, ball_colors=args.ball_colors)
    print(f"PPO policy: {path}")
    return 0


def cmd_ppo_eval(args: argparse.Namespace) -> int:
    from .evaluation import evaluate_policies, write_report

    require("ppo")
    results = evaluate_policies(["ppo"], args.preset, episodes=args.episodes, seed=args.seed, batch=args.batch,
                                ball_policy=args.ball_policy, gifs=not args.no_gifs, progress=not args.quiet,
                                log=None if args.quiet else print, ppo_model=args.model,
                                ball_colors=args.ball_colors)
    title = f"{_episodes_title(args)}, PPO {args.model}"
    print(f"report: {write_report(results, args.out, title)}")
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from .driving import report  # the parser's driving options come from it (loads no highway-env)

    if args.scene != "billiards":  # a driving scene (docs/driving.md)
        if args.full or args.pixels or args.presets is not None:
            raise ValueError("--full, --pixels and --presets are options of the billiards comparison, not of --scene "
                             f"{args.scene}")
        cfg = report.settings(args, scene=args.scene, seed=args.seed)
        out = args.out or report.DEFAULT_OUT.format(scene=args.scene)
        report.run(cfg, out, data_dir=args.data)
        print(f"report: {Path(out) / 'report.md'}")
        return 0
    default = report.Settings()
    parsed = report.settings(args, scene=default.scene, seed=default.seed)
    given = [f"--{f.name.replace('_', '-')}" for f in fields(report.Settings)
             if getattr(parsed, f.name) != getattr(default, f.name)] + (["--data"] if args.data else [])
    if given:  # a driving option is not silently dropped by the billiards comparison
        raise ValueError(f"{', '.join(given)}: options of the driving comparison (--scene "
                         f"{'|'.join(sorted(report.SCENES))}), not of the billiards one")
    from .compare import PIXELS, PRESETS, run_compare

    out = args.out or "reports/compare"
    plan = PIXELS if args.pixels else None
    print(f"report: {run_compare(out, quick=not args.full, seed=args.seed, presets=args.presets or PRESETS, plan=plan)}")
    return 0


# ---------------------------------------------------------------------- parser
def _horizons(text: str) -> list[int]:
    try:
        return [positive_int(h) for h in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be comma-separated positive ints, got {text!r}") from None


def _episodes_title(args: argparse.Namespace) -> str:
    """The head of an evaluation report's title: what the episodes were played on."""
    return f"{args.preset}, balls {args.ball_policy} ({args.ball_colors} colours), {args.episodes} episodes, seed {args.seed}"


def _ball_colors(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--ball-colors", default="distinct", choices=BALL_COLOR_SCHEMES,
                        help="colours of the pixel observations ('same': hard mode, every other ball alike)")


def _episode_options(parser: argparse.ArgumentParser, out: str) -> None:
    """The env, batching, seeding and output options shared by `evaluate` and `ppo eval`."""
    parser.add_argument("--preset", default="avoid-continuous", choices=sorted(PRESETS), help="env preset")
    parser.add_argument("--ball-policy", default="passive", choices=sorted(BALL_POLICIES),
                        help="script of the other balls")
    _ball_colors(parser)
    from .evaluation import EPISODES

    parser.add_argument("--episodes", type=positive_int, default=EPISODES,
                        help="episodes e = 0.. with reset(seed=seed+e)")
    parser.add_argument("--batch", type=positive_int, default=10, help="environments planned side by side (K)")
    parser.add_argument("--seed", type=nonnegative_int, default=0, help="seed of the episodes and the planners")
    parser.add_argument("--out", default=out, help="report directory")
    parser.add_argument("--no-gifs", action="store_true", help="write no GIF of an episode per method")
    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars or per-method lines")


def _add_train(sub) -> None:
    from .training import TrainConfig

    tr = sub.add_parser("train", help="train the GNN world model on a dataset directory (train.npz, test.npz)")
    tr.add_argument("--data", required=True, help="directory made by `billiards-env generate`")
    tr.add_argument("--out", required=True, help="run directory: checkpoints, metrics.csv, curves.png, GIFs")
    add_options(tr, TrainConfig)
    from .training.pixel_trainer import PixelConfig

    tr.add_argument("--model", default="gnn", choices=["gnn", "pixel"],
                    help="gnn: on states; pixel: image model + GNN from frames only (docs/pixels.md)")
    add_options(tr, PixelConfig)
    tr.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    tr.add_argument("--tensorboard", action="store_true", help="also log to --out/tensorboard")
    tr.add_argument("--gifs", type=nonnegative_int, default=2, help="real-vs-predicted rollout GIFs written at the end")
    tr.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    tr.set_defaults(func=cmd_train)


def _add_models(sub) -> None:
    ev = sub.add_parser("evaluate-model", help="print a model's prediction figures on a dataset")
    ev.add_argument("--model", required=True, help=f"run directory, checkpoint .json, or one of {list(PRETRAINED)}")
    ev.add_argument("--data", required=True, help="dataset directory or .npz file")
    ev.add_argument("--split", default="test", choices=["train", "test"], help="split of a dataset directory")
    ev.add_argument("--windows", type=positive_int, default=3000, help="windows of 20 steps to evaluate on")
    ev.add_argument("--seed", type=nonnegative_int, default=0, help="seed of the windows")
    ev.set_defaults(func=cmd_evaluate_model)

    ex = sub.add_parser("export", help="store a run's best weights as a named model (default: the pretrained set)")
    ex.add_argument("--run", required=True, help="run directory or checkpoint .json; a pixel model's run directory "
                    "(its pixel.json) goes to pretrained/pixel/NAME")
    ex.add_argument("--name", required=True, help="a plain name, e.g. avoid-continuous")
    ex.add_argument("--into", help="target directory (default: gnn_agent/pretrained in the source tree)")
    ex.set_defaults(func=cmd_export)


def _add_evaluate(sub) -> None:
    from .evaluation import PLANNERS, POLICIES
    from .planning import CEMConfig, MCTSConfig

    ev = sub.add_parser("evaluate", help="collision rate and latency of policies; writes table, CSV, plot, GIFs")
    ev.add_argument("--policy", default="gnn-mpc,gt-mpc,random", help=f"comma-separated, from {list(POLICIES)}")
    ev.add_argument("--horizons", type=_horizons, default="10",
                    help="comma-separated planning horizons, e.g. 10,20,50 (MCTS: the depth of its tree)")
    ev.add_argument("--planner", default="cem", choices=list(PLANNERS), help="mcts: discrete presets only")
    add_options(ev, CEMConfig, ("population", "elites", "iterations"))
    add_options(ev, MCTSConfig, ("expansions", "rollout_steps", "leaves"))
    ev.add_argument("--model", help="GNN checkpoint or run directory (default: the pretrained one of the preset)")
    ev.add_argument("--ppo-model", help="policy.json of a PPO run (needed by --policy ppo; default: none)")
    ev.add_argument("--pixel-model", help="pixel model of --policy pixel-mpc: a run directory of `train --model pixel` "
                    "or a shipped model's name (default: the one shipped for --preset)")
    _episode_options(ev, "reports/evaluate")
    ev.set_defaults(func=cmd_evaluate)


def _add_ppo(sub) -> None:
    from .baselines.ppo import OBSERVATIONS

    ppo = sub.add_parser("ppo", help="the PPO baseline (stable-baselines3)")
    ppo_sub = ppo.add_subparsers(dest="ppo_command", required=True)
    pt = ppo_sub.add_parser("train", help="train PPO on the Gymnasium view")
    pt.add_argument("--preset", default="avoid-continuous", choices=AVOID_PRESETS, help="env preset")
    pt.add_argument("--timesteps", type=positive_int, default=100_000, help="env steps in all (with --resume too)")
    pt.add_argument("--envs", type=positive_int, default=2, help="SubprocVecEnv workers")
    pt.add_argument("--observation", default="state", choices=OBSERVATIONS,
                    help="what PPO sees: ball states (MlpPolicy) or the 32x32 frames, 4 stacked (CnnPolicy, SmallCNN)")
    pt.add_argument("--ball-policy", default="passive", choices=sorted(BALL_POLICIES), help="script of the other balls")
    _ball_colors(pt)
    pt.add_argument("--eval-freq", type=positive_int, default=10_000, help="env steps between evaluations")
    pt.add_argument("--checkpoint-freq", type=positive_int, default=50_000, help="env steps between SB3 checkpoints")
    pt.add_argument("--seed", type=nonnegative_int, default=0, help="seed of PPO and the environments")
    pt.add_argument("--out", required=True, help="run directory: SB3 zips, evaluations, policy.json")
    pt.add_argument("--tensorboard", action="store_true", help="also log to --out/tensorboard")
    pt.add_argument("--resume", action="store_true",
                    help="continue from the newest checkpoint in --out (interrupted.zip after Ctrl-C)")
    pt.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    pt.set_defaults(func=cmd_ppo_train)
    pe = ppo_sub.add_parser("eval", help="evaluate a trained PPO policy like the MPC policies")
    pe.add_argument("--model", required=True, help="policy.json written by `gnn-agent ppo train`")
    _episode_options(pe, "reports/ppo-eval")
    pe.set_defaults(func=cmd_ppo_eval)


def _add_compare(sub) -> None:
    from .compare import PRESETS as COMPARE_PRESETS
    from .driving import report

    cmp_ = sub.add_parser("compare", help="PPO vs MPC: collision rate against environment samples (billiards); "
                                          "with --scene highway|intersection the driving comparison")
    cmp_.add_argument("--scene", default="billiards", choices=["billiards", *sorted(report.SCENES)],
                      help="billiards: the avoidance presets; highway, intersection: highway-env (docs/driving.md)")
    mode = cmp_.add_mutually_exclusive_group()
    mode.add_argument("--quick", action="store_true", help="small budgets, a few minutes (the default)")
    mode.add_argument("--full", action="store_true", help="PPO up to 1e6 steps, GNN datasets up to 1e5 transitions")
    mode.add_argument("--pixels", action="store_true",
                      help="from pixels: PPO on frames up to 1e6 steps vs MPC on the pixel model (2e4 frames)")
    cmp_.add_argument("--presets", nargs="+", default=None, choices=COMPARE_PRESETS,
                      help=f"billiards presets to compare on (default: {' '.join(COMPARE_PRESETS)})")
    cmp_.add_argument("--seed", type=nonnegative_int, default=0, help="seed of data, training and evaluation")
    cmp_.add_argument("--out", default=None, help="report directory; a rerun continues it (default: reports/compare; "
                      f"with a driving scene {report.DEFAULT_OUT.replace('{scene}', 'SCENE')})")
    driving = cmp_.add_argument_group("driving scenes (--scene highway|intersection)")
    report.add_arguments(driving, skip=("scene", "seed"))
    driving.add_argument("--data", default=None, help="folder for the recorded windows (default: --out)")
    cmp_.set_defaults(func=cmd_compare)


def build_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(prog="gnn-agent", description="GNN world models and planners for billiards-env")
    parser.add_argument("--version", action="version", version=f"gnn-agent {__version__}")
    sub = parser.add_subparsers(dest="command", required=True)
    for add in (_add_train, _add_models, _add_evaluate, _add_ppo, _add_compare):
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, OSError, MissingExtraError) as exc:  # DatasetError, CheckpointError, TrainingError: ValueErrors
        print(f"gnn-agent: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("gnn-agent: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
