"""Checkpoints: format, atomic saving, validation, the shipped models (gnn_agent.training.checkpoint)."""

import json

import numpy as np
import pytest
from gnn_helpers import random_states, small_net

from billiards_env import get_config
from gnn_agent import load_model
from gnn_agent.models import GNNWorldModel, one_hot
from gnn_agent.training import CheckpointError
from gnn_agent.training import checkpoint as ckpt
from gnn_agent.training.checkpoint import FORMAT_VERSION, load_network, save_checkpoint


def meta_of(path):
    return json.loads(path.read_text())


def rewrite(path, edit):
    meta = meta_of(path)
    edit(meta)
    path.write_text(json.dumps(meta))


def test_checkpoint_round_trip_is_bit_identical(tmp_path):
    net = small_net()
    save_checkpoint(tmp_path, "m", net)
    loaded, meta = load_network(tmp_path / "m.json")
    assert meta["model"] == net.config.to_dict()
    a = GNNWorldModel(net).rollout(random_states(3, 3), np.ones((3, 6, 2), np.float32))
    b = load_model(tmp_path / "m.json").rollout(random_states(3, 3), np.ones((3, 6, 2), np.float32))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert not (tmp_path / meta["files"]["weights"]).read_bytes().startswith(b"\x80")  # not a pickle
    assert meta["format_version"] == FORMAT_VERSION == 2


def test_corrupted_checkpoints_give_clear_errors(tmp_path):
    save_checkpoint(tmp_path, "m", small_net())
    weights = tmp_path / json.loads((tmp_path / "m.json").read_text())["files"]["weights"]
    data = bytearray(weights.read_bytes())
    data[len(data) // 2] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="does not match its checkpoint config"):
        load_network(tmp_path / "m.json")
    weights.write_bytes(bytes(data[:100]))
    with pytest.raises(CheckpointError, match="does not match"):
        load_network(tmp_path / "m.json")
    (tmp_path / "m.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_network(tmp_path / "m.json")
    (tmp_path / "m.json").write_text(json.dumps({"format": "something"}))
    with pytest.raises(CheckpointError, match="not a gnn-agent checkpoint"):
        load_network(tmp_path / "m.json")
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_network(tmp_path / "absent.json")


@pytest.mark.parametrize("preset", ["avoid-continuous", "avoid-discrete"])
def test_pretrained_models_load_and_predict(preset):
    import gnn_agent

    model = gnn_agent.load_pretrained(preset)
    assert model.config == get_config(preset)
    dim = 9 if preset == "avoid-discrete" else 2
    actions = one_hot(np.zeros((2, 5), int)) if dim == 9 else np.zeros((2, 5, 2), np.float32)
    pred, p = model.rollout(random_states(3, 2), actions)
    assert pred.shape == (2, 5, 3, 4) and np.isfinite(pred).all()
    files = list(gnn_agent.pretrained_path(preset).parent.glob(f"{preset}*"))
    assert len(files) == 2  # the JSON and the weights it names
    assert sum(f.stat().st_size for f in files) < 1_000_000
    with pytest.raises(ValueError, match="no pretrained model"):
        gnn_agent.load_pretrained("gravity")


def test_an_interrupted_save_leaves_the_previous_checkpoint(tmp_path, monkeypatch):
    """A checkpoint is one atomic unit: whatever point a save is stopped at, the name loads the old
    or the new checkpoint, complete (here: stopped after the new weights, before the JSON)."""
    old, new = small_net(seed=0), small_net(seed=1)
    save_checkpoint(tmp_path, "last", old)

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(ckpt, "write_json", killed)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(tmp_path, "last", new)
    monkeypatch.undo()
    loaded, _ = load_network(tmp_path / "last.json")
    for name, tensor in old.state_dict().items():
        assert np.array_equal(loaded.state_dict()[name].numpy(), tensor.numpy()), name
    assert len(list(tmp_path.glob("last-*.safetensors"))) == 2  # the new weights were written, not yet named
    (tmp_path / ".last-0123456789abcdef.safetensors.999999999.tmp.safetensors").write_bytes(b"x")  # a kill -9's
    save_checkpoint(tmp_path, "last", new)  # a finished save names the new weights and removes the old
    (weights,) = tmp_path.glob("last-*.safetensors")
    assert weights.name == meta_of(tmp_path / "last.json")["files"]["weights"]
    assert not list(tmp_path.glob(".*"))  # no temporary files left


def test_a_run_directory_falls_back_to_its_last_good_checkpoint(tmp_path):
    save_checkpoint(tmp_path, "best", small_net(seed=0))
    save_checkpoint(tmp_path, "last", small_net(seed=1))
    rewrite(tmp_path / "best.json", lambda m: m["files"].update(weights_sha256="0" * 64))
    with pytest.warns(UserWarning, match="does not match its checkpoint config .*; using .*last.json"):
        model = load_model(tmp_path)
    assert np.array_equal(model.net.w_recv.weight.detach().numpy(), small_net(seed=1).w_recv.weight.detach().numpy())


@pytest.mark.parametrize(("edit", "match"), [
    (lambda m: m.update(files=None), "'files' must be an object"),
    (lambda m: m["files"].update(weights=5), "files.weights must be a .safetensors file name"),
    (lambda m: m["files"].update(weights="../other/m.safetensors"), "files.weights must be a .safetensors file name"),
    (lambda m: m["files"].update(weights="/etc/passwd"), "files.weights must be a .safetensors file name"),
    (lambda m: m["files"].update(weights_sha256="abc"), "weights_sha256 must be 64 hex digits"),
    (lambda m: m["model"].update(hidden=-1), r"invalid model config \(hidden must be an int"),
    (lambda m: m["model"].update(hidden=10**9), r"invalid model config \(hidden must be an int"),
    (lambda m: m["model"].update(vel_scale="fast"), "vel_scale must be a positive number"),
    (lambda m: m["model"].update(delta_std=[[1.0] * 4]), "delta_std must be 2 rows of 4"),
    (lambda m: m["model"].update(action_dim=9), "action_dim 9 does not fit"),
    (lambda m: m["model"].pop("env"), "missing GNN config field"),
    (lambda m: m["model"].update(env={"n_balls": -3}), "invalid model config"),
    (lambda m: m.update(model=None), "the model config must be an object"),
    (lambda m: m.update(state=[]), "'state' must be an object"),
    (lambda m: m.update(optimizer={"param_groups": []}), "'optimizer' and files.optim go together"),
])
def test_every_field_of_a_checkpoint_is_checked(tmp_path, edit, match):
    save_checkpoint(tmp_path, "m", small_net())
    rewrite(tmp_path / "m.json", edit)
    with pytest.raises(CheckpointError, match=match):
        load_network(tmp_path / "m.json")


def test_checkpoints_of_the_old_format_are_refused_with_the_reason(tmp_path):
    save_checkpoint(tmp_path, "m", small_net())
    rewrite(tmp_path / "m.json", lambda m: m.update(format_version=1))
    with pytest.raises(CheckpointError, match="format 1; this gnn-agent reads format 2 only .* retrain"):
        load_network(tmp_path / "m.json")


@pytest.mark.parametrize("name", ["../x", "", ".hidden", "a/b", "x..y"])
def test_checkpoint_names_stay_inside_their_directory(tmp_path, name):
    with pytest.raises(ValueError, match="checkpoint name must be"):
        save_checkpoint(tmp_path / "d", name, small_net())
    assert not (tmp_path / "d").exists() or not any((tmp_path / "d").iterdir())
    assert sorted(p.name for p in tmp_path.iterdir()) in ([], ["d"])
