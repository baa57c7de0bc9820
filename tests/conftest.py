import os
import tempfile

# Headless pygame for the human render mode; set before pygame is imported.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
os.environ.setdefault("XDG_RUNTIME_DIR", tempfile.gettempdir())
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")


import pytest  # noqa: E402


@pytest.fixture(autouse=True)
def _sb3_logs_under_pytest(monkeypatch, tmp_path_factory):
    """Tests that use plain SB3 (as a user would) log into pytest's temporary folder: SB3's default
    logger otherwise makes an empty SB3-<date> folder in the system's temp directory per learn()."""
    monkeypatch.setenv("SB3_LOGDIR", str(tmp_path_factory.getbasetemp() / "sb3-logs"))
