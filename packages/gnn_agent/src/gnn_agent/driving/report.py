"""The driving comparison: data, world model, seeded episodes, report (docs/driving.md section 3).

``gnn-agent compare --scene highway`` (or ``python -m gnn_agent.driving --scene highway``)
records ground-truth windows (sticky random actions), trains the vehicle GNN, measures it
against constant velocity on a test recording, evaluates random, always-IDLE, SB3 DQN and PPO
(driving.baselines) and GNN-MPC on the same seeded episodes, and on the intersection, with
``--pair-episodes``, two cars planning with the GNN (driving.multi); it writes ``report.md``
(tables with 95% intervals), ``rows.json``, ``returns.png`` and a GIF of one GNN-MPC episode.
Every stage is kept in the output folder (recordings, ``model.safetensors``, the SB3 weights,
``episodes-METHOD.json``) with the settings it was made with, and reused by a rerun; ``timings.json`` keeps
the seconds each stage took when it was made. The keys of the
model, the SB3 weights and the episodes name the scene, so one output folder given to two scenes
makes each its own (the recordings' file names carry the scene).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

from billiards_env.arguments import ArgumentParser

from ..extras import require
from ..options import add_options, from_args, nonnegative_float, nonnegative_int, option, positive_float, positive_int
from ..planning import CEMConfig
from ..storage import atomic_write, save_figure, sha256_file, write_gif, write_json
from . import baselines, data, multi, train
from .adapter import DEFAULT_INTENT, SCENES, scene
from .model import DrivingWorldModel, load_model, save_model
from .mpc import ARRIVAL_RULE, ConstantDriver, Episode, MPCDriver, RandomDriver, reserve_heap, run_episode, summarize
from .oracle import OracleDriver

#: evaluation episodes are seeded EVAL_SEED + i, apart from every recording seed
EVAL_SEED = 10_000
TEST_SEED = 100_000
#: round r of ``--planner-transitions`` plays episodes seeded PLANNER_SEED + 1000 seed + 2000 (r - 1) + i: apart from the
#: rest and from the validation seeds of benchmarks/driving_tuning.py (20000..) while a round plays under 2000 episodes
#: and 1000 seed + 2000 rounds stays under 60000
PLANNER_SEED = 40_000
#: the report folder of a scene when none is named
DEFAULT_OUT = "reports/driving/{scene}"


#: every method of the comparison; ``dqn`` and ``ppo`` train for ``transitions`` steps, ``dqn-N`` and
#: ``ppo-N`` for N (driving.baselines)
METHODS = ("random", "idle", "dqn", "ppo", "gnn-mpc")
#: methods run only when named: ``oracle``, MPC on copies of the true simulator (driving.oracle)
EXTRA_METHODS = ("oracle",)
#: the methods of the two-car episodes
PAIR_METHODS = ("random", "idle", "gnn-mpc")


def method_names(text: str) -> str:
    """Comma-separated methods: random, idle, gnn-mpc, dqn, ppo, dqn-N, ppo-N, oracle."""
    names = [x for x in text.split(",") if x]
    try:
        bad = [m for m in names if m not in METHODS + EXTRA_METHODS and baselines.parse(m, 1) is None]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    if bad or not names:
        raise argparse.ArgumentTypeError(f"unknown methods {bad}; choose from "
                                         f"{', '.join(METHODS + EXTRA_METHODS)}, dqn-N, ppo-N")
    return ",".join(names)


def scene_name(text: str) -> str:
    """A name of :data:`SCENES`."""
    if text not in SCENES:
        raise argparse.ArgumentTypeError(f"unknown scene {text!r}; choose from {', '.join(sorted(SCENES))}")
    return text


@dataclass
class Settings:
    scene: str = option("highway", "driving scene: highway (highway-fast-v0), intersection (intersection-v0), or "
                        "highway-continuous and intersection-continuous (the same with ContinuousAction; methods random, "
                        "idle, ppo, gnn-mpc)",
                        scene_name)
    transitions: int = option(10_000, "training transitions recorded for the GNN (and the steps of dqn, ppo)",
                              positive_int)
    test_transitions: int = option(2_000, "test transitions recorded for the world-model figures", positive_int)
    train_steps: int = option(2_000, "GNN training steps", positive_int)
    hidden: int = option(train.TrainConfig.hidden, "width of the GNN's MLPs", positive_int)
    unroll: int = option(train.TrainConfig.unroll, "steps the training loss unrolls the GNN on its own predictions "
                         f"(at most {data.HORIZON}, the recorded windows' length)", positive_int)
    train_seconds: float = option(train.TrainConfig.max_seconds, "wall-clock cap of the GNN training in seconds; a "
                                  "run it cuts short says so in the report (the cap is in the model's key: another "
                                  "value retrains)", positive_float)
    episodes: int = option(50, f"evaluation episodes per method, seeds {EVAL_SEED}..", positive_int)
    horizon: int = option(5, "MPC planning horizon (steps)", positive_int)
    population: int = option(64, "CEM candidates per iteration", positive_int)
    iterations: int = option(3, "CEM iterations per decision", positive_int)
    crash_cost: float = option(10.0, "planner cost of a crash (the episode it ends)", nonnegative_float)
    progress_reward: float = option(0.0, "planner reward of the ego's progress along its route, per step at top "
                                    "speed (0: off)", nonnegative_float)
    arrival_reward: float = option(0.0, "planner bonus for the ego's arrival, after which nothing counts "
                                   "(intersection; 0: off)", nonnegative_float)
    overlap: bool = option(False, "the planner's crash probability also from a geometric test of the predicted rows "
                           "(the ego's box against each other vehicle's within each step, driving.mpc."
                           "overlap_probability), combined with the collision head's by noisy-or")
    methods: str = option(",".join(METHODS), "comma-separated methods (dqn-N, ppo-N: SB3 trained for N steps)",
                          method_names)
    pair_episodes: int = option(0, f"episodes of {multi.ENV_ID} (two cars, each planning with the GNN; "
                                "intersection only) for random, idle, gnn-mpc", nonnegative_int)
    pair_shared: bool = option(False, "the two-car episodes also with shared plans (gnn-mpc-shared: each car's "
                               "rollouts follow the other car's announced plan, driving.multi.SharingDriver)")
    pair_joint: bool = option(False, "the two-car episodes also with one plan for both cars (gnn-mpc-joint: one CEM "
                              "over both cars' meta-actions for the pair's reward, driving.multi.JointDriver)")
    pair_transitions: int = option(0, f"training windows recorded in {multi.ENV_ID} (each controlled car's rows around "
                                   "itself; its second car comes from the west, an approach intersection-v0 never "
                                   "drives) and added to the GNN's training data (intersection only)", nonnegative_int)
    planner_transitions: int = option(0, "training windows recorded with GNN-MPC itself driving (the report's planner "
                                      "on a GNN trained on the data policy's windows), added to them, and the GNN "
                                      "trained again on both: a round of DAgger, which shows the collision head the "
                                      "planner's own trajectories (docs/driving.md section 3.4)", nonnegative_int)
    planner_rounds: int = option(1, "rounds of --planner-transitions, each driven by the model of the round before "
                                 "and adding as many windows", positive_int)
    oracle_depth: int = option(3, "steps each candidate of the oracle (MPC on copies of the true simulator) "
                               "plays", positive_int)
    intent: bool = option(DEFAULT_INTENT, "record and plan with highway-env's observe_intentions (each vehicle's direction to "
                          "the end of its route, cos_d and sin_d: an extra observation the default env does not give) "
                          "and train the GNN to read it")
    seed: int = option(0, "seed of the recordings, the training and the SB3 baselines", nonnegative_int)

    def method_list(self) -> list[str]:
        """The methods, ``dqn`` and ``ppo`` named by their step budget (``dqn-6000``)."""
        out = []
        for m in self.methods.split(","):
            b = baselines.parse(m, self.transitions)
            out.append(f"{b[0]}-{b[1]}" if b else m)
        return list(dict.fromkeys(out))


def _stage(path: Path, key: dict, make, load, save, note=None):
    """Reuse ``path`` if its sidecar key matches, else make and save it (and ``note(seconds)`` it took)."""
    key_path = path.with_name(path.name + ".key.json")
    if path.exists() and key_path.exists() and json.loads(key_path.read_text()) == key:
        return load(path)
    start = time.perf_counter()
    obj = make()
    save(obj, path)
    write_json(key_path, key)
    if note:
        note(time.perf_counter() - start)
    return obj


def episode_key(s, episodes: int) -> dict:
    """What every method's episodes of scene ``s`` depend on before the method's own settings: the scene,
    the number of episodes and, where the ego steers itself at exits, the arrival rule (so that episodes
    counted under another rule are played again)."""
    key: dict = {"scene": s.name, "episodes": episodes}
    if s.free_ego_at_exits:
        key["arrivals"] = ARRIVAL_RULE
    return key


def _driver(method: str, s, world, cem: CEMConfig, cfg: Settings):
    if method == "gnn-mpc":
        return MPCDriver(world, s.name, cem, crash_cost=cfg.crash_cost, progress_reward=cfg.progress_reward,
                         arrival_reward=cfg.arrival_reward, overlap=cfg.overlap)
    if method == "oracle":
        return OracleDriver(s.name, depth=cfg.oracle_depth, crash_cost=cfg.crash_cost)
    return {"random": lambda: RandomDriver(s.actions, continuous=s.continuous),
            "idle": lambda: ConstantDriver(s.idle_action())}[method]()


def _pair_drivers(method: str, s, world, cem: CEMConfig, cfg: Settings) -> list:
    """The two cars' policies of a pair method (``gnn-mpc-shared``: :func:`multi.sharing_drivers`;
    ``gnn-mpc-joint``: one :class:`multi.JointDriver` for both)."""
    terms = dict(crash_cost=cfg.crash_cost, progress_reward=cfg.progress_reward, arrival_reward=cfg.arrival_reward,
                 overlap=cfg.overlap)
    if method == "gnn-mpc-shared":
        return multi.sharing_drivers(world, cem=cem, **terms)
    if method == "gnn-mpc-joint":
        return multi.JointDriver(world, cem=cem, **terms)
    return [_driver(method, s, world, cem, cfg) for _ in range(2)]


def _episodes(path: Path, key: dict, cls, note, make) -> list:
    """The episodes in ``path`` if its sidecar key matches, else ``make()``'s, saved with the key."""
    return _stage(path, key, make, lambda p: [cls(**e) for e in json.loads(p.read_text())],
                  lambda episodes, p: write_json(p, [asdict(e) for e in episodes]), note)


