"""Run configuration: layering, validation, immutability, round trips."""

import dataclasses
import json

import pytest

from slfm_cli.core import config
from slfm_cli.core.config import PRESETS, ConfigError, RunConfig
from slfm_cli.core.methods import BUILTIN_METHODS, checked_method
from tasks.crossing import CrossingTask

DEFAULTS = CrossingTask().defaults()


def build(**kw):
    args = {"task": "crossing", "method": "slfm", "seed": 0, "task_defaults": DEFAULTS}
    args.update(kw)
    return config.build(**args)


def test_layering_precedence():
    base = build()
    assert base.model.width == 128 and base.model.source == "fixed" and base.loss.alpha == 0.0  # task
    assert base.model.n_steps == RunConfig().model.n_steps  # dataclass default
    cpu = build(preset="cpu")
    assert cpu.model.depth == 3 and cpu.model.width == 256 and cpu.model.head_depth == 1
    assert cpu.loss.estimator == "sampled" and cpu.train.epochs == 1000 and cpu.train.batch_size == 512
    # TOML beats the preset; CLI overrides beat TOML
    toml = {"model": {"width": 32}, "train": {"epochs": 7}}
    t = build(preset="cpu", toml=toml)
    assert t.model.width == 32 and t.train.epochs == 7 and t.loss.estimator == "sampled"
    o = build(preset="cpu", toml=toml, overrides={"model": {"width": 8}})
    assert o.model.width == 8 and o.train.epochs == 7
    assert build(seed=5, method="fm").seed == 5


def test_paper_preset_is_the_appendix():
    """--preset paper on Avoiding equals the paper's appendix, value by value."""
    from tasks.avoiding_task import AvoidingTask

    cfg = build(task="avoiding", task_defaults=AvoidingTask().defaults(), preset="paper")
    m, loss, train = cfg.model, cfg.loss, cfg.train
    assert m.n_handles == 4 and m.lift_dim == 0  # K = 4, d_g = K (0 stands for K)
    assert m.sigma_iso == 1.0  # fixed isotropic source scale
    assert loss.alpha == 0.25 and loss.beta == 0.3 and loss.balance == 0.01  # floor, anchor, balance
    assert m.n_steps == 10  # Euler steps
    assert m.width == 256 and m.depth == 6 and m.head_depth == 6  # encoder, field, source heads
    assert loss.estimator == "full"  # the full sum over handles
    assert train.epochs == 2000
    # the cpu preset differs exactly where the README says
    cpu = build(task="avoiding", task_defaults=AvoidingTask().defaults(), preset="cpu")
    diff = {(s, k) for s in ("model", "loss", "train") for k, v in dataclasses.asdict(getattr(cfg, s)).items()
            if dataclasses.asdict(getattr(cpu, s))[k] != v}
    assert diff == {("model", "sigma_iso"), ("model", "depth"), ("model", "head_depth"), ("loss", "estimator"),
                    ("train", "epochs"), ("train", "batch_size")}


