"""Datasets: layout, determinism across workers, files, STOVE layout, bad files."""

import json
import pickle
import zipfile

import numpy as np
import pytest

from billiards_env import World, datasets, get_config
from billiards_env.datasets import Dataset, DatasetError


@pytest.fixture(scope="module")
def discrete():
    return datasets.generate("avoid-discrete", "monte-carlo", 12, 20, seed=3)


@pytest.fixture(scope="module")
def continuous():
    return datasets.generate("avoid-continuous", "random", 6, 15, seed=3, image_size=16)


def test_shapes_and_dtypes(discrete, continuous):
    d = discrete
    assert d.states.shape == (12, 20, 3, 4) and d.states.dtype == np.float64
    assert d.images.shape == (12, 20, 32, 32, 3) and d.images.dtype == np.uint8
    assert d.actions.shape == (12, 20, 9) and d.actions.dtype == np.float32
    assert (d.actions.sum(-1) == 1).all() and set(np.unique(d.actions)) == {0.0, 1.0}  # one-hot
    assert d.rewards.shape == (12, 20, 1) and set(np.unique(d.rewards)) <= {-1.0, 0.0}
    assert d.dones.shape == (12, 20, 1) and d.dones.dtype == bool and not d.dones.any()
    assert d.initial_states.shape == (12, 3, 4)
    c = continuous
    assert c.actions.shape == (6, 15, 2) and np.abs(c.actions).max() <= 2.0
    assert c.images.shape == (6, 15, 16, 16, 3)
    assert c.table1_row()["action_space"] == "Box(-2.0, 2.0, (2,))"


def test_index_convention_replays_exactly(discrete, continuous):
    # actions[:, t] produced states[:, t] from states[:, t-1] (initial_states for t = 0)
    for ds in (discrete, continuous):
        world = World(ds.config)
        for i in range(ds.n_sequences):
            world.set_state(ds.initial_states[i])
            for t in range(ds.length):
                a = ds.actions[i, t]
                contacts = world.step(int(a.argmax()) if ds.config.action_mode == "discrete" else a.astype(np.float64))
                assert np.array_equal(world.get_state(), ds.states[i, t])
                assert ds.rewards[i, t, 0] == (-1.0 if contacts else 0.0)


def test_monte_carlo_policy_keeps_actions(discrete):
    idx = discrete.discrete_actions()
    switch_rate = (idx[:, 1:] != idx[:, :-1]).mean()
    assert 0.1 < switch_rate < 0.4  # p ~ U(0.2, 0.3)


def test_same_seed_same_data_whatever_the_number_of_workers(discrete):
    again = datasets.generate("avoid-discrete", "monte-carlo", 12, 20, seed=3, workers=2)
    for key, arr in discrete.arrays().items():
        assert np.array_equal(arr, again.arrays()[key]), key
    other = datasets.generate("avoid-discrete", "monte-carlo", 12, 20, seed=4)
    assert not np.array_equal(other.states, discrete.states)
    test_split = datasets.generate("avoid-discrete", "monte-carlo", 12, 20, seed=3, split="test")
    assert not np.array_equal(test_split.states, discrete.states)


def test_prefix_is_stable():
    # sequence i does not depend on how many sequences are generated
    small = datasets.generate("avoid-continuous", "random", 3, 10, seed=9, images=False)
    large = datasets.generate("avoid-continuous", "random", 7, 10, seed=9, images=False)
    assert np.array_equal(small.states, large.states[:3])
    assert small.images is None


def test_metadata(discrete):
    m = discrete.metadata
    assert m["policy"] == "monte-carlo" and m["seed"] == 3 and m["preset"] == "avoid-discrete"
    assert m["config"] == get_config("avoid-discrete").to_dict()
    assert "actions[:, t] produced states[:, t]" in m["index_convention"]
    assert m["versions"]["billiards-env"]
    json.dumps(m)


def test_save_load_round_trip(discrete, tmp_path):
    path = datasets.save(discrete, tmp_path / "train.npz")
    loaded = datasets.load(path)
    for key, arr in discrete.arrays().items():
        assert np.array_equal(arr, loaded.arrays()[key]), key
        assert arr.dtype == loaded.arrays()[key].dtype
    assert loaded.metadata == discrete.metadata
    assert datasets.load(path, images=False).images is None
    assert not list(tmp_path.glob(".*tmp"))  # atomic write left no temp file
    with np.load(path, allow_pickle=False) as npz:  # plain numpy can read it, no pickle
        assert set(npz.files) >= {"states", "images", "actions", "rewards", "dones", "metadata"}