def _baseline(out: Path, name: str, algo: str, steps: int, seed: int, note=None):
    """An SB3 baseline trained (or reloaded) and the path of its weights."""
    weights = out / f"{algo}-{steps}.safetensors"
    key = {"scene": name, "algo": algo, "steps": steps, "seed": seed,
           "hyperparameters": baselines.hyperparameters(algo, steps)}
    model = _stage(weights, key, lambda: baselines.train(algo, name, steps, seed=seed),
                   lambda p: baselines.load(algo, name, steps, p, seed=seed), baselines.save, note)
    return model, weights


def run(settings: Settings, out: str | os.PathLike, log=print, data_dir: str | os.PathLike | None = None) -> dict:
    s, cfg = scene(settings.scene), settings
    if cfg.pair_episodes and s.name != multi.SCENE:
        raise ValueError(f"--pair-episodes is for --scene {multi.SCENE} ({multi.ENV_ID}), not {s.name}")
    for flag, on in (("--pair-shared", cfg.pair_shared), ("--pair-joint", cfg.pair_joint)):
        if on and not (cfg.pair_episodes and "gnn-mpc" in cfg.method_list()):
            raise ValueError(f"{flag} adds a row to the two-car episodes of gnn-mpc: pass --pair-episodes N "
                             "and gnn-mpc among --methods")
    if cfg.pair_transitions and s.name != multi.SCENE:
        raise ValueError(f"--pair-transitions records {multi.ENV_ID}: it is for --scene {multi.SCENE}, not {s.name}")
    if cfg.pair_joint and cfg.arrival_reward:
        raise ValueError("--pair-joint plans without an arrival reward: pass --arrival-reward 0 or drop --pair-joint")
    if cfg.planner_rounds > 1 and not cfg.planner_transitions:
        raise ValueError(f"--planner-rounds {cfg.planner_rounds} are rounds of --planner-transitions: pass N > 0 too")
    if cfg.unroll > data.HORIZON:
        raise ValueError(f"--unroll {cfg.unroll}: the recorded windows have {data.HORIZON} steps; pass at most that")
    if cfg.arrival_reward and s.base != "intersection":
        raise ValueError(f"--arrival-reward is for the intersection's scenes (the scenes with exits), not {s.name}")
    if s.continuous:  # DQN has no continuous form; the oracle's candidates are meta-actions
        bad = [m for m in cfg.method_list() if m == "oracle" or m.startswith("dqn-")]
        if bad:
            raise ValueError(f"--scene {s.name} (continuous actions) runs the methods random, idle (the zero action), "
                             f"ppo and gnn-mpc, not {bad}: pass --methods random,idle,ppo,gnn-mpc")
    require("driving")  # before minutes of recording and training, not at the first row that needs it
    padded = reserve_heap()  # the GNN's rollouts without a page fault per freed page (mpc.reserve_heap)
    if any(baselines.parse(m, 1) for m in cfg.method_list()):
        require("ppo")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    src = Path(data_dir) if data_dir else out
    src.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    # the seconds each stage took when it was made, kept in the folder so that a rerun that reuses a stage
    # still reports its time (and an interrupted run keeps those of the stages it finished)
    timings_path = out / "timings.json"
    timings: dict[str, float] = json.loads(timings_path.read_text()) if timings_path.exists() else {}

    def note(name):
        def record(seconds):
            timings[name] = round(seconds, 1)
            write_json(timings_path, timings)
        return record

    # the recordings with intent are other files (the same seeds, two more columns); the keys name it only where on,
    # so that the recordings and models without it keep theirs
    tag, on = ("-intent", {"intent": True}) if cfg.intent else ("", {})
    # the route-following policy's recordings name it (only there, so that the other scenes' keep their keys): a
    # recording of its first version, which could reverse, is made again
    recorded_by = data.policy_name(s)
    if recorded_by == "route-random":
        on = {**on, "policy": recorded_by}
    train_w = _stage(
        src / f"{s.name}{tag}-train.npz", {"transitions": cfg.transitions, "seed": cfg.seed, "format": data.FORMAT,
                                           **on},
        lambda: data.record(s.name, cfg.transitions, seed=cfg.seed, intent=cfg.intent), data.load, data.save,
        note("record_train"))
    test_w = _stage(
        src / f"{s.name}{tag}-test.npz", {"transitions": cfg.test_transitions, "seed": TEST_SEED,
                                          "format": data.FORMAT, **on},
        lambda: data.record(s.name, cfg.test_transitions, seed=TEST_SEED, intent=cfg.intent), data.load, data.save,
        note("record_test"))
    if cfg.pair_transitions:  # the two-car scene's windows beside intersection-v0's: the west approach's egos
        pair_w = _stage(
            src / f"{s.name}{tag}-pair-train.npz", {"transitions": cfg.pair_transitions, "seed": cfg.seed,
                                                    "format": data.FORMAT, "pair": True, **on},
            lambda: data.record(s.name, cfg.pair_transitions, seed=cfg.seed, intent=cfg.intent, pair=True),
            data.load, data.save, note("record_pair_train"))
        train_w = data.concatenate([train_w, pair_w])
    log(f"{s.name}: {len(train_w)} train / {len(test_w)} test windows")
    tcfg = train.TrainConfig(steps=cfg.train_steps, seed=cfg.seed, intent=cfg.intent, hidden=cfg.hidden,
                             unroll=cfg.unroll, max_seconds=cfg.train_seconds)
    train_key = {k: v for k, v in asdict(tcfg).items() if k != "intent" or v}
    model_key = {"scene": s.name, "train": train_key, "transitions": cfg.transitions, "seed": cfg.seed,
                 **({"pair_transitions": cfg.pair_transitions} if cfg.pair_transitions else {}),
                 **({"ego_kinematics": True} if s.ego_kinematics else {})}
    cem = CEMConfig(horizon=cfg.horizon, population=cfg.population, elites=8, iterations=cfg.iterations)
    # the planner's settings, in the keys of what GNN-MPC makes; the optional cost terms only where on, so that the
    # episodes of the default cost keep their keys
    planner_key = {"cem": asdict(cem), "crash_cost": cfg.crash_cost,
                   **{k: getattr(cfg, k) for k in ("progress_reward", "arrival_reward", "overlap") if getattr(cfg, k)}}

    def trained(path: Path, key: dict, windows, name: str):
        return _stage(path, key, lambda: train.train(windows, tcfg, log=log), lambda p: load_model(p).net,
                      lambda net, p: save_model(net, p), note(name))

    if not cfg.planner_transitions:
        model = trained(out / "model.safetensors", model_key, train_w, "train")
    else:  # DAgger: each round the planner drives on the last model, and a model is trained on every window so far
        model_path = out / "model-data.safetensors"
        model = trained(model_path, model_key, train_w, "train_data")
        windows_made = []
        for r in range(1, cfg.planner_rounds + 1):
            seed_r = PLANNER_SEED + 1000 * cfg.seed + 2000 * (r - 1)
            path = out / f"{s.name}{tag}-planner-train{'' if r == 1 else f'-{r}'}.npz"
            planner_w = _stage(  # (_stage calls the lambda at once, so the loop's variables are this round's)
                path, {"transitions": cfg.planner_transitions, "seed": seed_r, "format": data.FORMAT, **on,
                       "planner": planner_key, "model": sha256_file(model_path)},
                lambda: data.record(s.name, cfg.planner_transitions, seed=seed_r, intent=cfg.intent,  # noqa: B023
                                    policy=_driver("gnn-mpc", s, DrivingWorldModel(model), cem, cfg)),  # noqa: B023
                data.load, data.save, note(f"record_planner_train_{r}"))
            log(f"{s.name}: round {r}, {len(planner_w)} windows driven by GNN-MPC "
                f"({int(planner_w.crash[:, 0].sum())} crashes)")
            train_w = data.concatenate([train_w, planner_w])
            windows_made.append(sha256_file(path))
            model_path = out / ("model.safetensors" if r == cfg.planner_rounds else f"model-round{r}.safetensors")
            model = trained(model_path, {**model_key, "planner_transitions": cfg.planner_transitions,
                                         "planner_windows": windows_made}, train_w,
                            "train" if r == cfg.planner_rounds else f"train_round{r}")
    metrics = train.evaluate(model, test_w)
    log("world model: " + ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                                    for k, v in metrics.items()))
    world = DrivingWorldModel(model)
    rows, gif = [], None
    # what GNN-MPC's episodes depend on: the planner's settings and the model file
    mpc_key = {**planner_key, "model": sha256_file(out / "model.safetensors")}
    for method in cfg.method_list():
        key = episode_key(s, cfg.episodes)
        env = None
        baseline = baselines.parse(method, cfg.transitions)
        if baseline:
            sb3, weights = _baseline(out, s.name, *baseline, cfg.seed, note(f"train_{method}"))
            policy, env = baselines.SB3Driver(sb3), baselines.make_env(s.name)
            key.update(weights=sha256_file(weights))
        else:
            policy = _driver(method, s, world, cem, cfg)
            if method == "gnn-mpc":
                key.update(mpc_key)
            if method == "oracle":
                key.update(depth=cfg.oracle_depth, crash_cost=cfg.crash_cost)
        episodes = _episodes(out / f"episodes-{method}.json", key, Episode, note(f"episodes-{method}"),
                             lambda p=policy, e=env: [
            run_episode(s.name, p, EVAL_SEED + i, env=e) for i in range(cfg.episodes)])
        if env is not None:
            env.close()
        row = summarize(method, episodes)
        rows.append(row)
        log(f"{method}: return {row['return']:.2f} +- {row['return_ci']:.2f}, crashes {row['crash_rate']:.2f}, "
            f"arrivals {row['arrival_rate']:.2f}, latency {row['latency_median_ms']:.1f} ms")
    pair_rows = []
    if cfg.pair_episodes and s.name == multi.SCENE:
        pair_methods = [m for m in cfg.method_list() if m in PAIR_METHODS]
        pair_methods += ["gnn-mpc-shared"] * cfg.pair_shared + ["gnn-mpc-joint"] * cfg.pair_joint
        for method in pair_methods:
            key = {"episodes": cfg.pair_episodes, "env": multi.ENV_ID}
            if method.startswith("gnn-mpc"):
                key.update(mpc_key)
            if method.startswith("gnn-mpc-"):  # the variant: shared or joint
                key[method.removeprefix("gnn-mpc-")] = True
            episodes = _episodes(out / f"pair-episodes-{method}.json", key, multi.PairEpisode,
                                 note(f"pair-episodes-{method}"), lambda m=method: [
                multi.run_episode(_pair_drivers(m, s, world, cem, cfg), EVAL_SEED + i)
                for i in range(cfg.pair_episodes)])
            row = multi.summarize(method, episodes)
            pair_rows.append(row)
            log(f"pair {method}: crash (either car) {row['pair_crash_rate']:.2f}, both arrived "
                f"{row['both_arrived_rate']:.2f}, car arrivals {row['car_arrival_rate']:.2f}")
    if "gnn-mpc" in cfg.method_list():
        policy = _driver("gnn-mpc", s, world, cem, cfg)
        gif = run_episode(s.name, policy, EVAL_SEED, record=True)
        write_gif(out / "gnn-mpc.gif", gif.frames, fps=3)
    result = {"settings": asdict(cfg), "scene": asdict(s), "metrics": metrics, "rows": rows, "pair_rows": pair_rows,
              "steps_trained": model.steps_trained, "timings_s": timings,
              "seconds": round(time.perf_counter() - t0, 1), "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
              "heap_pad": padded}
    write_json(out / "rows.json", result)
    if rows:
        _plot(rows, out / "returns.png", s)
    atomic_write(out / "report.md", _markdown(result, gif is not None))
    return result


