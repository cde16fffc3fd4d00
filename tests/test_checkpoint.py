"""Checkpoints: safetensors weights plus JSON metadata, refused loudly when damaged."""

import functools
import json

import numpy as np
import pytest
import torch

from slfm_cli.core import checkpoint, config, rng
from slfm_cli.core.checkpoint import CheckpointError
from slfm_cli.core.data import Normalizer
from slfm_cli.core.methods import BUILTIN_METHODS, build_policy
from tasks.crossing import CrossingTask

TASK = CrossingTask()


def tiny_cfg(method="slfm"):
    return config.build("crossing", method, 3, TASK.defaults(), overrides={
        "model": {"width": 16, "depth": 1}, "data": {"n_samples": 64}})


def make_checkpoint(path, method="slfm", optimizer=True):
    cfg = tiny_cfg(method)
    data = TASK.dataset(cfg, None)
    policy = build_policy(cfg, 1, 2)
    obs_norm = Normalizer(np.array([0.5]), np.array([2.0]))
    act_norm = Normalizer.fit(data.actions)
    opt = torch.optim.AdamW(policy.parameters()) if optimizer else None
    checkpoint.save(path, policy, cfg, obs_norm, act_norm, epoch=7, optimizer=opt)
    return cfg, policy, obs_norm, act_norm


def draws(n=32, noise_dim=2):
    ids = np.arange(n)
    obs = torch.from_numpy(rng.normal(0, ids, 0, "o", 1)).float()
    u = torch.from_numpy(rng.uniform(0, ids, 0, "u", 1)[:, 0]).float()
    eps = torch.from_numpy(rng.normal(0, ids, 0, "e", noise_dim)).float()
    return obs, u, eps


def one_line_error(excinfo):
    msg = str(excinfo.value)
    assert msg and "\n" not in msg, msg
    return msg


@pytest.mark.parametrize("method", BUILTIN_METHODS)
def test_round_trip_gives_identical_samples(tmp_path, method):
    cfg, policy, obs_norm, act_norm = make_checkpoint(tmp_path, method)
    files = {p.name for p in tmp_path.iterdir()}
    assert files == {checkpoint.MODEL_FILE, checkpoint.TRAIN_STATE_FILE}
    for where in (tmp_path, tmp_path / checkpoint.MODEL_FILE):
        ck = checkpoint.load(where, expect_task="crossing")
        assert ck.cfg == cfg and ck.epoch == 7 and not ck.policy.training
        assert type(ck.policy) is type(policy)
        obs, u, eps = draws(noise_dim=policy.noise_dim)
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


class _CallsSystem:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os

        return os.system, (f"touch {self.marker}",)


def test_refused_train_state_is_one_line_without_torch_advice(tmp_path):
    make_checkpoint(tmp_path)
    marker = tmp_path / "marker"
    torch.save({"optimizer": _CallsSystem(marker), "epoch": 7}, tmp_path / checkpoint.TRAIN_STATE_FILE)
    with pytest.raises(CheckpointError) as e:
        checkpoint.load_train_state(tmp_path)
    msg = one_line_error(e)
    assert "weights_only" not in msg and "trusted source" not in msg
    assert "system" in msg and checkpoint.TRAIN_STATE_FILE in msg
    assert not marker.exists()


def _valid_optimizer_state():
    return torch.optim.AdamW(build_policy(tiny_cfg(), 1, 2).parameters()).state_dict()


@pytest.mark.parametrize("state", [
    [1, 2],
    "epoch 7",
    {"epoch": 7},
    {"optimizer": "adam"},
    {"optimizer": {}, "epoch": 7},
    {"optimizer": {"state": {}, "param_groups": {}}, "epoch": 7},
    {"optimizer": {"state": {}, "param_groups": [{"lr": 1.0}]}, "epoch": 7},
    {"optimizer": {"state": {0: [1.0]}, "param_groups": []}, "epoch": 7},
    {"optimizer": "valid", "epoch": "7"},
    {"optimizer": "valid", "epoch": True},
    {"optimizer": "valid", "epoch": -1},
    {"optimizer": "valid", "epoch": 7.0},
])
def test_train_state_of_wrong_structure(tmp_path, state):
    make_checkpoint(tmp_path)
    if isinstance(state, dict) and state.get("optimizer") == "valid":
        state = {**state, "optimizer": _valid_optimizer_state()}
    torch.save(state, tmp_path / checkpoint.TRAIN_STATE_FILE)
    with pytest.raises(CheckpointError) as e:
        checkpoint.load_train_state(tmp_path)
    assert "not an slfm training state" in one_line_error(e)


