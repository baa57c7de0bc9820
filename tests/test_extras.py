"""Commands that need an optional extra say so up front, in one line, without a traceback."""

import sys

import pytest

from gnn_agent.cli import main
from gnn_agent.compare import run_compare
from gnn_agent.extras import MissingExtraError, require

HINT = 'pip install "gnn-agent[ppo]"'


@pytest.fixture
def no_sb3(monkeypatch):
    for name in [m for m in sys.modules if m == "stable_baselines3" or m.startswith("stable_baselines3.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)  # `import stable_baselines3` raises ImportError


def test_require_passes_when_the_extra_is_installed():
    require("ppo")  # the dev group installs stable-baselines3


@pytest.mark.parametrize("argv", [
    ["ppo", "train", "--out", "{tmp}/ppo"],
    ["ppo", "eval", "--model", "{tmp}/policy.json", "--out", "{tmp}/eval"],
    ["evaluate", "--policy", "random,ppo", "--ppo-model", "{tmp}/policy.json", "--out", "{tmp}/eval"],
    ["compare", "--quick", "--out", "{tmp}/compare"],
])
def test_ppo_commands_print_an_install_hint_first(argv, no_sb3, tmp_path, capsys):
    assert main([a.format(tmp=tmp_path) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and HINT in err and "Traceback" not in err, err
    assert err.startswith("gnn-agent: error: ")
    assert not any(tmp_path.rglob("*"))  # nothing written: no data, no models, no report


def test_commands_without_ppo_do_not_need_it(no_sb3, tmp_path):
    assert main(["evaluate", "--policy", "random", "--episodes", "1", "--no-gifs", "-q",
                 "--out", str(tmp_path)]) == 0


def test_run_compare_checks_before_it_starts(no_sb3, tmp_path):
    with pytest.raises(MissingExtraError, match=r"gnn-agent\[ppo\]"):
        run_compare(tmp_path / "cmp")
    assert isinstance(MissingExtraError("x"), ImportError)