def test_toml_file(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('seed = 3\n[model]\nwidth = 24\nfixed_means = [[0.0, 1.0], [2.0, 3.0]]\n'
                    '[loss]\nestimator = "sampled"\n')
    cfg = build(toml=config.load_toml(path))
    assert cfg.seed == 3 and cfg.model.width == 24 and cfg.loss.estimator == "sampled"
    assert cfg.model.fixed_means == ((0.0, 1.0), (2.0, 3.0))  # lists become hashable tuples
    hash(cfg)
    with pytest.raises(ConfigError, match="not found"):
        config.load_toml(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[model\nwidth = ")
    with pytest.raises(ConfigError, match="not valid TOML"):
        config.load_toml(bad)


@pytest.mark.parametrize("layer", [
    {"overrides": {"model": {"widht": 3}}},
    {"toml": {"nosuch": 1}},
    {"toml": {"train": {"epochs": 2, "speed": 1}}},
    {"overrides": {"model": 3}},
])
def test_unknown_or_misplaced_keys(layer):
    with pytest.raises(ConfigError):
        build(**layer)


@pytest.mark.parametrize("overrides,match", [
    ({"loss": {"alpha": 2.0}}, "alpha"),
    ({"loss": {"alpha": -0.1}}, "alpha"),
    ({"data": {"action_chunk": 2, "execute_steps": 3}}, "execute_steps"),
    ({"data": {"execute_steps": 0}}, "execute_steps"),
    ({"loss": {"estimator": "one"}}, "estimator"),
    ({"loss": {"coupling": "oracle"}}, "coupling"),
    ({"model": {"n_handles": 3}}, "fixed_means"),
    ({"model": {"lift_dim": 1}}, "lift_dim"),
    ({"model": {"lift_scale": 0.0}}, "lift_scale"),
    ({"model": {"source": "magic"}}, "source"),
    ({"train": {"lr": 0.0}}, "lr"),
    ({"train": {"device": "tpu"}}, "device"),
    ({"train": {"epochs": 0}}, "epochs"),
])
def test_impossible_values(overrides, match):
    with pytest.raises(ConfigError, match=match):
        build(overrides=overrides)


def test_unknown_method_and_preset():
    with pytest.raises(ConfigError, match="unknown method 'flow'"):
        checked_method(build(method="flow").method)  # the registry, not the config, knows the methods
    with pytest.raises(ConfigError, match="unknown preset 'gpu'"):
        build(preset="gpu")


def test_frozen():
    cfg = build()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 1
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.model.width = 1


@pytest.mark.parametrize("method", BUILTIN_METHODS)
def test_dict_and_json_round_trip(method):
    cfg = build(method=method, preset="cpu", overrides={"model": {"width": 8}, "seed": 9})
    assert config.from_dict(cfg.to_dict()) == cfg
    assert config.from_dict(json.loads(cfg.to_json())) == cfg
    assert json.loads(cfg.to_json())["model"]["width"] == 8


def test_wrong_type_is_config_error():
    with pytest.raises(ConfigError):
        build(overrides={"model": {"width": "abc"}})


def test_checkpoint_every_zero_is_rejected():
    with pytest.raises(ConfigError):
        build(overrides={"train": {"checkpoint_every": 0}})


def test_zero_samples_is_rejected():
    with pytest.raises(ConfigError):
        build(overrides={"data": {"n_samples": 0}})


def test_presets_only_name_real_keys():
    from tasks.avoiding_task import AvoidingTask

    for name in PRESETS:
        build(task="avoiding", task_defaults=AvoidingTask().defaults(), preset=name)


def test_preset_of_names_the_preset_or_the_few_values_changed_from_it():
    from tasks.avoiding_task import AvoidingTask

    defaults = AvoidingTask().defaults()
    cpu = json.loads(build(task="avoiding", task_defaults=defaults, preset="cpu").to_json())
    assert config.preset_of(cpu, defaults) == "cpu"
    one = json.loads(json.dumps(cpu))
    one["model"]["sigma_iso"], one["train"]["threads"] = 1.0, 2  # threads never counts
    assert config.preset_of(one, defaults) == "cpu + model.sigma_iso=1.0"
    two = json.loads(json.dumps(one))
    two["loss"]["beta"] = 1.0
    assert config.preset_of(two, defaults) == "cpu + loss.beta=1.0, model.sigma_iso=1.0"
    assert config.preset_of(two, defaults, ignore=("beta",)) == "cpu + model.sigma_iso=1.0"
    many = json.loads(json.dumps(two))
    many["model"].update(width=32, depth=1)
    assert config.preset_of(many, defaults) == "custom"
    assert config.preset_of(None, defaults) == "custom"


def test_avoiding_backend_resolution(tmp_path):
    from tasks.avoiding_task import AvoidingTask

    task = AvoidingTask()
    cfg = build(task="avoiding", task_defaults=task.defaults())
    assert cfg.env.backend == "auto" and cfg.data.resimulate
    # no model files under the data root: the point mass, re-simulated history kept
    bare = task.resolve(cfg, tmp_path)
    assert bare.env.backend == "pointmass" and bare.data.resimulate
    (tmp_path / "d3il" / "models").mkdir(parents=True)
    found = task.resolve(cfg, tmp_path)
    # D3IL's Panda: the recordings are its own positions, used as recorded
    assert found.env.backend == "d3il" and not found.data.resimulate
    scripted = build(task="avoiding", task_defaults=task.defaults(), overrides={"data": {"source": "scripted"}})
    assert task.resolve(scripted, tmp_path).env.backend == "pointmass"
    forced = build(task="avoiding", task_defaults=task.defaults(),
                   overrides={"data": {"source": "scripted"}, "env": {"backend": "d3il"}})
    with pytest.raises(ConfigError, match="scripted"):
        task.resolve(forced, tmp_path)
    with pytest.raises(ConfigError, match="env.l3_radius"):
        build(task="avoiding", task_defaults=task.defaults(), overrides={"env": {"l3_radius": 0.04}})


# --- seeds, size bounds, non-finite values, option precedence, unreadable files ----------

def _avoiding(**kw):
    from tasks.avoiding_task import AvoidingTask

    return build(task="avoiding", task_defaults=AvoidingTask().defaults(), **kw)


@pytest.mark.parametrize("seed", [-1, 2**63, 2**64, 2**64 + 3])
def test_seed_outside_the_stream_range_is_refused(seed):
    with pytest.raises(ConfigError, match=r"seed must be an integer in \[0, 2\*\*63-1\]"):
        build(seed=seed)
    with pytest.raises(ConfigError, match="seed"):
        build(toml={"seed": seed})
    with pytest.raises(ConfigError, match="--seed"):
        config.check_seed(seed, "--seed")


def test_seed_range_ends_are_accepted():
    assert build(seed=0).seed == 0 and build(seed=config.MAX_SEED).seed == config.MAX_SEED == 2**63 - 1
    with pytest.raises(ConfigError):
        config.check_seed(True)


@pytest.mark.parametrize("key", sorted(config.BOUNDS))
def test_size_bounds(key):
    section, name = key.split(".")
    low, high = config.BOUNDS[key]
    for bad in (low - 1, high + 1, -2, 10**12):
        if low <= bad <= high:
            continue
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")) as err:
            _avoiding(overrides={section: {name: bad}})
        assert "\n" not in str(err.value) and str(bad) in str(err.value)
    for good in (low, high):
        overrides = {section: {name: good}}
        if key == "data.action_chunk":
            overrides["data"]["execute_steps"] = 1
        assert getattr(getattr(_avoiding(overrides=overrides), section), name) == good


def test_the_bounds_the_issue_names():
    for section, name, value in [("model", "width", 10**6), ("model", "n_steps", 10**6), ("model", "depth", 10**4),
                                 ("model", "time_features", -2), ("model", "n_handles", 10**4),
                                 ("train", "threads", -1)]:
        with pytest.raises(ConfigError, match=f"{section}.{name}"):
            build(overrides={section: {name: value}})
    with pytest.raises(ConfigError, match="weight_decay"):
        build(overrides={"train": {"weight_decay": -1.0}})
    with pytest.raises(ConfigError, match="lift_dim"):
        build(method="slfm", overrides={"model": {"lift_dim": 10**6}})


@pytest.mark.parametrize("section,name,value", [("train", "lr", float("inf")), ("loss", "beta", float("nan")),
                                                ("model", "sigma_min", float("inf")),
                                                ("train", "weight_decay", float("nan"))])
def test_non_finite_values_are_refused(section, name, value):
    with pytest.raises(ConfigError, match=f"{section}.{name}"):
        build(overrides={section: {name: value}})


@pytest.mark.parametrize("means", [[[0.0, "a"], [1.0, 2.0]], [[0.0], [1.0, 2.0]], [[0.0, float("nan")], [1.0, 2.0]],
                                   [1.0, 2.0], [[True, 0.0], [1.0, 2.0]]])
def test_malformed_fixed_means_are_refused(means):
    with pytest.raises(ConfigError, match="fixed_means"):
        build(overrides={"model": {"fixed_means": means}})


def test_explicit_options_in_overrides_beat_the_toml():
    toml = {"task": "avoiding", "method": "fm", "seed": 3}
    assert (build(toml=toml).task, build(toml=toml).method, build(toml=toml).seed) == ("avoiding", "fm", 3)
    cfg = build(toml=toml, overrides={"task": "crossing", "method": "cpd", "seed": 1})
    assert (cfg.task, cfg.method, cfg.seed) == ("crossing", "cpd", 1)


def test_unreadable_toml_files(tmp_path):
    import os

    folder = tmp_path / "dir.toml"
    folder.mkdir()
    binary = tmp_path / "bin.toml"
    binary.write_bytes(bytes(range(256)))
    nul = tmp_path / "nul.toml"
    nul.write_bytes(b"seed = 1\x00\n")
    large = tmp_path / "large.toml"
    large.write_text("# " + "x" * config.MAX_TOML_BYTES + "\n")
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    for path, needle in [(folder, "is a folder"), (binary, "not a TOML text file"), (nul, "not valid TOML"),
                         (large, "larger than"), (fifo, "not a regular file")]:
        with pytest.raises(ConfigError, match=needle) as err:
            config.load_toml(path)
        assert "\n" not in str(err.value) and str(path) in str(err.value)


def test_changed_keys_names_the_dotted_keys_two_configs_differ_at():
    from slfm_cli.core.config import changed_keys

    a = {"task": "avoiding", "train": {"epochs": 1000, "lr": 1e-3}, "model": {"hidden": [256, 256]}}
    b = {"task": "avoiding", "train": {"epochs": 3000, "lr": 1e-3}, "model": {"hidden": [256]}, "env": {"x": 1}}
    assert changed_keys(a, b) == ["env.x", "model.hidden", "train.epochs"]
    assert changed_keys(a, a) == []
