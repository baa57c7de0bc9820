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
    import re

    from billiards_env.stats import rate_interval

    assert "| collision rate | 95% interval | s.e. |" in report
    for rate, low, high in re.findall(r"\| ([\d.]+) \| \[([\d.]+), ([\d.]+)\] \|", report):
        assert float(low) <= float(rate) <= float(high) and float(high) > 0  # an upper bound even at a rate of 0
    assert len(re.findall(r"\[[\d.]+, [\d.]+\]", report)) == 3
    assert str(rate_interval([0.0, 0.0], 100)) == "0.0000 [0.0000, 0.0183]"  # 1 - 0.025 ** (1 / 200): the exact bound at 0 of 200 steps
    frames = iio.imread(tmp_path / "episode.gif", index=None)
    assert frames.shape[0] == 101 and frames.shape[-1] in (3, 4)
    # a video frame: the box inside a grey wall, text strips above and below (billiards_env.render.video_frames)
    assert frames.shape[2] == 192 + 2 * 3 and frames.shape[1] > frames.shape[2]
    assert frames[0, frames.shape[1] // 2, 0, :3].tolist() == [150, 150, 150]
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


def test_generate_info_record(tmp_path, capsys):
    out = tmp_path / "data"
    args = ["generate", "--preset", "avoid-discrete", "--train", "6", "--test", "3", "--length", "10",
            "--workers", "1", "--out", str(out), "-q"]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "ego policy monte-carlo" in printed  # the default for discrete presets
    assert "| train | 6 | Discrete(9), one-hot |" in printed and "| test | 3 |" in printed
    assert (out / "train.npz").is_file() and (out / "test.npz").is_file()

    assert main(["info", str(out / "train.npz")]) == 0
    info = capsys.readouterr().out
    assert "6 sequences x 10 steps" in info and "images" in info and "(6, 10, 32, 32, 3)" in info

    gif = tmp_path / "seq.gif"
    assert main(["record", "--data", str(out / "test.npz"), "--index", "2", "--out", str(gif)]) == 0
    assert iio.imread(gif, index=None).shape[0] == 11  # initial state + 10 steps
    # the contact steps of a sequence are marked ("contact" in red at the bottom right), the others not
    from billiards_env import datasets

    contacts = datasets.load(out / "test.npz").rewards[0, :, 0] < 0
    assert 0 < contacts.sum() < len(contacts)  # this sequence has both (seeded)
    first = tmp_path / "first.gif"
    assert main(["record", "--data", str(out / "test.npz"), "--index", "0", "--out", str(first)]) == 0
    frames = iio.imread(first, index=None)[..., :3].astype(int)
    corner = frames[:, -14:, -60:]
    red = ((corner[..., 0] > 180) & (corner[..., 1] < 140)).any(axis=(1, 2))
    assert red.tolist() == [False, *contacts.tolist()]
    live = tmp_path / "live.gif"
    assert main(["record", "--preset", "avoid-continuous", "--out", str(live)]) == 0
    assert iio.imread(live, index=None).shape[0] == 101


def test_record_mp4(tmp_path):
    pytest.importorskip("imageio_ffmpeg")
    mp4 = tmp_path / "live.mp4"
    assert main(["record", "--preset", "avoid-discrete", "--out", str(mp4), "--size", "64"]) == 0
    assert mp4.stat().st_size > 1000


def test_generate_without_images_and_continuous_default_policy(tmp_path, capsys):
    out = tmp_path / "cont"
    assert main(["generate", "--preset", "avoid-continuous", "--train", "4", "--test", "0", "--length", "5",
                 "--no-images", "--workers", "2", "--out", str(out), "-q"]) == 0
    assert "ego policy random" in capsys.readouterr().out
    assert not (out / "test.npz").exists()
    assert main(["info", str(out / "train.npz")]) == 0
    listed = [line.split()[0] for line in capsys.readouterr().out.splitlines() if line.startswith("  ")]
    assert listed == ["states", "actions", "rewards", "dones", "initial_states"]


def test_cli_errors_are_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    bad.write_text("not a zip")
    assert main(["info", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("billiards-env: error:") and err.count("\n") == 1
    assert main(["record", "--preset", "avoid-discrete", "--out", str(tmp_path / "x.avi")]) == 2
    assert ".gif or .mp4" in capsys.readouterr().err
