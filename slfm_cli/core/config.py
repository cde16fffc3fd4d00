"""Frozen run configuration, built from CLI options, a TOML file and a preset.

Precedence (lowest first): dataclass defaults (the paper's appendix), the task's
defaults, the preset, the TOML file, then explicit CLI options (`--set`, and `--task`,
`--method`, `--seed` when given: they beat a TOML file's top-level `task`/`method`/`seed`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# Avoiding simulators. "auto" resolves, when a run starts, to "d3il" if D3IL's model files are
# under the data root and to "pointmass" otherwise; a checkpoint always stores the resolved name.
BACKENDS = ("d3il", "pointmass")
L3_RADII = (0.025, 0.03)  # D3IL's released level-3 obstacle radius; the one the recordings fit
ESTIMATORS = ("full", "sampled")
# Seeds key the counter-based streams (slfm_cli/rng.py) as unsigned 64-bit words; a larger or a
# negative seed would be wrapped onto another seed's streams, so only 0..2^63-1 are accepted
# (the range every numpy/torch/Parquet int64 holds as well).
MAX_SEED = 2**63 - 1
MAX_TOML_BYTES = 1 << 20  # a run config is a few hundred bytes
# (low, high) bounds of the integer sizes: generous, but they refuse a value that would only
# allocate without bound (a 10^6-wide network, 10^6 Euler steps, ...) with one line up front
BOUNDS: dict[str, tuple[int, int]] = {
    "model.n_handles": (1, 64),
    "model.width": (1, 8192),
    "model.depth": (1, 64),
    "model.head_depth": (0, 64),
    "model.n_steps": (1, 1000),
    # 2^i * pi for i < time_features: past 2^63 in float32 the features are noise, past 2^127 inf
    "model.time_features": (1, 64),
    "data.obs_history": (1, 256),
    "data.action_chunk": (1, 256),
    "data.n_samples": (1, 10_000_000),
    "data.n_demos": (1, 100_000),
    "train.threads": (0, 1024),
    "train.epochs": (1, 10_000_000),
    "train.batch_size": (1, 10_000_000),
    "train.checkpoint_every": (1, 10_000_000),
    "gym.max_steps": (0, 10_000_000),
}
# Every float value (and fixed_means entry) lies in [-MAX_FLOAT, MAX_FLOAT]: far inside float32's
# 3.4e38, so none overflows when it becomes a tensor, and above any scale, weight or radius that means
# something. AdamW steps of more than MAX_LR are no training.
MAX_FLOAT = 1e6
MAX_LR = 1.0
# Training holds four float32 numbers per weight: the weight, its gradient and AdamW's two moments
TRAIN_BYTES_PER_WEIGHT = 16
# The share of physical memory a run's weights and optimizer state may take: the rest is for the
# activations, the data and everything else on the machine
TRAIN_MEMORY_FRACTION = 0.5


class ConfigError(ValueError):
    """An impossible or malformed configuration."""


@dataclass(frozen=True)
class ModelConfig:
    n_handles: int = 4  # K
    lift_dim: int = 0  # d_g; 0 means d_g = K
    lift_scale: float = 1.0  # lambda
    width: int = 256
    depth: int = 6  # residual Mish layers of the encoder and of the field
    head_depth: int = 2  # residual layers of the source-prior head
    time_features: int = 8
    # Floor on the learned component scales (normalised action units). Each handle's flow must
    # also carry its floor share of the other modes' actions; with the NLL alone the scales shrink
    # to a cluster's width and that share is squeezed into the Gaussian's tails (Avoiding success
    # 0.26 at sigma_min = 1e-3 vs 0.74 at 0.5 after 600 epochs, seed 0; see README). The learned
    # scales sit on this floor, and it decides how causal a forced handle is: on d3il 0.1 keeps
    # success (0.85) and makes the handle a larger cause than a noise redraw (README, issue 10).
    sigma_min: float = 0.5
    # sigma_iso > 0 fixes every component's isotropic scale at sigma_iso instead of learning it.
    sigma_iso: float = 0.0
    n_steps: int = 10  # Euler steps
    # "learned": the state-conditioned mixture of the paper. "fixed": the task supplies
    # state-independent means/scale and uniform weights (the crossing diagnostic).
    source: str = "learned"
    fixed_means: tuple[tuple[float, ...], ...] = ()
    fixed_sigma: float = 0.2


@dataclass(frozen=True)
class LossConfig:
    alpha: float = 0.25  # responsibility floor
    w_src: float = 1.0  # mixture NLL weight
    beta: float = 0.3  # anchor weight
    balance: float = 0.01  # b_w, source-balance weight
    estimator: str = "full"  # "full": sum over all K handles; "sampled": one handle ~ gamma
    # "posterior": r_k from the mixture; "labels": the dataset's handle labels (diagnostic)
    coupling: str = "posterior"


@dataclass(frozen=True)
class DataConfig:
    obs_history: int = 1
    action_chunk: int = 1
    execute_steps: int = 1  # chunk steps executed open-loop per policy call
    normalize_obs: bool = True
    normalize_actions: bool = True
    n_samples: int = 4096  # generated tasks only
    variant: str = "default"  # task variant
    # avoiding, pointmass backend only: actual positions re-simulated through the point mass
    # (the recordings are Panda positions; on the d3il backend they are used as recorded)
    resimulate: bool = True
    source: str = "real"  # avoiding: "real" (D3IL pickles) or "scripted"
    n_demos: int = 96  # scripted demonstrator only


@dataclass(frozen=True)
class EnvConfig:
    # avoiding: "d3il" | "pointmass" | "auto" (resolved at train time); pusht: "gym-pusht";
    # "none": no simulator (crossing)
    backend: str = "auto"
    l3_radius: float = 0.025  # level-3 obstacle radius: 0.025 released D3IL, 0.03 the recordings


@dataclass(frozen=True)
class TrainConfig:
    epochs: int = 2000
    batch_size: int = 1024
    lr: float = 1e-3
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    checkpoint_every: int = 100  # epochs
    device: str = "cpu"
    threads: int = 0  # torch intra-op threads; 0 = torch default
    # 0: deploy the last weights. > 0: deploy an exponential moving average of the weights, its decay
    # warming up as Diffusion Policy's EMAModel does (1 - (1 + step)^-0.75, power 0.75) and capped here
    # (DP: 0.9999); the raw weights stay in the train state, so a resumed run continues them exactly.
    ema_decay: float = 0.0


@dataclass(frozen=True)
class GymConfig:
    """The generic gymnasium task (tasks/gym_task.py, `--task gym`): which env, which demonstrations, which
    outcome labeller. A config stores this section only where it differs from these defaults, so the configs
    (and run ids, and tables) of every other task are what they were before the section existed."""

    env_id: str = ""  # a gymnasium id; "package:Env-v0" imports package first (which registers the env)
    dataset: str = ""  # a LeRobotDataset (v2/v3) or Minari dataset folder; a relative path lies under the data root
    format: str = "auto"  # "lerobot" | "minari" | "auto" (told apart by meta/info.json and metadata.json)
    labeller: str = ""  # "module:function" mapping an episode's Trajectory to its outcome label (a short string)
    max_steps: int = 0  # the episode horizon; 0: the env's registered max_episode_steps
    obs_key: str = ""  # the state feature: "" = "observation.state" (LeRobot) or a dict observation's "observation"
    action_key: str = ""  # "" = "action"


@dataclass(frozen=True)
class RunConfig:
    task: str = "crossing"
    method: str = "slfm"  # a name of the method registry (slfm_cli/core/methods.py), checked where it is used
    seed: int = 0
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: DataConfig = field(default_factory=DataConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    gym: GymConfig = field(default_factory=GymConfig)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        if self.gym == GymConfig():  # see GymConfig
            del d["gym"]
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)


PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    # The paper's appendix (D3IL Avoiding): K = 4, d_g = K, a fixed isotropic source scale
    # sigma_iso = 1.0, floor 0.25, anchor/balance 0.3/0.01, 10 Euler steps, encoder, shared
    # field and source heads all six 256-wide residual Mish layers, 2000 epochs, the full sum
    # over handles. Every value is spelled out so later changes of the defaults leave it alone.
    "paper": {
        "model": {"n_handles": 4, "lift_dim": 0, "sigma_iso": 1.0, "width": 256, "depth": 6, "head_depth": 6,
                  "n_steps": 10},
        "loss": {"alpha": 0.25, "beta": 0.3, "balance": 0.01, "estimator": "full"},
        "train": {"epochs": 2000},
    },
    # Lighter networks and the one-handle estimator: about K times less field work per step.
    "cpu": {
        "model": {"width": 256, "depth": 3, "head_depth": 1},
        "loss": {"estimator": "sampled"},
        "train": {"epochs": 1000, "batch_size": 512},
    },
}

_SECTIONS = {"model": ModelConfig, "loss": LossConfig, "data": DataConfig, "env": EnvConfig,
             "train": TrainConfig, "gym": GymConfig}
GYM_FORMATS = ("auto", "lerobot", "minari")


def _merge(base: dict, update: dict, where: str) -> dict:
    out = dict(base)
    for key, value in update.items():
        if key not in base:
            raise ConfigError(f"unknown config key '{where}{key}'")
        if isinstance(base[key], dict):
            if not isinstance(value, dict):
                raise ConfigError(f"config key '{where}{key}' must be a table")
            out[key] = _merge(base[key], value, f"{where}{key}.")
        else:
            out[key] = value
    return out


def _tuplify(value):
    if isinstance(value, list):
        return tuple(_tuplify(v) for v in value)
    return value


def _check_type(where: str, default, value):
    """The value cast to the default's type, or a ConfigError."""
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif isinstance(default, str):
        ok = isinstance(value, str)
    else:
        ok = isinstance(value, tuple | list)
    if not ok:
        raise ConfigError(f"config key '{where}' must be of type {type(default).__name__}, got {value!r}")
    return value


