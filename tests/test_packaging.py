"""The distributions built from the checkout: complete metadata, `twine check`, and a fresh venv
in which the READMEs' quick starts run as written (about 50 s, most of it pip installing torch
and the dependencies: in the default suite, so CI runs it)."""

import email
import json
import re
import shutil
import subprocess
import sys
import time
import venv
import zipfile
from importlib.metadata import version
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"billiards-env": ROOT / "packages/billiards_env", "gnn-agent": ROOT / "packages/gnn_agent"}
EXTRAS = {"billiards-env": {"video", "minari"}, "gnn-agent": {"ppo", "tensorboard"}}


def run(*cmd, **kw):
    out = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=900, **kw)
    assert out.returncode == 0, f"{' '.join(map(str, cmd))} failed:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}"
    return out


@pytest.fixture(scope="module")
def dist(tmp_path_factory) -> Path:
    """sdists and wheels of both packages, built from the checkout as a release would be."""
    out = tmp_path_factory.mktemp("dist")
    for path in PACKAGES.values():
        run(sys.executable, "-m", "build", "--outdir", out, path)
    return out


def wheel(dist: Path, name: str) -> Path:
    (path,) = dist.glob(f"{name.replace('-', '_')}-*.whl")
    return path


def metadata(whl: Path) -> email.message.Message:
    with zipfile.ZipFile(whl) as z:
        (name,) = [n for n in z.namelist() if n.endswith(".dist-info/METADATA")]
        return email.message_from_bytes(z.read(name))


@pytest.mark.parametrize("name", PACKAGES)
def test_wheel_carries_license_typing_and_complete_metadata(dist, name):
    whl = wheel(dist, name)
    module = name.replace("-", "_")
    with zipfile.ZipFile(whl) as z:
        names = z.namelist()
        licenses = [n for n in names if re.fullmatch(r"[^/]+\.dist-info/licenses/LICENSE", n)]
        assert licenses, names
        assert z.read(licenses[0]).decode() == (ROOT / "LICENSE").read_text()
    assert f"{module}/py.typed" in names
    assert not any(n.startswith("tests/") for n in names)

    meta = metadata(whl)
    assert meta["Metadata-Version"] == "2.4"
    assert meta["License-Expression"] == "MIT" and meta["License-File"] == "LICENSE"
    assert meta["Author"] and meta["Requires-Python"] == ">=3.11"
    urls = dict(u.split(", ", 1) for u in meta.get_all("Project-URL"))
    assert {"Homepage", "Repository", "Issues"} <= urls.keys() and all(u.startswith("https://") for u in urls.values())
    classifiers = meta.get_all("Classifier")
    assert any(c.startswith("Development Status ::") for c in classifiers)
    assert "Programming Language :: Python :: 3.11" in classifiers and "Typing :: Typed" in classifiers
    assert EXTRAS[name] <= set(meta.get_all("Provides-Extra"))

    # the index page: a stand-alone description with install, a quick start and a picture it can show
    desc = meta.get_payload()
    assert meta["Description-Content-Type"] == "text/markdown"
    assert desc.strip() == (PACKAGES[name] / "README.md").read_text().strip()
    assert len(desc) > 2000 and "## Install" in desc and f"pip install {name}" in desc and "```python" in desc
    pictures = re.findall(r"!\[[^\]]+\]\(([^)]+)\)", desc)
    assert pictures, "no picture"
    for url in pictures:  # absolute, and the file it names is committed under docs/
        m = re.fullmatch(r"https://raw\.githubusercontent\.com/[^/]+/[^/]+/main/(docs/[\w.-]+\.png)", url)
        assert m and (ROOT / m[1]).is_file(), url
        assert urls["Repository"].removeprefix("https://github.com/") in url  # the same repository
    assert not re.findall(r"\]\((?!https?://|#)", desc), "relative links do not resolve on the index"


def test_gnn_agent_wheel_ships_the_pretrained_models(dist):
    archive = zipfile.ZipFile(wheel(dist, "gnn-agent"))
    names = archive.namelist()
    for preset in ("avoid-continuous", "avoid-discrete"):
        assert f"gnn_agent/pretrained/{preset}.json" in names
        meta = json.loads(archive.read(f"gnn_agent/pretrained/{preset}.json"))
        assert f"gnn_agent/pretrained/{meta['files']['weights']}" in names  # the weights its JSON names
    for preset in ("avoid-continuous", "avoid-discrete"):  # the pixel models, each a directory of its own
        index = f"gnn_agent/pretrained/pixel/{preset}/pixel.json"
        assert index in names
        for part in ("perception", "dynamics"):
            meta = json.loads(archive.read(f"gnn_agent/pretrained/pixel/{preset}/{part}.json"))
            assert f"gnn_agent/pretrained/pixel/{preset}/{meta['files']['weights']}" in names
    assert not any(n.endswith(".optim.safetensors") for n in names)
    assert sum(i.file_size for i in archive.infolist()) < 4 * 2**20  # the wheel's budget: 4 MiB unpacked
    requires = metadata(wheel(dist, "gnn-agent")).get_all("Requires-Dist")
    assert not any(r.startswith("stable-baselines3") and "extra ==" not in r for r in requires)  # optional


