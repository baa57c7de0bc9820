"""The gnn-agent command line."""

import csv
import json

import pytest

from billiards_env import datasets
from gnn_agent import load_model
from gnn_agent.cli import main


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("disc")
    for split, n in (("train", 30), ("test", 10)):
        datasets.save(datasets.generate("avoid-discrete", "monte-carlo", n, 25, seed=2, split=split, images=False),
                      root / f"{split}.npz")
    return root


def test_train_evaluate_model_export(data_dir, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "--data", str(data_dir), "--out", str(run), "--epochs", "2", "--steps-per-epoch", "10",
                 "--batch-size", "16", "--hidden", "16", "--eval-windows", "40", "--gifs", "1", "-q"]) == 0
    out = capsys.readouterr().out
    assert "1-step RMSE" in out and "contact AUC" in out
    assert main(["evaluate-model", "--model", str(run), "--data", str(data_dir), "--windows", "50"]) == 0
    table = capsys.readouterr().out
    assert "| 10-step position RMSE |" in table and "| contact-head AUC |" in table
    assert main(["export", "--run", str(run), "--name", "mine", "--into", str(tmp_path / "models")]) == 0
    files = json.loads((tmp_path / "models" / "mine.json").read_text())["files"]
    assert (tmp_path / "models" / files["weights"]).is_file() and files["weights"].startswith("mine-")
    assert "optim" not in files and not list((tmp_path / "models").glob("*.optim.safetensors"))
    assert load_model(tmp_path / "models" / "mine.json").net.config.hidden == 16


def test_evaluate_writes_table_csv_plot_and_gifs(tmp_path, capsys):
    out = tmp_path / "eval"
    assert main(["evaluate", "--policy", "gnn-mpc,gt-mpc,random", "--preset", "avoid-discrete", "--episodes", "2",
                 "--horizons", "2,3", "--population", "6", "--elites", "2", "--iterations", "1", "--batch", "2",
                 "--out", str(out), "-q"]) == 0
    table = (out / "table.md").read_text()
    for method, h in (("gnn-mpc", 2), ("gnn-mpc", 3), ("gt-mpc", 2), ("gt-mpc", 3)):
        assert f"| {method} | {h} | 2 |" in table
    assert "| random |  | 2 |" in table
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert len(rows) == 5 and {"collision_rate", "ci_low", "ci_high", "se", "latency_median_ms",
                               "latency_p95_ms"} <= set(rows[0])
    for r in rows:  # the interval holds the rate and is never empty (2 episodes of 100 steps: CP's bound at least)
        assert float(r["ci_low"]) <= float(r["collision_rate"]) <= float(r["ci_high"])
        assert float(r["ci_high"]) >= 0.0183
    assert "| 95% interval |" in table and "Against random" in table
    assert (out / "collision_rates.png").is_file()
    assert (out / "gnn-mpc-h2.gif").is_file() and (out / "random.gif").is_file()
    assert f"report: {out / 'table.md'}" in capsys.readouterr().out


def test_evaluate_with_mcts(tmp_path, capsys):
    """--planner mcts: the horizon is the tree depth; MCTS on a continuous preset is a clean error."""
    assert main(["evaluate", "--policy", "gt-mpc", "--preset", "avoid-discrete", "--planner", "mcts", "--episodes", "1",
                 "--batch", "1", "--horizons", "2", "--expansions", "2", "--rollout-steps", "1", "--no-gifs", "-q",
                 "--out", str(tmp_path)]) == 0
    table = (tmp_path / "table.md").read_text()
    assert "planner mcts" in table and "| gt-mpc | 2 | 1 |" in table
    assert main(["evaluate", "--policy", "gt-mpc", "--preset", "avoid-continuous", "--planner", "mcts",
                 "--episodes", "1", "--out", str(tmp_path)]) == 2
    assert "discrete" in capsys.readouterr().err


def test_evaluate_rejects_bad_input(tmp_path, capsys):
    assert main(["evaluate", "--policy", "oracle", "--out", str(tmp_path)]) == 2
    assert "unknown policy" in capsys.readouterr().err
    assert main(["evaluate-model", "--model", str(tmp_path / "none"), "--data", str(tmp_path)]) == 2
    assert "no such checkpoint" in capsys.readouterr().err
    assert main(["evaluate", "--policy", "gnn-mpc", "--preset", "billiards", "--out", str(tmp_path)]) == 2
    assert "no GNN for preset billiards: pass --model" in capsys.readouterr().err


def test_evaluate_on_six_balls_defaults_to_the_continuous_model(tmp_path):
    """avoid-crowded has no shipped model of its own: the 3-ball continuous one plans among 6 balls."""
    assert main(["evaluate", "--policy", "gnn-mpc", "--preset", "avoid-crowded", "--episodes", "1", "--batch", "1",
                 "--horizons", "2", "--population", "4", "--elites", "2", "--iterations", "1", "--no-gifs", "-q",
                 "--out", str(tmp_path)]) == 0
    assert "| gnn-mpc | 2 | 1 |" in (tmp_path / "table.md").read_text()


@pytest.mark.parametrize(("argv", "message"), [
    (["--threads", "-1"], "--threads: must be >= 1"),
    (["--device", "foo"], "--device: must be cpu, cuda, cuda:N or mps"),
    (["--max-minutes", "-1"], "--max-minutes: must be > 0"),
    (["--lr", "1e30"], "--lr: must be <= 1.0"),
    (["--lr", "nan"], "--lr: must be a finite number"),
    (["--noise", "-0.1"], "--noise: must be >= 0"),
    (["--seed", "-1"], "--seed: must be >= 0"),
    (["--hidden", "0"], "--hidden: must be >= 1"),
    (["--fuse-positions", "2"], "--fuse-positions: must be <= 1"),
    (["--fuse-velocities", "-0.5"], "--fuse-velocities: must be >= 0"),
])
def test_train_refuses_bad_numbers_when_parsing(data_dir, tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as exit_:
        main(["train", "--data", str(data_dir), "--out", str(tmp_path / "run"), *argv])
    assert exit_.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()  # refused before anything was written


def test_train_options_come_from_the_config_dataclass():
    import dataclasses

    from gnn_agent.cli import build_parser
    from gnn_agent.training import TrainConfig

    args = build_parser().parse_args(["train", "--data", "d", "--out", "o"])
    for f in dataclasses.fields(TrainConfig):
        assert getattr(args, f.name) == f.default, f.name
    args = build_parser().parse_args(["train", "--data", "d", "--out", "o", "--no-augment", "--contact-weight", "2"])
    assert args.augment is False and args.contact_weight == 2.0


@pytest.mark.parametrize("name", ["../../x", "", ".hidden", "a/b"])
def test_export_refuses_names_that_leave_the_target_directory(data_dir, tmp_path, capsys, name):
    run = tmp_path / "run"
    assert main(["train", "--data", str(data_dir), "--out", str(run), "--epochs", "1", "--steps-per-epoch", "2",
                 "--batch-size", "8", "--hidden", "8", "--eval-windows", "8", "--gifs", "0", "-q"]) == 0
    into = tmp_path / "a" / "b" / "models"
    before = sorted(p for p in tmp_path.rglob("*"))
    assert main(["export", "--run", str(run), "--name", name, "--into", str(into)]) == 2
    assert "checkpoint name must be" in capsys.readouterr().err
    assert sorted(p for p in tmp_path.rglob("*")) == before  # nothing written anywhere