def test_valid_train_state_passes_the_structure_check(tmp_path):
    make_checkpoint(tmp_path)
    torch.save({"optimizer": _valid_optimizer_state(), "epoch": 0}, tmp_path / checkpoint.TRAIN_STATE_FILE)
    assert checkpoint.load_train_state(tmp_path)["epoch"] == 0


def test_truncated_train_state_is_one_line(tmp_path):
    make_checkpoint(tmp_path)
    file = tmp_path / checkpoint.TRAIN_STATE_FILE
    blob = file.read_bytes()
    for cut in (len(blob) // 2, 10, 0):
        file.write_bytes(blob[:cut])
        with pytest.raises(CheckpointError) as e:
            checkpoint.load_train_state(tmp_path)
        assert "truncated or corrupt" in one_line_error(e)
    file.unlink()
    file.mkdir()
    with pytest.raises(CheckpointError, match="not a regular file"):
        checkpoint.load_train_state(tmp_path)


def test_save_leaves_only_the_checkpoint_files(tmp_path):
    make_checkpoint(tmp_path)
    make_checkpoint(tmp_path)
    assert {p.name for p in tmp_path.iterdir()} == {checkpoint.MODEL_FILE, checkpoint.TRAIN_STATE_FILE}
    # a model-only write removes the older train state with the same commit: never a mismatched pair
    make_checkpoint(tmp_path, optimizer=False)
    assert {p.name for p in tmp_path.iterdir()} == {checkpoint.MODEL_FILE}


def test_recover_rolls_a_committed_write_forward_and_a_pending_one_back(tmp_path):
    make_checkpoint(tmp_path)
    old = (tmp_path / checkpoint.MODEL_FILE).read_bytes()
    pending = tmp_path / checkpoint.PENDING_DIR
    pending.mkdir()
    (pending / checkpoint.MODEL_FILE).write_bytes(b"half a file")
    checkpoint.recover(tmp_path)
    assert not pending.exists() and (tmp_path / checkpoint.MODEL_FILE).read_bytes() == old
    commit = tmp_path / checkpoint.COMMIT_DIR
    commit.mkdir()
    (commit / checkpoint.MODEL_FILE).write_bytes(old + b"new")
    (commit / f"{checkpoint.TRAIN_STATE_FILE}.absent").touch()
    checkpoint.recover(tmp_path)
    checkpoint.recover(tmp_path)  # idempotent
    assert {p.name for p in tmp_path.iterdir()} == {checkpoint.MODEL_FILE}
    assert (tmp_path / checkpoint.MODEL_FILE).read_bytes() == old + b"new"


# --- metadata of the wrong structure, impossible sizes, weights that do not fit ---------

def _stored(path):
    from safetensors import safe_open
    from safetensors.torch import load_file

    with safe_open(str(path / checkpoint.MODEL_FILE), framework="pt") as fh:
        meta = json.loads(fh.metadata()["slfm"])
    return meta, load_file(str(path / checkpoint.MODEL_FILE))


def _write(path, meta, tensors):
    from safetensors.torch import save_file

    path.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(path / checkpoint.MODEL_FILE), metadata={"slfm": json.dumps(meta)})


def _set(meta, dotted, value):
    *parents, last = dotted.split(".")
    d = meta
    for p in parents:
        d = d[p]
    d[last] = value


def _without(meta, key):
    return {k: v for k, v in meta.items() if k != key}


BAD_META = {
    "a list": lambda m: [m],
    "a string": lambda m: "slfm",
    "a number": lambda m: 7,
    "null": lambda m: None,
    **{f"no {k}": functools.partial(_without, key=k)
       for k in ("config", "task", "method", "epoch", "obs_norm", "act_norm", "obs_dim", "act_dim")},
    "task a number": lambda m: {**m, "task": 5},
    "method null": lambda m: {**m, "method": None},
    "epoch text": lambda m: {**m, "epoch": "7"},
    "epoch negative": lambda m: {**m, "epoch": -1},
    "epoch bool": lambda m: {**m, "epoch": True},
    "obs_dim zero": lambda m: {**m, "obs_dim": 0},
    "obs_dim huge": lambda m: {**m, "obs_dim": 10**7},
    "act_dim float": lambda m: {**m, "act_dim": 2.0},
    "config a list": lambda m: {**m, "config": [1]},
    "config unknown key": lambda m: {**m, "config": {**m["config"], "nosuch": 1}},
    "obs_norm a list": lambda m: {**m, "obs_norm": [0.5]},
    "obs_norm short": lambda m: {**m, "obs_norm": {"mean": [], "std": []}},
    "act_norm text": lambda m: {**m, "act_norm": {"mean": ["a", "b"], "std": [1.0, 1.0]}},
    "act_norm zero std": lambda m: {**m, "act_norm": {"mean": [0.0, 0.0], "std": [0.0, 1.0]}},
    "task differs from config": lambda m: {**m, "task": "avoiding"},
}