def from_dict(d: dict[str, Any]) -> RunConfig:
    base = dataclasses.asdict(RunConfig())
    merged = _merge(base, d, "")
    for name in _SECTIONS:
        for key, value in merged[name].items():
            merged[name][key] = _check_type(f"{name}.{key}", base[name][key], value)
    for key in ("task", "method", "seed"):
        merged[key] = _check_type(key, base[key], merged[key])
    sections = {}
    for name, cls in _SECTIONS.items():
        values = {k: _tuplify(v) for k, v in merged[name].items()}
        try:
            sections[name] = cls(**values)
        except TypeError as exc:
            raise ConfigError(f"bad [{name}] section: {exc}") from None
    top = {k: v for k, v in merged.items() if k not in _SECTIONS}
    cfg = RunConfig(**top, **sections)
    validate(cfg)
    return cfg


def with_defaults(stored: dict[str, Any]) -> dict[str, Any]:
    """A stored config (as tables and checkpoints keep it) with the keys its sections lack filled in at their
    defaults: a key added after the config was written defaults to the behaviour it was made with."""
    defaults = json.loads(RunConfig().to_json())
    return {name: {**defaults[name], **value} if isinstance(value, dict) and isinstance(defaults.get(name), dict)
            else value for name, value in stored.items()}


