"""Checkpoints: safetensors weights plus JSON metadata, refused loudly when damaged."""

import json

import numpy as np
import pytest
import torch

from slfm_cli import checkpoint, config, rng
from slfm_cli.checkpoint import CheckpointError
from slfm_cli.data import Normalizer
from slfm_cli.policy import build_policy
from tasks.crossing import CrossingTask

TASK = CrossingTask()


def tiny_cfg(method="slfm"):
    return config.build("crossing", method, 3, TASK.defaults(), overrides={
        "model": {"width": 16, "depth": 1}, "data": {"n_samples": 64}})


def make_checkpoint(path, method="slfm", optimizer=True):
    cfg = tiny_cfg(method)
    data = TASK.dataset(cfg, None)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(1)
        policy = build_policy(cfg, 1, 2)
    obs_norm = Normalizer(np.array([0.5]), np.array([2.0]))
    act_norm = Normalizer.fit(data.actions)
    opt = torch.optim.AdamW(policy.parameters()) if optimizer else None
    checkpoint.save(path, policy, cfg, obs_norm, act_norm, epoch=7, optimizer=opt)
    return cfg, policy, obs_norm, act_norm


def draws(n=32):
    ids = np.arange(n)
    obs = torch.from_numpy(rng.normal(0, ids, 0, "o", 1)).float()
    u = torch.from_numpy(rng.uniform(0, ids, 0, "u", 1)[:, 0]).float()
    eps = torch.from_numpy(rng.normal(0, ids, 0, "e", 2)).float()
    return obs, u, eps


def one_line_error(excinfo):
    msg = str(excinfo.value)
    assert msg and "\n" not in msg, msg
    return msg


@pytest.mark.parametrize("method", config.METHODS)
def test_round_trip_gives_identical_samples(tmp_path, method):
    cfg, policy, obs_norm, act_norm = make_checkpoint(tmp_path, method)
    files = {p.name for p in tmp_path.iterdir()}
    assert files == {checkpoint.MODEL_FILE, checkpoint.TRAIN_STATE_FILE}
    for where in (tmp_path, tmp_path / checkpoint.MODEL_FILE):
        ck = checkpoint.load(where, expect_task="crossing")
        assert ck.cfg == cfg and ck.epoch == 7 and not ck.policy.training
        assert type(ck.policy) is type(policy)
        obs, u, eps = draws()
        forced = torch.arange(32) % policy.n_handles
        for handle in (None, forced):
            a = policy.eval().sample(obs, u, eps, handle=handle, return_path=True)
            b = ck.policy.sample(obs, u, eps, handle=handle, return_path=True)
            assert torch.equal(a.path, b.path) and torch.equal(a.handle, b.handle)
        np.testing.assert_array_equal(ck.obs_norm.mean, obs_norm.mean)
        np.testing.assert_array_equal(ck.act_norm.std, act_norm.std)
        np.testing.assert_array_equal(ck.act_norm.mean, act_norm.mean)
    state = checkpoint.load_train_state(tmp_path)
    assert state["epoch"] == 7 and "optimizer" in state


def test_metadata_carries_provenance(tmp_path):
    cfg, _, obs_norm, act_norm = make_checkpoint(tmp_path)
    from safetensors import safe_open

    with safe_open(str(tmp_path / checkpoint.MODEL_FILE), framework="pt") as fh:
        meta = json.loads(fh.metadata()["slfm"])
    assert meta["config"] == json.loads(cfg.to_json())
    assert config.from_dict(meta["config"]) == cfg
    assert meta["task"] == "crossing" and meta["method"] == "slfm" and meta["epoch"] == 7
    assert isinstance(meta["commit"], str) and meta["commit"]
    assert {"torch", "numpy", "slfm"} <= set(meta["versions"])
    assert meta["versions"]["torch"] != "absent" and meta["versions"]["numpy"] == np.__version__
    assert meta["obs_norm"] == {"mean": [0.5], "std": [2.0]}
    np.testing.assert_allclose(meta["act_norm"]["mean"], act_norm.mean)
    assert meta["obs_dim"] == 1 and meta["act_dim"] == 2
    assert checkpoint.load(tmp_path).meta == meta


def test_missing_checkpoint(tmp_path):
    with pytest.raises(CheckpointError, match="not found") as e:
        checkpoint.load(tmp_path / "nothing")
    one_line_error(e)
    with pytest.raises(CheckpointError, match="not found"):
        checkpoint.load(tmp_path)  # an empty folder
    assert checkpoint.load_train_state(tmp_path) is None


def test_truncated_checkpoint(tmp_path):
    make_checkpoint(tmp_path)
    file = tmp_path / checkpoint.MODEL_FILE
    blob = file.read_bytes()
    for cut in (len(blob) // 2, 20, 0):
        file.write_bytes(blob[:cut])
        with pytest.raises(CheckpointError) as e:
            checkpoint.load(tmp_path)
        assert "truncated or corrupt" in one_line_error(e)


def test_garbage_checkpoint(tmp_path):
    file = tmp_path / "junk.safetensors"
    words = rng._words(0, np.arange(64), 0, "garbage", 8)
    file.write_bytes(words.tobytes())
    with pytest.raises(CheckpointError) as e:
        checkpoint.load(file)
    one_line_error(e)
    file.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all}")
    with pytest.raises(CheckpointError):
        checkpoint.load(file)


def test_safetensors_without_slfm_metadata(tmp_path):
    from safetensors.torch import save_file

    file = tmp_path / "other.safetensors"
    save_file({"w": torch.zeros(2)}, str(file))
    with pytest.raises(CheckpointError, match="not an slfm checkpoint") as e:
        checkpoint.load(file)
    one_line_error(e)


def test_expect_task_mismatch(tmp_path):
    make_checkpoint(tmp_path)
    with pytest.raises(CheckpointError) as e:
        checkpoint.load(tmp_path, expect_task="avoiding")
    msg = one_line_error(e)
    assert "'crossing'" in msg and "'avoiding'" in msg


def test_corrupt_train_state(tmp_path):
    make_checkpoint(tmp_path)
    (tmp_path / checkpoint.TRAIN_STATE_FILE).write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match="corrupt"):
        checkpoint.load_train_state(tmp_path)


def test_failed_save_keeps_previous_checkpoint(tmp_path, monkeypatch):
    make_checkpoint(tmp_path)
    before = (tmp_path / checkpoint.MODEL_FILE).read_bytes()

    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr("safetensors.torch.save_file", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        make_checkpoint(tmp_path)
    assert (tmp_path / checkpoint.MODEL_FILE).read_bytes() == before
    assert not list(tmp_path.glob("*.tmp"))


def test_failed_train_state_save_leaves_no_tmp(tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(torch, "save", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        make_checkpoint(tmp_path)
    leftovers = [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    assert leftovers == []