def _plot(rows: list[dict], path: Path, s) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(max(8, 1.3 * len(rows)), 3.8))
    names = [r["method"] for r in rows]
    x = np.arange(len(rows))
    axes[0].bar(x, [r["return"] for r in rows], yerr=[r["return_ci"] for r in rows], capsize=4, color="tab:blue")
    axes[0].set_title("return (95% CI)")
    rate = np.array([r["crash_rate"] for r in rows])
    lo, hi = np.array([r["crash_ci"] for r in rows]).T
    axes[1].bar(x, rate, yerr=[rate - lo, hi - rate], capsize=4, color="tab:red")
    axes[1].set_title("crash rate (Wilson 95%)")
    axes[1].set_ylim(0, 1)
    for ax in axes:
        ax.set_xticks(x, names, rotation=30, ha="right", fontsize=8)
    # the scene in the figure's title: a subplot's title as long as this is cut off at 5 rows
    fig.suptitle(f"{s.env_id}{', continuous actions' if s.continuous else ''}: {rows[0]['episodes']} seeded "
                 "episodes per method", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path)


def _steps(result: dict) -> str:
    """The GNN's training steps, and the cut where ``--train-seconds`` stopped the run early."""
    planned, run = result["settings"]["train_steps"], result.get("steps_trained")
    if run is None:  # a model file written before the trainer recorded it
        return f"{planned} (steps run not recorded)"
    if run == planned:
        return str(planned)
    return f"{run} (cut from {planned} by --train-seconds {result['settings']['train_seconds']:g})"