def changed_keys(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """The dotted keys ("train.epochs") at which two stored configs differ, sorted."""
    def flat(value, prefix: str = "") -> dict[str, str]:
        if isinstance(value, dict) and value:
            return {k: v for key, item in value.items() for k, v in flat(item, f"{prefix}{key}.").items()}
        return {prefix.rstrip("."): json.dumps(value, sort_keys=True)}

    fa, fb = flat(a), flat(b)
    return sorted(k for k in fa.keys() | fb.keys() if fa.get(k) != fb.get(k))


def preset_of(config: dict[str, Any] | None, task_defaults: dict[str, Any], ignore: tuple[str, ...] = ()) -> str:
    """The preset whose model/loss/train values a stored config carries ("default" or a preset
    name), so tables made before configs named their preset are labelled too. A config that
    differs from its nearest preset in at most MAX_NAMED_CHANGES values is named by them
    ("cpu + model.sigma_iso=1.0"), any other is "custom"; keys named in `ignore` (besides device
    and threads) may differ."""
    if not config:
        return "custom"
    sections = ("model", "loss", "train")
    skipped = ("device", "threads", *ignore)

    def values(d):
        return {f"{s}.{k}": v for s in sections for k, v in d.get(s, {}).items() if k not in skipped}

    stored = json.loads(json.dumps(values(with_defaults(config))))
    nearest = None
    for name in (None, *PRESETS):
        try:
            candidate = build(config.get("task", "crossing"), config.get("method", "slfm"), 0, task_defaults, name)
        except ConfigError:
            continue
        base = values(json.loads(candidate.to_json()))
        changed = sorted(k for k in base.keys() | stored.keys() if base.get(k) != stored.get(k))
        if not changed:
            return name or "default"
        if nearest is None or len(changed) < len(nearest[1]):
            nearest = (name or "default", changed)
    if nearest is None or len(nearest[1]) > MAX_NAMED_CHANGES:
        return "custom"
    name, changed = nearest
    return f"{name} + " + ", ".join(f"{k}={stored.get(k)}" for k in changed)


MAX_NAMED_CHANGES = 3


def check_seed(seed, what: str = "seed") -> int:
    """The seed, or a ConfigError when it lies outside 0..2^63-1 (the streams' range)."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise ConfigError(f"{what} must be an integer in [0, 2**63-1] = [0, {MAX_SEED}], got {seed!r}")
    return seed


def parse_sets(items: list[str]) -> dict[str, dict[str, Any]]:
    """`section.key=value` pairs (`--set`), values read as TOML literals (bare words as strings)."""
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or "." not in key:
            raise ConfigError(f"--set expects section.key=value, got '{item}'")
        try:
            parsed = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            parsed = value
        section, name = key.split(".", 1)
        out.setdefault(section, {})[name] = parsed
    return out


def load_toml(path: Path) -> dict[str, Any]:
    """The TOML file at path as a dict; a missing, unreadable, binary or malformed file is a ConfigError."""
    path = Path(path)
    try:
        if path.is_dir():
            raise ConfigError(f"config file {path} is a folder, not a TOML file")
        if path.exists() and not path.is_file():
            raise ConfigError(f"config file {path} is not a regular file")
        with open(path, "rb") as fh:
            raw = fh.read(MAX_TOML_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except OSError as exc:
        raise ConfigError(f"cannot read config file {path}: {exc.strerror or type(exc).__name__}") from None
    if len(raw) > MAX_TOML_BYTES:
        raise ConfigError(f"config file {path} is larger than {MAX_TOML_BYTES // 1024} KiB: not a run config")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"config file {path} is not a TOML text file (not UTF-8)") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {str(exc).splitlines()[0]}") from None


def build(
    task: str,
    method: str,
    seed: int,
    task_defaults: dict[str, Any],
    preset: str | None = None,
    toml: dict[str, Any] | None = None,
    overrides: dict[str, Any] | None = None,
) -> RunConfig:
    """Layer defaults, task defaults, preset, TOML and CLI overrides into one RunConfig.

    task, method and seed are the bottom layer (a TOML file's top-level keys replace them);
    explicitly given CLI options belong in `overrides`, whose top level may hold task, method
    and seed too, so that they beat the TOML file.
    """
    if preset is not None and preset not in PRESETS:
        raise ConfigError(f"unknown preset '{preset}' (choose from {', '.join(PRESETS)})")
    d = dataclasses.asdict(RunConfig())
    d = _merge(d, {"task": task, "method": method, "seed": seed}, "")
    d = _merge(d, task_defaults, "")
    if preset:
        d = _merge(d, PRESETS[preset], "")
    if toml:
        d = _merge(d, toml, "")
    if overrides:
        d = _merge(d, overrides, "")
    return from_dict(d)


def physical_memory() -> int | None:
    """This machine's physical memory in bytes, or None where the system does not say."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, OSError, ValueError):
        return None


def check_training_memory(cfg: RunConfig, weights: int) -> None:
    """Refuse a config whose policy's weights (at least `weights`, the method's lower bound from the
    config alone) and optimizer state exceed TRAIN_MEMORY_FRACTION of physical memory: it would fail in
    the allocator, after the data is loaded, with a traceback. Separate from `validate`, as what fits
    depends on the machine that trains, not on the config."""
    total = physical_memory()
    if total is None:
        return
    need, limit = weights * TRAIN_BYTES_PER_WEIGHT, int(total * TRAIN_MEMORY_FRACTION)
    if need > limit:
        m = cfg.model
        raise ConfigError(f"model.width={m.width}, depth={m.depth}, head_depth={m.head_depth} need at least "
                          f"{need / 2**30:.1f} GiB to train ({weights:.2g} weights x "
                          f"{TRAIN_BYTES_PER_WEIGHT} bytes: weights, gradients, AdamW state), more than the "
                          f"limit of {limit / 2**30:.1f} GiB ({TRAIN_MEMORY_FRACTION:.0%} of this machine's "
                          f"{total / 2**30:.1f} GiB); make the model smaller")


def _is_number(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _is_bounded_number(x) -> bool:
    return _is_number(x) and math.isfinite(x) and abs(x) <= MAX_FLOAT


def _check_sizes_and_floats(cfg: RunConfig) -> None:
    """Every float finite and within MAX_FLOAT, every bounded integer size inside BOUNDS, fixed_means a
    numeric matrix."""
    for name in _SECTIONS:
        section = getattr(cfg, name)
        for f in dataclasses.fields(section):
            value = getattr(section, f.name)
            if isinstance(value, float) and not math.isfinite(value):
                raise ConfigError(f"config key '{name}.{f.name}' must be finite, got {value!r}")
            if isinstance(value, float) and abs(value) > MAX_FLOAT:
                raise ConfigError(f"config key '{name}.{f.name}' must lie in [-{MAX_FLOAT:g}, {MAX_FLOAT:g}], "
                                  f"got {value!r}")
    for key, (low, high) in BOUNDS.items():
        name, attr = key.split(".")
        value = getattr(getattr(cfg, name), attr)
        if not low <= value <= high:
            raise ConfigError(f"{key} must lie in [{low}, {high}], got {value!r}")
    means = cfg.model.fixed_means
    if means and not (all(isinstance(row, tuple) and row and all(map(_is_bounded_number, row)) for row in means)
                      and len({len(row) for row in means}) == 1):
        raise ConfigError(f"model.fixed_means must be a list of equal-length lists of finite numbers in "
                          f"[-{MAX_FLOAT:g}, {MAX_FLOAT:g}]")


def validate(cfg: RunConfig) -> None:
    m, loss, data, train, env = cfg.model, cfg.loss, cfg.data, cfg.train, cfg.env
    check_seed(cfg.seed, "seed")
    if not 0 < train.lr <= MAX_LR:  # before the generic float bound: this range is the one that means something
        raise ConfigError(f"train.lr must lie in (0, {MAX_LR:g}], got {train.lr!r}")
    _check_sizes_and_floats(cfg)
    checks = [
        (env.backend in (*BACKENDS, "auto", "none", "gym-pusht"),
         f"env.backend must be one of {', '.join(BACKENDS)}, gym-pusht or auto"),
        (env.l3_radius in L3_RADII, f"env.l3_radius must be one of {L3_RADII}"),
        (m.n_handles >= 1, "model.n_handles must be >= 1"),
        (m.lift_dim == 0 or m.n_handles <= m.lift_dim <= 1024,
         "model.lift_dim must be 0 (= K) or lie in [n_handles, 1024]"),
        (m.lift_scale > 0, "model.lift_scale must be > 0"),
        (m.source in ("learned", "fixed"), "model.source must be 'learned' or 'fixed'"),
        (m.source != "fixed" or len(m.fixed_means) == m.n_handles,
         "model.fixed_means needs one mean per handle"),
        (0.0 <= loss.alpha <= 1.0, "loss.alpha must lie in [0, 1]"),
        (loss.estimator in ESTIMATORS, f"loss.estimator must be one of {ESTIMATORS}"),
        (loss.coupling in ("posterior", "labels"), "loss.coupling must be 'posterior' or 'labels'"),
        (min(loss.w_src, loss.beta, loss.balance) >= 0, "loss weights must be >= 0"),
        (data.obs_history >= 1 and data.action_chunk >= 1, "data.obs_history/action_chunk must be >= 1"),
        (1 <= data.execute_steps <= data.action_chunk, "data.execute_steps must lie in [1, action_chunk]"),
        (train.epochs >= 1 and train.batch_size >= 1, "train.epochs/batch_size must be >= 1"),
        (train.weight_decay >= 0, "train.weight_decay must be >= 0"),
        (0 <= train.ema_decay < 1, "train.ema_decay must lie in [0, 1) (0: no moving average)"),
        (train.checkpoint_every >= 1, "train.checkpoint_every must be >= 1"),
        (data.n_samples >= 1 and data.n_demos >= 1, "data.n_samples and data.n_demos must be >= 1"),
        (m.sigma_iso >= 0 and m.sigma_min > 0, "model.sigma_iso must be >= 0 and sigma_min > 0"),
        (m.source != "fixed" or m.fixed_sigma > 0, "model.fixed_sigma must be > 0"),
        (train.device in ("cpu", "cuda"), "train.device must be 'cpu' or 'cuda'"),
        (cfg.gym.format in GYM_FORMATS, f"gym.format must be one of {', '.join(GYM_FORMATS)}"),
    ]
    for ok, message in checks:
        if not ok:
            raise ConfigError(message)
