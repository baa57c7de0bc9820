"""`gnn-agent compare` end to end, on tiny budgets."""

import dataclasses
import json

import pytest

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
    assert "from pixels" not in report  # no pixel rows in this plan
    assert "| 95% interval |" in report and "Collision ratios against PPO" in report
    rows = json.loads((tmp_path / "rows.json").read_text())["rows"]
    assert all(len(r["rates"]) == TINY.episodes for r in rows)  # the intervals can be recomputed from rows.json
    assert (tmp_path / "comparison.png").is_file()
    assert (tmp_path / "avoid-discrete-gnn-mpc-500.gif").is_file()
    assert f"report: {tmp_path / 'report.md'}" in capsys.readouterr().out


def test_compare_pixels_puts_ppo_on_frames_against_the_pixel_model(tmp_path, monkeypatch):
    tiny = dataclasses.replace(compare.PIXELS, name="tiny-pixels", ppo_pixels=(128, 256), pixel_frames=(200,),
                               episodes=2, pixel_perception_steps=4, pixel_epochs=1, pixel_epoch_steps=2)
    monkeypatch.setattr(compare, "PIXELS", tiny)
    assert main(["compare", "--pixels", "--presets", "avoid-discrete", "--out", str(tmp_path)]) == 0
    rows = json.loads((tmp_path / "rows.json").read_text())["rows"]
    assert [(r["method"], r["samples"]) for r in rows] == [("pixel-mpc", 200), ("ppo-pixels", 128),
                                                           ("ppo-pixels", 256)]  # no state rows, no baselines
    meta = json.loads((tmp_path / "ppo-pixels" / "avoid-discrete" / "policy.json").read_text())
    assert meta["observation"] == "pixels" and meta["timesteps"] >= 256
    report = (tmp_path / "report.md").read_text()
    assert "| avoid-discrete | pixel-mpc | 200 |" in report and "| avoid-discrete | ppo-pixels | 256 |" in report
    assert "- avoid-discrete, from pixels: PPO from pixels" in report and "- avoid-discrete: " not in report
    assert (tmp_path / "avoid-discrete-pixel-mpc-200.gif").is_file()


def test_efficiency_from_pixels_names_the_pixel_rows():
    rows = [_row("pixel-mpc", 20_000, 50), _row("ppo-pixels", 1_000_000, 120), _row("ppo", 1_000_000, 1)]
    text = compare.efficiency(rows, "p", "pixel-mpc", "ppo-pixels")
    assert text.startswith("PPO from pixels did not reach pixel-MPC@20,000") and "ratio > 50.0x" in text
    assert compare.collision_claims(rows, "p", "ppo-pixels", ("pixel-mpc",))[0].startswith(
        "pixel-mpc@20,000 vs ppo-pixels@1,000,000: 2.4x fewer collisions")