@pytest.mark.parametrize("case", BAD_META)
def test_metadata_of_the_wrong_structure_is_one_line(tmp_path, case):
    make_checkpoint(tmp_path / "good")
    meta, tensors = _stored(tmp_path / "good")
    _write(tmp_path / "bad", BAD_META[case](meta), tensors)
    with pytest.raises(CheckpointError) as e:
        checkpoint.load(tmp_path / "bad")
    msg = one_line_error(e)
    assert "model.safetensors" in msg and "metadata" in msg


@pytest.mark.parametrize("key,value,needle", [
    ("config.model.width", 10**7, "model.width"),
    ("config.model.n_steps", 10**6, "model.n_steps"),
    ("config.model.time_features", -2, "model.time_features"),
    ("config.seed", 2**64, "seed"),
    ("config.model.width", "wide", "model.width"),
    ("config.loss.alpha", 5.0, "alpha"),
    ("config.model", [1], "model"),
])
def test_impossible_config_in_metadata_is_one_line(tmp_path, key, value, needle):
    make_checkpoint(tmp_path / "good")
    meta, tensors = _stored(tmp_path / "good")
    _set(meta, key, value)
    _write(tmp_path / "bad", meta, tensors)
    with pytest.raises(CheckpointError) as e:
        checkpoint.load(tmp_path / "bad")
    msg = one_line_error(e)
    assert "invalid config" in msg and needle in msg


@pytest.mark.parametrize("case", ["wider config", "missing tensor", "extra tensor", "reshaped tensor",
                                  "obs_dim off"])
def test_weights_that_do_not_fit_the_metadata_are_one_line(tmp_path, case):
    make_checkpoint(tmp_path / "good")
    meta, tensors = _stored(tmp_path / "good")
    name = sorted(tensors)[0]
    if case == "wider config":
        meta["config"]["model"]["width"] = 32
    elif case == "missing tensor":
        del tensors[name]
    elif case == "extra tensor":
        tensors["intruder"] = torch.zeros(3)
    elif case == "reshaped tensor":
        tensors[name] = torch.zeros(tensors[name].numel() + 1)
    else:
        meta["obs_dim"], meta["obs_norm"] = 3, {"mean": [0.0] * 3, "std": [1.0] * 3}
    _write(tmp_path / "bad", meta, tensors)
    with pytest.raises(CheckpointError) as e:
        checkpoint.load(tmp_path / "bad")
    assert "does not match its config" in one_line_error(e)


def test_metadata_claiming_a_huge_policy_is_refused_without_building_it(tmp_path, monkeypatch):
    """Width 8192 x depth 64 is a valid config (tens of GB of weights): a file whose tensors are
    tiny is refused from their shapes, and the policy is never built outside torch's meta device."""
    make_checkpoint(tmp_path / "good")
    meta, tensors = _stored(tmp_path / "good")
    meta["config"]["model"].update(width=8192, depth=64, head_depth=64)
    _write(tmp_path / "bad", meta, tensors)
    real = checkpoint.build_policy

    def meta_only(*args, **kw):
        assert torch.get_default_device().type == "meta", "a real policy was built from the metadata"
        return real(*args, **kw)

    monkeypatch.setattr(checkpoint, "build_policy", meta_only)
    with pytest.raises(CheckpointError) as e:
        checkpoint.load(tmp_path / "bad")
    assert "does not match its config" in one_line_error(e)


def test_checkpoint_path_that_is_a_folder_is_one_line(tmp_path):
    (tmp_path / checkpoint.MODEL_FILE).mkdir()
    with pytest.raises(CheckpointError) as e:
        checkpoint.load(tmp_path)
    assert "not a regular file" in one_line_error(e)