def _markdown(result: dict, gif: bool) -> str:
    s, cfg, m = result["scene"], result["settings"], result["metrics"]
    sc = scene(s["name"])
    continuous = sc.continuous
    lines = [f"# gnn-agent on {s['env_id']}" + (" with continuous actions" if continuous else ""), "",
             f"{cfg['transitions']} training transitions ("
             + (f"continuous [acceleration, steering] from the {data.policy_name(sc)} data policy; "
                "idle: the zero action" if continuous else "sticky random actions")
             + (f"; and {cfg['pair_transitions']} windows of the two controlled cars of intersection-multi-agent-v0, "
                "each around itself" if cfg.get("pair_transitions") else "")
             + (f"; and {cfg['planner_transitions']} windows driven by GNN-MPC with the planner below on a GNN trained "
                "on the data policy's alone, the GNN trained again on both"
                + (f", {cfg['planner_rounds']} such rounds of DAgger, each driven by the last round's GNN"
                   if cfg.get("planner_rounds", 1) > 1 else " (DAgger's first round)")
                if cfg.get("planner_transitions") else "")
             + f"), {_steps(result)} GNN training steps (hidden {cfg['hidden']}, loss unrolled over "
             f"{cfg['unroll']}); {cfg['episodes']} seeded episodes per method (seeds {EVAL_SEED}..). Machine: "
             f"{result['machine']}; {result['seconds']:.0f} s in all"
             + ("" if "heap_pad" not in result else "; heap pad " + ("on" if result["heap_pad"] else "off (no glibc mallopt)")
                + " for the episodes played in this run (driving.mpc.reserve_heap; reused episodes keep their times)")
             + "."
             + (" Intent on: every row has highway-env's observe_intentions columns (cos_d, sin_d), which the GNN "
                "reads and GNN-MPC observes; the default env does not show them." if cfg.get("intent") else ""), "",
             "## World model (test recording, seed 100000)", "",
             "| | GNN (m) | constant velocity (m) | ratio |", "|---|---|---|---|"]
    for who in ("vehicles", "ego"):
        for k in (1, 5):
            if f"{who}_{k}step_gnn_m" in m:
                lines.append(f"| {who}, {k}-step position error | {m[f'{who}_{k}step_gnn_m']:.3f} | "
                             f"{m[f'{who}_{k}step_cv_m']:.3f} | {m[f'{who}_{k}step_ratio']:.2f} |")
    def auc_text(key: str) -> str:  # the reports written before the intervals have none
        return f"{m[key]:.3f}" + (f" [{m[key + '_low']:.3f}, {m[key + '_high']:.3f}]" if key + "_low" in m else "")

    lines += ["", f"Collision AUC (1 step, from recorded states): {auc_text('collision_auc')} the head's"
              + (f", {auc_text('collision_auc_overlap')} with the geometric overlap term as GNN-MPC reads it"
                 if cfg.get("overlap") and "collision_auc_overlap" in m else "")
              + f" ({m['collision_positives']} crashes in {m['collision_samples']} steps"
              + (f" of {m['collision_episodes']} episodes; bootstrap 95% intervals over the episodes"
                 if "collision_episodes" in m else "") + ").", "",
              "## Policies", "",
              "dqn-N, ppo-N: SB3 DQN / PPO (MlpPolicy, highway-env's own hyperparameters for highway-fast-v0's "
              "meta-actions on every scene, and its normalized observation) trained for N environment steps; "
              "the same seeded episodes as every row. GNN-MPC: "
              f"CEM horizon {cfg['horizon']}, {cfg['population']} candidates, {cfg['iterations']} iterations, crash "
              f"cost {cfg['crash_cost']:g}, progress reward {cfg['progress_reward']:g}, arrival reward "
              f"{cfg['arrival_reward']:g}" + (", with the geometric overlap term" if cfg.get("overlap") else "") + "."
              + (" Arrivals: highway-env's rule, on the road and not on the exit beside the ego's start "
                 "(driving.mpc.has_arrived; the env still ends such an episode and pays its arrival reward)."
                 if sc.free_ego_at_exits else ""), "",
              "| method | return (95% CI) | crash rate (Wilson 95%) | arrival rate | steps | decision ms (median / p95) |",
              "|---|---|---|---|---|---|"]
    for r in result["rows"]:
        lo, hi = r["crash_ci"]
        lines.append(f"| {r['method']} | {r['return']:.2f} +- {r['return_ci']:.2f} | {r['crash_rate']:.2f} "
                     f"[{lo:.2f}, {hi:.2f}] | {r['arrival_rate']:.2f} | {r['steps']:.1f} | "
                     f"{r['latency_median_ms']:.1f} / {r['latency_p95_ms']:.1f} |")
    if result["pair_rows"]:
        lines += ["", f"## Two controlled vehicles ({multi.ENV_ID})", "",
                  f"{cfg['pair_episodes']} seeded episodes (seeds {EVAL_SEED}..); each car plans with the same GNN "
                  "on its own ego-centric graph (gnn-mpc-shared: its rollouts follow the other car's announced "
                  "plan; gnn-mpc-joint: one plan over both cars' actions, one decision per step for both). The "
                  "episode ends when either car crashes. Rates with Wilson 95% "
                  "intervals; per car: over the 2 x episodes car-episodes.", "",
                  "| method | return (95% CI) | crash, either car | both arrived | crash rate per car | "
                  "arrival rate per car | steps | decision ms per car, joint: per pair (median / p95) |",
                  "|---|---|---|---|---|---|---|---|"]

        def rate(r, name):
            lo, hi = r[name.replace("_rate", "_ci")]
            return f"{r[name]:.2f} [{lo:.2f}, {hi:.2f}]"

        for r in result["pair_rows"]:
            lines.append(f"| {r['method']} | {r['return']:.2f} +- {r['return_ci']:.2f} | {rate(r, 'pair_crash_rate')} | "
                         f"{rate(r, 'both_arrived_rate')} | {rate(r, 'car_crash_rate')} | "
                         f"{rate(r, 'car_arrival_rate')} | {r['steps']:.1f} | {r['latency_median_ms']:.1f} / "
                         f"{r['latency_p95_ms']:.1f} |")
    lines += ["", "![returns](returns.png)", ""]
    if gif:
        lines += ["One GNN-MPC episode (seed 10000):", "", "![gnn-mpc](gnn-mpc.gif)", ""]
    lines += ["Seconds each stage took when it was made (a rerun reuses and keeps them): "
              + ", ".join(f"{k} {v}" for k, v in result["timings_s"].items()), ""]
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser, skip: tuple[str, ...] = ()) -> None:
    """The options of :class:`Settings` (all but ``skip``), with their defaults and help."""
    add_options(parser, Settings, [f.name for f in fields(Settings) if f.name not in skip])


def settings(args: argparse.Namespace, **overrides) -> Settings:
    return from_args(Settings, args, **overrides)


def main(argv=None) -> int:
    p = ArgumentParser(prog="python -m gnn_agent.driving", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    p.add_argument("--out", default=None, help=f"report folder; a rerun continues it (default: {DEFAULT_OUT})")
    p.add_argument("--data", default=None, help="folder for the recorded windows (default: --out)")
    a = p.parse_args(argv)
    cfg = settings(a)
    run(cfg, a.out or DEFAULT_OUT.format(scene=cfg.scene), data_dir=a.data)
    return 0