def _row(method, samples, contact_steps, episodes=100):
    """A row whose contacts are spread evenly over its episodes (one per episode, then the rest)."""
    per = [contact_steps // episodes + (e < contact_steps % episodes) for e in range(episodes)]
    rates = [k / 100 for k in per]
    return compare.Row("p", method, samples, sum(rates) / episodes, 0.0, 0, rates, episodes)


def test_efficiency_ratio():
    gnn, ppo_small = _row("gnn-mpc", 100_000, 100), _row("ppo", 20_000, 2000)
    rows = [gnn, ppo_small, _row("ppo", 300_000, 90), _row("ppo", 1_000_000, 50)]
    assert compare.efficiency(rows, "p") == ("PPO needed 300,000 samples to match GNN-MPC@100,000 (0.0090 [0.0072, "
                                             "0.0111] vs 0.0100 [0.0081, 0.0121]): 3.0x")
    # the budget before the match is not resolvably worse: the claim says so
    rows.insert(2, _row("ppo", 100_000, 130))
    assert compare.efficiency(rows, "p").endswith("3.0x; not resolved: PPO@100,000 (0.0130 [0.0109, 0.0154]) overlaps "
                                                  "GNN-MPC@100,000 at 95%, so fewer PPO samples may match it")
    rows = [gnn, ppo_small]
    assert compare.efficiency(rows, "p").endswith("within 20,000 samples; GNN-MPC@100,000 (0.0100 [0.0081, 0.0121]) "
                                                  "already beats PPO@20,000 (0.2000 [0.1922, 0.2080]): ratio > 0.2x")
    rows += [_row("gnn-mpc", 10_000, 500), _row("gnn-mpc", 1_000, 3000)]
    assert compare.efficiency(rows, "p").endswith("GNN-MPC@10,000 (0.0500 [0.0458, 0.0545]) already beats "
                                                  "PPO@20,000 (0.2000 [0.1922, 0.2080]): ratio > 2.0x")
    # ten episodes: GNN-MPC at 0 and PPO at 1 contact in 1000 steps are not told apart
    rows = [_row("gnn-mpc", 30_000, 0, 10), _row("ppo", 30_000, 1, 10)]
    assert compare.efficiency(rows, "p").endswith("not resolved: no GNN-MPC row's 95% interval lies below "
                                                  "PPO@30,000's (0.0010 [0.0000, 0.0056])")


def test_collision_claims_are_resolved_or_say_not():
    rows = [_row("ppo", 1_000_000, 100), _row("gnn-mpc", 10_000, 4), _row("gnn-mpc", 30_000, 80),
            _row("gt-mpc", 0, 0)]
    claims = compare.collision_claims(rows, "p")
    assert claims[0].startswith("gnn-mpc@10,000 vs ppo@1,000,000: 25.0x fewer collisions (at least")
    assert claims[1].startswith("gnn-mpc@30,000 vs ppo@1,000,000: not resolved: the 95% intervals overlap")
    assert claims[2].startswith("gt-mpc vs ppo@1,000,000: ratio not resolved (a rate is 0")


def test_report_of_rows_stored_without_their_episodes_says_so(tmp_path):
    rows = [compare.Row("p", "ppo", 1_000, 0.0101, 0.0012, 0), compare.Row("p", "gnn-mpc", 1_000, 0.0004, 0.0002, 0)]
    report = compare.write_compare_report(rows, tmp_path, compare.FULL, 1.0).read_text()
    assert "| p | ppo | 1,000 | 0.0101 | [0.0077, 0.0125] * | 0.0012 | 100 |" in report  # FULL: 100 episodes
    assert "| p | gnn-mpc | 1,000 | 0.0004 | [0.0000, 0.0010] * |" in report  # widened to 4/10000's exact interval
    assert "the interval is the mean +- 1.96 s.e., widened" in report
    assert (tmp_path / "comparison.png").is_file()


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


def test_compare_continues_a_directory_written_before_a_plan_field_was_added(tmp_path, monkeypatch):
    monkeypatch.setattr(compare, "QUICK", TINY)
    older = {k: v for k, v in dataclasses.asdict(TINY).items() if k not in ("ppo_pixels", "pixel_frames", "baselines")}
    row = dataclasses.asdict(compare.Row("avoid-discrete", "random", 0, 0.1, 0.01, 1.0, [0.1, 0.1], 2))
    (tmp_path / "rows.json").write_text(json.dumps({"mode": {"plan": "tiny", "seed": 0, "settings": older},
                                                    "elapsed_s": 1.0, "rows": [row]}))
    rows, _ = compare._load_rows(tmp_path / "rows.json", json.loads(json.dumps(
        {"plan": "tiny", "seed": 0, "settings": dataclasses.asdict(TINY)})))
    assert [r.method for r in rows] == ["random"]  # the missing fields had their defaults: the same plan
    other = {**older, "ppo_pixels": [5]}  # but a stored value that differs is another plan
    (tmp_path / "rows.json").write_text(json.dumps({"mode": {"plan": "tiny", "seed": 0, "settings": other},
                                                    "rows": []}))
    with pytest.raises(ValueError, match="another plan or seed"):
        compare._load_rows(tmp_path / "rows.json", json.loads(json.dumps(
            {"plan": "tiny", "seed": 0, "settings": dataclasses.asdict(TINY)})))


def test_plans_are_frozen_and_named():
    import pytest

    assert (compare.QUICK.name, compare.FULL.name) == ("quick", "full")
    assert compare.QUICK.gnn_epoch_steps == 600 and compare.FULL.gnn_epoch_steps == 1000
    with pytest.raises(dataclasses.FrozenInstanceError):
        compare.QUICK.episodes = 1


def test_plot_helpers_label_samples_and_put_the_floor_below_every_rate():
    from billiards_env.stats import RateInterval
    from gnn_agent.plotting import rate_floor, samples_label

    assert [samples_label(v) for v in (500, 2000, 10_000, 30_000, 1_000_000, 12_345)] == [
        "500", "2,000", "1e4", "3e4", "1e6", "12,345"]
    rates = [RateInterval(0.0001, 2.5e-6, 0.00056, 100), RateInterval(0.0, 0.0, 0.0037, 10),
             RateInterval(0.2, 0.18, 0.23, 100)]
    assert rate_floor(rates) == pytest.approx(1e-5)  # below 0.0001 / 2, not stretched to the 2.5e-6 lower end
