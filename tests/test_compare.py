"""`gnn-agent compare` end to end, on tiny budgets."""

import dataclasses

from gnn_agent import compare
from gnn_agent.cli import main

#: the quick plan on tiny budgets (GT-MPC with CEM's 3 iterations, as a plan without the field had)
TINY = dataclasses.replace(compare.QUICK, name="tiny", ppo=(256,), gnn=(500,), episodes=2, gnn_minutes=0.02,
                           gt_population=4, gt_iterations=3)


def test_compare_quick_writes_a_report_listing_every_method(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(compare, "QUICK", TINY)
    assert main(["compare", "--quick", "--presets", "avoid-discrete", "--out", str(tmp_path)]) == 0
    report = (tmp_path / "report.md").read_text()
    for method, samples in (("random", "0"), ("gt-mpc", "0"), ("gnn-mpc", "500"), ("ppo", "256")):
        assert f"| avoid-discrete | {method} | {samples} |" in report, method
    assert "Sample efficiency" in report and "- avoid-discrete: " in report
    assert (tmp_path / "comparison.png").is_file()
    assert (tmp_path / "avoid-discrete-gnn-mpc-500.gif").is_file()
    assert f"report: {tmp_path / 'report.md'}" in capsys.readouterr().out


def test_efficiency_ratio():
    rows = [compare.Row("p", "gnn-mpc", 100_000, 0.01, 0.0, 0), compare.Row("p", "ppo", 20_000, 0.2, 0.0, 0),
            compare.Row("p", "ppo", 300_000, 0.009, 0.0, 0), compare.Row("p", "ppo", 1_000_000, 0.005, 0.0, 0)]
    assert compare.efficiency(rows, "p") == "PPO needed 300,000 samples to match GNN-MPC@100,000: 3.0x"
    rows = rows[:2]
    assert compare.efficiency(rows, "p").endswith("within 20,000 samples; GNN-MPC@100,000 (0.0100) already "
                                                  "beats PPO@20,000 (0.2000): ratio > 0.2x")
    rows += [compare.Row("p", "gnn-mpc", 10_000, 0.05, 0.0, 0), compare.Row("p", "gnn-mpc", 1_000, 0.3, 0.0, 0)]
    assert compare.efficiency(rows, "p").endswith("GNN-MPC@10,000 (0.0500) already beats PPO@20,000 (0.2000): ratio > 2.0x")


def test_compare_continues_after_an_interruption(tmp_path, monkeypatch):
    import json

    import pytest

    from gnn_agent import evaluation

    monkeypatch.setattr(compare, "QUICK", dataclasses.replace(TINY, ppo=(128, 256)))
    real = evaluation.run_episodes
    calls = []

    def interrupted_at_the_third(*args, **kwargs):
        if len(calls) == 2:
            raise KeyboardInterrupt
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(evaluation, "run_episodes", interrupted_at_the_third)
    with pytest.raises(KeyboardInterrupt):
        compare.run_compare(tmp_path, presets=["avoid-discrete"], log=lambda s: None)
    first = json.loads((tmp_path / "rows.json").read_text())["rows"]
    assert [r["method"] for r in first] == ["random", "gt-mpc"]
    monkeypatch.setattr(evaluation, "run_episodes", real)
    messages = []
    compare.run_compare(tmp_path, presets=["avoid-discrete"], log=messages.append)
    assert messages[0].startswith(f"continuing {tmp_path}: 2 rows")
    rows = json.loads((tmp_path / "rows.json").read_text())["rows"]
    assert rows[:2] == first  # kept, not measured again
    assert [(r["method"], r["samples"]) for r in rows[2:]] == [("gnn-mpc", 500), ("ppo", 128), ("ppo", 256)]
    report = (tmp_path / "report.md").read_text()
    assert "| avoid-discrete | ppo | 128 |" in report and "| avoid-discrete | ppo | 256 |" in report


def test_compare_refuses_a_directory_of_another_plan(tmp_path, monkeypatch):
    import pytest

    (tmp_path / "rows.json").write_text('{"mode": {"plan": "full", "seed": 0, "settings": {}}, "rows": []}')
    with pytest.raises(ValueError, match="another plan or seed"):
        compare.run_compare(tmp_path, quick=True, presets=["avoid-discrete"], log=lambda s: None)
    # the same plan name with other figures is another plan too
    compare._save_rows(tmp_path / "rows.json", {"plan": "quick", "seed": 0,
                                                "settings": dataclasses.asdict(dataclasses.replace(compare.QUICK,
                                                                                                   episodes=3))}, [], 0)
    with pytest.raises(ValueError, match="another plan or seed"):
        compare.run_compare(tmp_path, quick=True, presets=["avoid-discrete"], log=lambda s: None)


def test_plans_are_frozen_and_named():
    import pytest

    assert (compare.QUICK.name, compare.FULL.name) == ("quick", "full")
    assert compare.QUICK.gnn_epoch_steps == 600 and compare.FULL.gnn_epoch_steps == 1000
    with pytest.raises(dataclasses.FrozenInstanceError):
        compare.QUICK.episodes = 1