def test_twine_check_passes(dist):
    files = sorted(dist.iterdir())
    assert len(files) == 4  # two sdists, two wheels
    out = run(sys.executable, "-m", "twine", "check", "--strict", *files)
    assert out.stdout.count("PASSED") == 4, out.stdout


# ----------------------------------------------------------------------------- fresh venv
def python_blocks(markdown: str, heading: str = "") -> list[str]:
    """The ```python blocks of the sections whose heading contains ``heading`` (all with "")."""
    blocks, section, fence = [], "", None
    for line in markdown.splitlines(keepends=True):
        if fence is not None:
            if line.startswith("```"):
                if fence[0] == "python" and heading.lower() in section.lower():
                    blocks.append("".join(fence[1]))
                fence = None
            else:
                fence[1].append(line)
        elif line.startswith("```"):
            fence = (line[3:].strip(), [])
        elif line.startswith("#"):
            section = line
    return blocks


def readme_examples() -> list[tuple[str, str]]:
    """(where, code): the root README's quick starts and every Python block of the package READMEs."""
    root = python_blocks((ROOT / "README.md").read_text(), "quick start")
    assert len(root) >= 2, "the root README has lost its 'Quick start' sections (Gymnasium, PettingZoo)"
    examples = [(f"README.md quick start {i}", b) for i, b in enumerate(root)]
    for path in PACKAGES.values():
        readme = path / "README.md"
        examples += [(f"{readme.relative_to(ROOT)} block {i}", b) for i, b in enumerate(python_blocks(readme.read_text()))]
    return examples


DRIVER = r'''
import json, re, sys, time
examples = json.load(open(sys.argv[1]))
for where, code in examples:
    t = time.perf_counter()
    ns = {"__name__": "__main__"}
    exec(compile(code, where, "exec"), ns)
    # a `pettingzoo.make(...)` the README shows in a comment runs in the namespace of its block
    for call in re.findall(r"#.*?(pettingzoo\.make\(.*\))\s*$", code, flags=re.M):
        exec("import pettingzoo\nenv = " + call + "\nenv.reset(seed=0)", ns)
        print("ran", call)
    print(f"ok {where} {time.perf_counter() - t:.1f} s")
'''

NAMESPACE_CHECK = '''
import pettingzoo
from pettingzoo.env_registry.exceptions import NamespaceNotFound
try:
    pettingzoo.make("parallel", "billiards/billiards_v0")
except NamespaceNotFound:
    print("NamespaceNotFound")
'''


def test_fresh_venv_runs_the_readme_quick_starts(dist, tmp_path, request):
    env_dir = tmp_path / "venv"
    request.addfinalizer(lambda: shutil.rmtree(env_dir, ignore_errors=True))  # about 1 GB with torch
    venv.create(env_dir, with_pip=True)
    py = env_dir / "bin" / "python"
    # torch first, as the install sections say: the build this checkout's own venv uses (the local CPU
    # wheel here; its local version label "+cpu" keeps pip from resolving the CUDA build instead)
    start = time.perf_counter()
    run(py, "-m", "pip", "install", "-q", f"torch=={version('torch')}")
    run(py, "-m", "pip", "install", "-q", wheel(dist, "billiards-env"), wheel(dist, "gnn-agent"))
    install_s = time.perf_counter() - start
    (tmp_path / "examples.json").write_text(json.dumps(readme_examples()))
    (tmp_path / "driver.py").write_text(DRIVER)
    work = tmp_path / "work"  # outside the checkout: nothing is imported from the source tree
    work.mkdir()
    env = {"PATH": f"{env_dir / 'bin'}:/usr/bin:/bin", "SDL_VIDEODRIVER": "dummy", "SDL_AUDIODRIVER": "dummy",
           "OMP_NUM_THREADS": "1", "HOME": str(tmp_path), "MPLBACKEND": "Agg"}
    start = time.perf_counter()
    out = run(py, tmp_path / "driver.py", tmp_path / "examples.json", cwd=work, env=env)
    print(out.stdout, f"install {install_s:.0f} s, examples {time.perf_counter() - start:.0f} s")
    assert out.stdout.count("ok ") == len(readme_examples()) and "ran pettingzoo.make(" in out.stdout
    where = run(py, "-c", "import billiards_env as b, gnn_agent as g; print(b.__version__, g.__version__, b.__file__, "
                "g.__file__)", cwd=work, env=env).stdout
    assert where.startswith(f"{version('billiards-env')} {version('gnn-agent')} ") and str(ROOT) not in where and str(env_dir) in where
    # what the READMEs say next to pettingzoo.make: without importing billiards_env it is not registered
    assert run(py, "-c", NAMESPACE_CHECK, cwd=work, env=env).stdout.strip() == "NamespaceNotFound"
    for cli, sub in (("billiards-env", "generate"), ("gnn-agent", "evaluate")):
        assert sub in run(env_dir / "bin" / cli, "--help", env=env).stdout
    assert "pip install \"gnn-agent[ppo]\"" in run(  # no stable-baselines3 in this venv: the hint, no traceback
        py, "-c", "from gnn_agent.cli import main; import sys; sys.exit(main(['ppo', 'train', '--out', 'x']) != 2)",
        cwd=work, env=env).stderr
