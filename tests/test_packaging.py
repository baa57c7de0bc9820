"""The wheel built from packages/billiards_env installs and works in a fresh venv."""

import json
import subprocess
import sys
import venv
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHECK = """
import gymnasium as gym
import billiards_env
from billiards_env import billiards_v0
env = gym.make("Billiards-Avoid-v0")
obs, _ = env.reset(seed=0)
assert obs.shape == (3, 4), obs.shape
billiards_v0.parallel_env().reset(seed=0)
print("ok", billiards_env.__version__)
"""


def run(*cmd, **kw):
    return subprocess.run(cmd, capture_output=True, text=True, check=True, timeout=600, **kw)


def test_wheel_installs_into_a_fresh_venv(tmp_path):
    dist = tmp_path / "dist"
    run(sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), str(ROOT / "packages/billiards_env"))
    (wheel,) = dist.glob("billiards_env-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "billiards_env/py.typed" in names
    assert not any(n.startswith("tests/") for n in names)

    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)
    py = env_dir / "bin" / "python"
    run(str(py), "-m", "pip", "install", "-q", str(wheel))
    out = run(str(py), "-c", CHECK, cwd=tmp_path)  # cwd outside the checkout: no source-tree import
    assert out.stdout.startswith("ok 0.1.0")
    help_text = run(str(env_dir / "bin" / "billiards-env"), "--help").stdout
    assert "usage: billiards-env" in help_text and "demo" in help_text


def test_gnn_agent_wheel_ships_the_pretrained_models(tmp_path):
    run(sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path), str(ROOT / "packages/gnn_agent"))
    (wheel,) = tmp_path.glob("gnn_agent-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    for preset in ("avoid-continuous", "avoid-discrete"):
        assert f"gnn_agent/pretrained/{preset}.json" in names
        meta = json.loads(zipfile.ZipFile(wheel).read(f"gnn_agent/pretrained/{preset}.json"))
        assert f"gnn_agent/pretrained/{meta['files']['weights']}" in names  # the weights its JSON names
    assert not any(n.endswith(".optim.safetensors") for n in names)
