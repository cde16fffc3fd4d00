"""Training: deterministic, resumable bit for bit, loud on bad data, logs every loss part."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from slfm_cli.core import checkpoint, config
from slfm_cli.core import train as train_mod
from slfm_cli.core.data import Dataset
from slfm_cli.core.tables import read_table
from slfm_cli.core.train import LOG_FILE, TrainingError, train
from tasks.crossing import CrossingTask

TASK = CrossingTask()


def tiny_cfg(method="slfm", seed=0, **sections):
    over = {"model": {"width": 16, "depth": 1}, "data": {"n_samples": 256},
            "train": {"epochs": 3, "batch_size": 96, "checkpoint_every": 100}}
    for name, values in sections.items():
        over.setdefault(name, {}).update(values)
    return config.build("crossing", method, seed, TASK.defaults(), overrides=over)


def run(cfg, out, **kw):
    return train(cfg, TASK.dataset(cfg, None), out, progress=False, **kw)


def weights(path):
    return checkpoint.load(path).policy.state_dict()


def assert_same_weights(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_two_runs_are_bit_identical(tmp_path):
    cfg = tiny_cfg()
    run(cfg, tmp_path / "a")
    run(cfg, tmp_path / "b")
    wa, wb = weights(tmp_path / "a"), weights(tmp_path / "b")
    assert_same_weights(wa, wb)
    la, lb = read_table(tmp_path / "a" / LOG_FILE)[0], read_table(tmp_path / "b" / LOG_FILE)[0]
    assert la.equals(lb)
    # the seed matters: another seed gives other weights
    run(tiny_cfg(seed=1), tmp_path / "c")
    assert not torch.equal(weights(tmp_path / "c")["field.out.weight"], wa["field.out.weight"])
    # and training moved the weights away from their seeded initialisation
    init = train_mod.build_policy(cfg, 1, 2).state_dict()
    assert not torch.equal(init["field.out.weight"], wa["field.out.weight"])


def test_resume_after_restart_matches_uninterrupted(tmp_path):
    full = tiny_cfg(train={"epochs": 4, "checkpoint_every": 2})
    run(full, tmp_path / "full")
    half = replace(full, train=replace(full.train, epochs=2))
    run(half, tmp_path / "resumed")
    assert checkpoint.load(tmp_path / "resumed").epoch == 2
    run(full, tmp_path / "resumed", resume=True)
    assert checkpoint.load(tmp_path / "resumed").epoch == 4
    assert_same_weights(weights(tmp_path / "full"), weights(tmp_path / "resumed"))
    lf, lr = read_table(tmp_path / "full" / LOG_FILE)[0], read_table(tmp_path / "resumed" / LOG_FILE)[0]
    assert list(lr.epoch) == [1, 2, 3, 4]
    assert lf.equals(lr)
    sf = checkpoint.load_train_state(tmp_path / "full")
    sr = checkpoint.load_train_state(tmp_path / "resumed")
    assert sf["epoch"] == sr["epoch"] == 4
    for k, v in sf["optimizer"]["state"].items():
        assert torch.equal(v["exp_avg"], sr["optimizer"]["state"][k]["exp_avg"])


def test_resume_after_real_interruption(tmp_path, monkeypatch):
    cfg = tiny_cfg(train={"epochs": 4, "checkpoint_every": 2})
    run(cfg, tmp_path / "full")
    steps_per_epoch = -(-256 // 96)
    real = train_mod.step_draws

    def interrupted(cfg_, step, *args):
        if step == 3 * steps_per_epoch + 1:  # part way through epoch 4
            raise KeyboardInterrupt
        return real(cfg_, step, *args)

    monkeypatch.setattr(train_mod, "step_draws", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run(cfg, tmp_path / "cut")
    monkeypatch.setattr(train_mod, "step_draws", real)
    assert checkpoint.load(tmp_path / "cut").epoch == 2
    assert not list((tmp_path / "cut").glob("*.tmp"))
    run(cfg, tmp_path / "cut", resume=True)
    assert_same_weights(weights(tmp_path / "full"), weights(tmp_path / "cut"))


def test_resume_refuses_another_config(tmp_path):
    run(tiny_cfg(train={"epochs": 2}), tmp_path)
    with pytest.raises(TrainingError, match="different config"):
        run(tiny_cfg(train={"epochs": 4}, model={"width": 8}), tmp_path, resume=True)
    with pytest.raises(TrainingError, match="different config"):
        run(tiny_cfg(train={"epochs": 4, "batch_size": 64}), tmp_path, resume=True)


def test_resume_without_state_starts_fresh(tmp_path):
    cfg = tiny_cfg(train={"epochs": 2})
    run(cfg, tmp_path / "a")
    run(cfg, tmp_path / "b", resume=True)
    assert_same_weights(weights(tmp_path / "a"), weights(tmp_path / "b"))


@pytest.mark.parametrize("field,value", [("obs", np.nan), ("actions", np.nan), ("actions", np.inf)])
def test_non_finite_data_is_refused(tmp_path, field, value):
    cfg = tiny_cfg()
    data = TASK.dataset(cfg, None)
    arr = getattr(data, field).copy()
    arr[3, 0] = value
    bad = Dataset(**{**{"obs": data.obs, "actions": data.actions, "labels": data.labels}, field: arr})
    with pytest.raises(TrainingError, match="NaN or infinite"):
        train(cfg, bad, tmp_path, progress=False)
    assert not tmp_path.exists() or not any(tmp_path.iterdir())


@pytest.mark.parametrize("method,source,expected", [
    ("slfm", "learned", {"fm", "src", "balance", "anchor", "total"}),
    ("slfm", "fixed", {"fm", "anchor", "total"}),
    ("slfm-nolift", "learned", {"fm", "src", "balance", "total"}),
    ("slfm-nolift", "fixed", {"fm", "total"}),
    ("fm", "fixed", {"fm", "total"}),
])
def test_train_log_has_every_loss_part(tmp_path, method, source, expected):
    cfg = tiny_cfg(method, model={"source": source}, train={"epochs": 2})
    result = run(cfg, tmp_path)
    df, meta = read_table(tmp_path / LOG_FILE)
    parts = set(df.columns) - {"epoch", "r_max"}
    assert parts == expected
    assert list(df.epoch) == [1, 2]
    assert np.isfinite(df.drop(columns="epoch").to_numpy()).all()
    assert meta["kind"] == "train_log" and config.from_dict(meta["config"]) == cfg
    assert set(result.final) - {"r_max"} == expected
    assert result.final["total"] == pytest.approx(df.total.iloc[-1])
    # total is the weighted sum of the parts (per-step means average linearly)
    lc = cfg.loss
    weights_ = {"fm": 1.0, "src": lc.w_src, "balance": lc.balance, "anchor": lc.beta}
    recombined = sum(weights_[p] * df[p] for p in expected - {"total"})
    np.testing.assert_allclose(df.total, recombined, rtol=1e-5)


def test_train_leaves_global_rng_alone(tmp_path):
    np_state, torch_state = np.random.get_state(), torch.random.get_rng_state()
    run(tiny_cfg(train={"epochs": 1}), tmp_path)
    st = np.random.get_state()
    assert st[0] == np_state[0] and np.array_equal(st[1], np_state[1]) and st[2:] == np_state[2:]
    assert torch.equal(torch_state, torch.random.get_rng_state())


def test_step_draws_depend_only_on_seed_and_step():
    cfg = tiny_cfg()
    a = train_mod.step_draws(cfg, 5, 8, 2, 2)
    b = train_mod.step_draws(cfg, 5, 8, 2, 2)
    c = train_mod.step_draws(cfg, 6, 8, 2, 2)
    assert torch.equal(a.eps, b.eps) and torch.equal(a.t, b.t) and torch.equal(a.handle_u, b.handle_u)
    assert not torch.equal(a.eps, c.eps)
    assert a.eps.shape == (8, 2, 2) and a.t.shape == (8, 2) and a.handle_u.shape == (8,)
    assert ((a.t > 0) & (a.t < 1)).all()
    order = train_mod.epoch_order(cfg, 0, 50)
    assert sorted(order.tolist()) == list(range(50)) and order.tolist() != list(range(50))
    assert not np.array_equal(order, train_mod.epoch_order(cfg, 1, 50))


# --- golden values --------------------------------------------------------------------------
# A fixed tiny seeded crossing run and its first deployed actions. This guards against silent
# changes to the SL-FM math, the random streams, the weight initialisation or the data: any such
# change moves these numbers. If a change is intended, re-record them and say so in the commit.

GOLDEN = {  # recorded from this very run (torch 2.13 CPU); rows: the first four samples
    "free": [[-0.7410049438476562, 1.035352110862732], [-0.5141140222549438, 1.0367348194122314],
             [-0.2196224480867386, -0.8308688402175903], [-0.6236739754676819, -0.5818497538566589]],
    "forced": [[-0.707741916179657, -0.93343186378479], [-0.48062705993652344, -0.9326661229133606],
               [-0.2196224480867386, -0.8308688402175903], [-0.6236739754676819, -0.5818497538566589]],
}


def test_golden_crossing_run(tmp_path):
    from tasks.crossing import sample_crossing

    cfg = tiny_cfg("slfm", seed=0, train={"epochs": 3, "batch_size": 128})
    run(cfg, tmp_path)
    samples, _ = sample_crossing(checkpoint.load(tmp_path, expect_task="crossing"), 0, 8, 2)
    got = {kind: samples[samples.kind == kind][["a_x", "a_y"]].to_numpy()[:4] for kind in ("free", "forced")}
    for kind, values in GOLDEN.items():
        np.testing.assert_allclose(got[kind], np.array(values), rtol=1e-5, atol=1e-6)
    # forced handle 0 shares free draws' noise: rows whose free draw picked handle 0 agree exactly
    free = samples[samples.kind == "free"]
    h0 = samples[(samples.kind == "forced") & (samples.handle == 0)]
    same = free.handle.to_numpy() == 0
    np.testing.assert_array_equal(free[same][["a_x", "a_y"]].to_numpy(), h0[same][["a_x", "a_y"]].to_numpy())


def test_the_moving_average_follows_diffusion_policys_warm_up():
    assert train_mod.ema_decay_at(0, 0.9999) == train_mod.ema_decay_at(1, 0.9999) == 0.0  # the first updates copy
    assert train_mod.ema_decay_at(2, 0.9999) == pytest.approx(1 - 2 ** -0.75)
    assert train_mod.ema_decay_at(10**9, 0.9999) == 0.9999  # capped
    rising = [train_mod.ema_decay_at(k, 0.9999) for k in range(2, 2000, 97)]
    assert rising == sorted(rising)


def test_update_average_is_the_convex_combination():
    a, p = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    before = a.weight.detach().clone()
    train_mod.update_average(a, p, 0.9)
    assert torch.allclose(a.weight, 0.9 * before + 0.1 * p.weight)
    train_mod.update_average(a, p, 0.0)
    assert torch.equal(a.weight, p.weight)


def test_an_averaged_run_deploys_the_average_and_resumes_bit_for_bit(tmp_path):
    plain = tiny_cfg(train={"epochs": 4, "checkpoint_every": 2})
    ema = tiny_cfg(train={"epochs": 4, "checkpoint_every": 2, "ema_decay": 0.9})
    run(plain, tmp_path / "plain")
    run(ema, tmp_path / "full")
    state = checkpoint.load_train_state(tmp_path / "full")
    # the optimizer's weights are the plain run's; the deployed ones are their average, not equal to them
    assert_same_weights(state["trained_weights"], weights(tmp_path / "plain"))
    deployed = weights(tmp_path / "full")
    assert not torch.equal(deployed["field.out.weight"], state["trained_weights"]["field.out.weight"])
    half = replace(ema, train=replace(ema.train, epochs=2))
    run(half, tmp_path / "resumed")
    run(ema, tmp_path / "resumed", resume=True)
    assert_same_weights(deployed, weights(tmp_path / "resumed"))
    assert_same_weights(state["trained_weights"], checkpoint.load_train_state(tmp_path / "resumed")["trained_weights"])


def test_the_moving_average_cannot_change_mid_run(tmp_path):
    run(tiny_cfg(train={"epochs": 2}), tmp_path / "plain")
    with pytest.raises(TrainingError, match="train.ema_decay=0, not 0.9"):
        run(tiny_cfg(train={"epochs": 4, "ema_decay": 0.9}), tmp_path / "plain", resume=True)
    with pytest.raises(config.ConfigError, match="train.ema_decay must lie in"):
        tiny_cfg(train={"ema_decay": 1.0})


def test_configs_stored_before_a_key_existed_keep_their_preset():
    """A stored config that lacks a key added later (at its old-behaviour default) is still its preset."""
    from tasks.avoiding_task import AvoidingTask

    defaults = AvoidingTask().defaults()
    stored = config.build("avoiding", "dp", 0, defaults, "cpu").to_dict()
    assert config.preset_of(stored, defaults) == "cpu"
    del stored["train"]["ema_decay"]
    assert config.preset_of(stored, defaults) == "cpu"
    stored["train"]["ema_decay"] = 0.9999
    assert config.preset_of(stored, defaults) == "cpu + train.ema_decay=0.9999"
