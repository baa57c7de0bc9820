"""The billiards-env command line."""

import imageio.v3 as iio
import pytest

from billiards_env.cli import main


def test_demo_writes_a_report_and_a_gif(tmp_path, capsys):
    assert main(["demo", "--episodes", "2", "--out", str(tmp_path), "--presets", "avoid-discrete"]) == 0
    printed = capsys.readouterr().out
    report = (tmp_path / "report.md").read_text()
    for policy in ("random", "passive", "monte-carlo"):
        assert f"| avoid-discrete | {policy} |" in report
        assert policy in printed
    frames = iio.imread(tmp_path / "episode.gif", index=None)
    assert frames.shape[0] == 101 and frames.shape[-1] in (3, 4)
    assert f"report: {tmp_path / 'report.md'}" in printed


def test_bad_arguments_exit_nonzero(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["demo", "--episodes", "0"])
    assert exc.value.code == 2
    assert "must be >= 1" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["demo", "--presets", "snooker"])
    assert exc.value.code == 2


def test_help_lists_commands(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    assert "demo" in capsys.readouterr().out