def test_stove_layout_round_trip(discrete, tmp_path):
    stove = datasets.to_stove(discrete)
    assert stove["X"].shape == (12, 20, 32, 32, 3) and stove["X"].max() <= 1.0
    assert stove["y"] is discrete.states and stove["action"].shape == (12, 20, 9)
    # STOVE's convention: the action that produced frame t sits at index t-1
    np.testing.assert_array_equal(stove["action"][:, 4], discrete.actions[:, 5])
    np.testing.assert_array_equal(stove["action"][:, -1], discrete.actions[:, 0])
    assert stove["action_force"] == 0.6 and stove["granularity"] == 50 and stove["hw"] == 10.0
    path = datasets.export_stove(discrete, tmp_path / "avoidance_train.pkl")
    with pytest.warns(UserWarning, match="arbitrary code"):
        back = datasets.import_stove(path)
    for key in ("states", "images", "actions", "rewards", "dones"):
        assert np.array_equal(getattr(back, key), getattr(discrete, key)), key
    assert back.config.action_mode == "discrete" and back.config.substeps == 50


def test_rejects_truncated_file(discrete, tmp_path):
    path = datasets.save(discrete, tmp_path / "train.npz")
    data = path.read_bytes()
    cut = tmp_path / "cut.npz"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match="unreadable or truncated|corrupt"):
        datasets.load(cut)


def test_rejects_corrupt_file(discrete, tmp_path):
    path = datasets.save(discrete, tmp_path / "train.npz")
    data = bytearray(path.read_bytes())
    mid = len(data) // 3
    data[mid : mid + 2000] = bytes(2000)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(bytes(data))
    with pytest.raises(DatasetError):
        datasets.load(bad)


def test_rejects_foreign_files(tmp_path):
    other = tmp_path / "other.npz"
    np.savez(other, x=np.zeros(3))
    with pytest.raises(DatasetError, match="not a billiards-env dataset.*missing"):
        datasets.load(other)
    text = tmp_path / "notes.npz"
    text.write_text("hello")
    with pytest.raises(DatasetError, match="unreadable"):
        datasets.load(text)
    with pytest.raises(DatasetError, match="no such"):
        datasets.load(tmp_path / "missing.npz")
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, states=np.array([{"a": 1}], dtype=object), actions=np.zeros(1), rewards=np.zeros(1),
             dones=np.zeros(1), metadata=np.array("{}"))
    with pytest.raises(DatasetError):
        datasets.load(pickled)  # object arrays would need pickle: refused


def test_rejects_wrong_metadata_and_shapes(discrete, tmp_path):
    arrays = discrete.arrays()
    meta = dict(discrete.metadata)
    wrong_format = tmp_path / "wrong_format.npz"
    np.savez(wrong_format, metadata=np.array(json.dumps({**meta, "format": "something-else"})), **arrays)
    with pytest.raises(DatasetError, match="metadata format"):
        datasets.load(wrong_format)
    future = tmp_path / "future.npz"
    np.savez(future, metadata=np.array(json.dumps({**meta, "format_version": 99})), **arrays)
    with pytest.raises(DatasetError, match="format version 99"):
        datasets.load(future)
    bad_shape = tmp_path / "bad_shape.npz"
    np.savez(bad_shape, metadata=np.array(json.dumps(meta)), **{**arrays, "actions": arrays["actions"][:, :, :2]})
    with pytest.raises(DatasetError, match=r"actions must have shape \(12, 20, 9\)"):
        datasets.load(bad_shape)
    bad_dtype = tmp_path / "bad_dtype.npz"
    np.savez(bad_dtype, metadata=np.array(json.dumps(meta)), **{**arrays, "images": arrays["images"].astype(float)})
    with pytest.raises(DatasetError, match="images has dtype float64"):
        datasets.load(bad_dtype)


def test_save_rejects_inconsistent_dataset(discrete, tmp_path):
    broken = Dataset(states=discrete.states, actions=discrete.actions[:, :5], rewards=discrete.rewards,
                     dones=discrete.dones, metadata=discrete.metadata)
    with pytest.raises(DatasetError, match="actions must have shape"):
        datasets.save(broken, tmp_path / "x.npz")
    assert not (tmp_path / "x.npz").exists()


def test_import_stove_rejects_non_dict(tmp_path):
    path = tmp_path / "list.pkl"
    path.write_bytes(pickle.dumps([1, 2, 3]))
    with pytest.warns(UserWarning), pytest.raises(DatasetError, match="not STOVE's layout"):
        datasets.import_stove(path)


def test_generate_rejects_bad_arguments():
    with pytest.raises(ValueError, match="unknown policy"):
        datasets.generate("avoid-discrete", "greedy", 2)
    with pytest.raises(ValueError, match="n_sequences"):
        datasets.generate("avoid-discrete", "random", 0)
    with pytest.raises(ValueError, match="unknown preset"):
        datasets.generate("pool", "random", 2)


def test_zip_member_names_are_plain(discrete, tmp_path):
    path = datasets.save(discrete, tmp_path / "t.npz")
    assert sorted(zipfile.ZipFile(path).namelist()) == sorted(
        f"{k}.npy" for k in [*discrete.arrays(), "metadata"]
    )
