"""Checkpoints: safetensors weights plus JSON metadata; nothing is unpickled.

`model.safetensors` holds the policy's tensors and, in its string metadata, the run
config, the normaliser, task, method, commit and versions. `train_state.pt` (optimizer
moments and the epoch) is loaded with `torch.load(weights_only=True)` for --resume, and
`train_log.parquet` holds one row per trained epoch.

A checkpoint write is one unit: the files are written complete into `OUT/.checkpoint-pending/`,
that folder is renamed to `OUT/.checkpoint-commit/` (the commit point), and the files are then
moved from it onto `OUT/` one by one (train state, log, model last). `recover` finishes an
interrupted write: a committed set is moved into place (roll forward), a pending one is
discarded (roll back). So whatever instant a write is killed at, `recover` leaves `OUT/` with
either the previous or the new complete checkpoint; `train --resume` calls it first. Run
folders without these staging folders (every folder written before them) read as they are.

The three files name one run identity (`run_id`: a hash of the config and the instant the run
was created, in the model's metadata, the train state and the log's metadata), so a file copied
in from another run is refused by `load` and by `--resume` instead of being mixed in.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from .config import RunConfig, from_dict
from .data import Normalizer
from .method_contract import Method
from .methods import MethodError, build_policy, checked_method
from .provenance import machine, stamp
from .tables import TableError, read_table_meta, write_table

MODEL_FILE = "model.safetensors"
TRAIN_STATE_FILE = "train_state.pt"
LOG_FILE = "train_log.parquet"
PENDING_DIR = ".checkpoint-pending"  # a write in progress; discarded by `recover`
COMMIT_DIR = ".checkpoint-commit"  # a complete write; moved into place by `recover`
# the order the committed files are moved in: the model last, so a folder whose model appears
# for the first time already holds that checkpoint's train state and log
_MOVE_ORDER = (TRAIN_STATE_FILE, LOG_FILE, MODEL_FILE)


class CheckpointError(ValueError):
    """A checkpoint that is missing, truncated, corrupt or for another task."""


class RunIdentityError(CheckpointError):
    """A run folder whose train state or log belongs to another run than its model."""


def training_machines(ck: Checkpoint) -> list[dict]:
    """The machines that trained a checkpoint's epochs: [{"machine", "first_epoch", "last_epoch", "recorded"}]. A
    checkpoint saved before they were recorded names the machine of its last save for all its epochs
    (`recorded` false: a run resumed elsewhere would have had other machines for some)."""
    meta = getattr(ck, "meta", None) or {}
    found = meta.get("training_machines")
    if isinstance(found, list) and found:
        return found
    return [{"machine": meta.get("machine"), "first_epoch": 1, "last_epoch": int(ck.epoch), "recorded": False}]


def add_training_machine(machines: list[dict], first_epoch: int, last_epoch: int) -> list[dict]:
    """`machines` (the epochs trained before this run) with this machine for epochs first..last; one entry per
    stretch of epochs on one machine."""
    here = machine()
    out = [dict(m) for m in machines if int(m["first_epoch"]) < first_epoch]
    if out:
        out[-1]["last_epoch"] = min(int(out[-1]["last_epoch"]), first_epoch - 1)
    if out and out[-1]["machine"] == here and out[-1].get("recorded", True):
        out[-1]["last_epoch"] = last_epoch
    else:
        out.append({"machine": here, "first_epoch": first_epoch, "last_epoch": last_epoch, "recorded": True})
    return out


def training_provenance(ck: Checkpoint) -> dict:
    """What a table made from a checkpoint records of its training (beside its own `machine`, the deploying one):
    the machines it was trained on and the SHA-256 of its model file."""
    return {"training_machines": training_machines(ck), "checkpoint_sha256": getattr(ck, "sha256", None)}


@dataclass
class Checkpoint:
    cfg: RunConfig
    policy: Method
    obs_norm: Normalizer
    act_norm: Normalizer
    epoch: int
    meta: dict
    sha256: str | None = None  # of the model file it was loaded from


def _norm_to_json(n: Normalizer) -> dict:
    return {"mean": n.mean.tolist(), "std": n.std.tolist()}


def _norm_from_json(d: dict) -> Normalizer:
    return Normalizer(np.asarray(d["mean"], dtype=np.float64), np.asarray(d["std"], dtype=np.float64))


def model_path(path: Path) -> Path:
    return path / MODEL_FILE if path.is_dir() else path


def new_run_id(cfg: RunConfig) -> str:
    """The identity of a run created now: its config and the creation instant, hashed (no random draw)."""
    created = f"{time.time_ns()}-{os.getpid()}"
    return hashlib.sha256(json.dumps({"config": cfg.to_dict(), "created": created}, sort_keys=True).encode()
                          ).hexdigest()[:32]


@contextlib.contextmanager
def run_lock(out_dir: Path):
    """Hold an exclusive flock on the run folder itself while a run writes it.

    A second run on the same folder is a one-line CheckpointError; the kernel drops the lock
    when its process dies, so a killed run never blocks the next one.
    """
    import fcntl

    fd = os.open(out_dir, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise CheckpointError(f"{out_dir} is in use by another slfm train; wait for it or choose another --out"
                                  ) from None
        yield
    finally:
        os.close(fd)  # closing the descriptor releases the lock


def _cpu_tensors(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().contiguous() for k, v in state.items()}


def save(out_dir: Path, policy: Method, cfg: RunConfig, obs_norm: Normalizer, act_norm: Normalizer,
         epoch: int, optimizer: torch.optim.Optimizer | None = None, extra: dict | None = None,
         log: pd.DataFrame | None = None, run_id: str | None = None,
         trained_weights: dict[str, torch.Tensor] | None = None) -> Path:
    """Write the model (and the optimizer state and the training log, when given) as one unit.

    A file of the three that this write does not include is removed with the commit, so the
    folder never pairs the new weights with an older train state or log. All three carry
    `run_id` (a new identity when None). `policy` holds the weights deployed; when they are a
    moving average, `trained_weights` (the optimizer's own) go into the train state beside the
    optimizer, so a resumed run continues from them.
    """
    from safetensors.torch import save_file

    run_id = run_id or new_run_id(cfg)
    meta = {"config": cfg.to_dict(), "task": cfg.task, "method": cfg.method, "epoch": epoch,
            "obs_norm": _norm_to_json(obs_norm), "act_norm": _norm_to_json(act_norm),
            "obs_dim": policy.obs_dim, "act_dim": policy.act_dim, **stamp(), **(extra or {}), "run_id": run_id}
    tensors = _cpu_tensors(policy.state_dict())
    out_dir.mkdir(parents=True, exist_ok=True)
    recover(out_dir)  # a write interrupted earlier is finished (or discarded) first
    pending = out_dir / PENDING_DIR
    try:
        pending.mkdir()
        save_file(tensors, str(pending / MODEL_FILE), metadata={"slfm": json.dumps(meta, sort_keys=True)})
        if optimizer is not None:
            state = {"optimizer": optimizer.state_dict(), "epoch": epoch, "run_id": run_id}
            if trained_weights is not None:
                state["trained_weights"] = _cpu_tensors(trained_weights)
            torch.save(state, pending / TRAIN_STATE_FILE)
        if log is not None:
            write_table(log, pending / LOG_FILE, "train_log", cfg.to_dict(), {"run_id": run_id})
        for name in _MOVE_ORDER:
            if (pending / name).exists():
                _fsync(pending / name)
            else:  # an empty marker: this checkpoint has no such file, remove an older one
                (pending / f"{name}.absent").touch()
        _fsync(pending)
    except BaseException:
        shutil.rmtree(pending, ignore_errors=True)
        raise
    os.replace(pending, out_dir / COMMIT_DIR)  # the commit point
    _fsync(out_dir)
    recover(out_dir)
    return out_dir / MODEL_FILE


def recover(out_dir: Path) -> None:
    """Finish a checkpoint write that was interrupted: roll a committed one forward, drop a pending one.

    Idempotent, and itself safe to interrupt at any point (a later call finishes the job).
    """
    out_dir = Path(out_dir)
    commit = out_dir / COMMIT_DIR
    if commit.is_dir():
        for name in _MOVE_ORDER:
            if (commit / name).exists():
                os.replace(commit / name, out_dir / name)
            elif (commit / f"{name}.absent").exists():
                (out_dir / name).unlink(missing_ok=True)
                (commit / f"{name}.absent").unlink()
        _fsync(out_dir)
        shutil.rmtree(commit)
    pending = out_dir / PENDING_DIR
    if pending.exists():
        shutil.rmtree(pending)


def _fsync(path: Path) -> None:
    """Flush a file or a folder (its entries) to disk, where the platform allows it."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


MAX_DIM = 4096  # obs_dim / act_dim bound of a checkpoint's metadata (Avoiding: 12 and 8)


def _first_line(exc: Exception) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _int_field(meta: dict, key: str, low: int, high: int) -> str | None:
    value = meta[key]
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        return f"{key} is {value!r}, not an integer in [{low}, {high}]"
    return None


def _norm_problem(d, key: str, dim: int) -> str | None:
    if not isinstance(d, dict) or not isinstance(d.get("mean"), list) or not isinstance(d.get("std"), list):
        return f"{key} is not a dict of 'mean' and 'std' lists"
    for part in ("mean", "std"):
        values = d[part]
        if len(values) != dim:
            return f"{key}.{part} has {len(values)} values for {dim} dimensions"
        if not all(isinstance(v, int | float) and not isinstance(v, bool) and np.isfinite(v) for v in values):
            return f"{key}.{part} holds a value that is not a finite number"
    if not all(v > 0 for v in d["std"]):
        return f"{key}.std holds a value that is not > 0"
    return None


def _meta_problem(meta) -> str | None:
    """Why a checkpoint's decoded metadata is not of the structure `save` writes, or None."""
    if not isinstance(meta, dict):
        return f"a {type(meta).__name__}, not a dict"
    missing = [k for k in ("config", "task", "method", "epoch", "obs_norm", "act_norm", "obs_dim", "act_dim")
               if k not in meta]
    if missing:
        return f"no {', '.join(repr(k) for k in missing)} entry"
    if not isinstance(meta["config"], dict):
        return f"config is a {type(meta['config']).__name__}, not a dict"
    for key in ("task", "method"):
        if not isinstance(meta[key], str):
            return f"{key} is {meta[key]!r}, not a string"
    if not isinstance(meta.get("run_id", ""), str):
        return f"run_id is {meta['run_id']!r}, not a string"
    for key, low, high in (("epoch", 0, 10**12), ("obs_dim", 1, MAX_DIM), ("act_dim", 1, MAX_DIM)):
        problem = _int_field(meta, key, low, high)
        if problem:
            return problem
    return (_norm_problem(meta["obs_norm"], "obs_norm", meta["obs_dim"])
            or _norm_problem(meta["act_norm"], "act_norm", meta["act_dim"]))


def _wrong_file(file: Path) -> str | None:
    """Why `file` is a run's other file, not its model (with what to pass instead), or None."""
    if file.name in (TRAIN_STATE_FILE, LOG_FILE):
        what = "training state" if file.name == TRAIN_STATE_FILE else "training log"
        return (f"{file} is the run's {what}, not its model: pass the run folder {file.parent} "
                f"or {file.parent / MODEL_FILE}")
    return None


def _identity_problem(run_dir: Path, run_id: str) -> str | None:
    """Which file beside a model of identity run_id names another run, or None.

    A file that names no run was written before run identities and reads as it is (its epochs are
    still checked by `--resume`). A train state or log that cannot be read is left to `--resume`,
    which refuses it with its own advice; deploying the model does not need either.
    """
    state_file, log_file = run_dir / TRAIN_STATE_FILE, run_dir / LOG_FILE
    try:
        state = load_train_state(run_dir) if state_file.is_file() else None
    except CheckpointError:
        state = None
    if state is not None and state.get("run_id", run_id) != run_id:
        return f"{state_file} belongs to another run than {run_dir / MODEL_FILE} (its run identity differs)"
    try:
        found = read_table_meta(log_file).get("run_id", run_id) if log_file.is_file() else run_id
    except TableError:
        found = run_id
    if found != run_id:
        return f"{log_file} belongs to another run than {run_dir / MODEL_FILE} (its run identity differs)"
    return None


def _shapes_problem(cfg: RunConfig, meta: dict, tensors: dict) -> str | None:
    """How the file's tensors differ from those the config's policy holds, or None.

    The policy is built on torch's meta device (shapes only, no memory), so metadata that claims
    a size the file's weights do not have is refused before anything of that size is allocated.
    """
    with torch.device("meta"):
        expected = {k: tuple(v.shape) for k, v in build_policy(cfg, meta["obs_dim"], meta["act_dim"])
                    .state_dict().items()}
    got = {k: tuple(v.shape) for k, v in tensors.items()}
    missing, unexpected = sorted(expected.keys() - got.keys()), sorted(got.keys() - expected.keys())
    if missing:
        return f"missing tensor {missing[0]}" + (f" and {len(missing) - 1} more" if len(missing) > 1 else "")
    if unexpected:
        return f"unexpected tensor {unexpected[0]}" + (f" and {len(unexpected) - 1} more" if len(unexpected) > 1
                                                     else "")
    for k in sorted(expected):
        if expected[k] != got[k]:
            return f"tensor {k} has shape {list(got[k])}, the config needs {list(expected[k])}"
    return None


def load(path: Path, expect_task: str | None = None) -> Checkpoint:
    """The checkpoint at path (a run folder or its model file).

    Anything that is not an slfm checkpoint of the structure `save` writes (truncated, foreign,
    metadata of another shape or with impossible values, weights that do not fit the config) is
    a one-line CheckpointError, raised before the policy is built.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from .config import ConfigError

    file = model_path(Path(path))
    if not file.exists():
        raise CheckpointError(f"checkpoint not found: {file}")
    if not file.is_file():
        raise CheckpointError(f"checkpoint {file} is not a regular file")
    wrong = _wrong_file(file)
    if wrong:
        raise CheckpointError(wrong)
    try:
        from safetensors import safe_open

        with safe_open(str(file), framework="pt") as fh:
            raw = (fh.metadata() or {}).get("slfm")
        tensors = load_file(str(file))
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        sibling = file.parent / MODEL_FILE
        hint = f"; did you mean {sibling}?" if file.name != MODEL_FILE and sibling.is_file() else ""
        raise CheckpointError(f"checkpoint {file} is truncated or corrupt ({exc}){hint}") from None
    if raw is None:
        raise CheckpointError(f"{file} is not an slfm checkpoint (no slfm metadata)")
    try:
        meta = json.loads(raw)
    except (json.JSONDecodeError, RecursionError):
        raise CheckpointError(f"{file} has corrupt slfm metadata") from None
    problem = _meta_problem(meta)
    if problem:
        raise CheckpointError(f"{file} has corrupt slfm metadata ({problem})")
    try:
        cfg = from_dict(meta["config"])
    except (ConfigError, KeyError, TypeError, ValueError, AttributeError) as exc:
        raise CheckpointError(f"{file} has an invalid config in its metadata ({_first_line(exc)})") from None
    if (cfg.task, cfg.method) != (meta["task"], meta["method"]):
        raise CheckpointError(f"{file} has corrupt slfm metadata (task/method {meta['task']}/{meta['method']} "
                              f"differ from its config's {cfg.task}/{cfg.method})")
    if expect_task is not None and meta["task"] != expect_task:
        raise CheckpointError(f"checkpoint {file} was trained on task '{meta['task']}', not '{expect_task}'")
    if "run_id" in meta and file.name == MODEL_FILE:  # checkpoints written before run identities read as they are
        problem = _identity_problem(file.parent, meta["run_id"])
        if problem:
            raise RunIdentityError(problem)
    try:
        checked_method(cfg.method)  # before the meta-device build below: a plugin's first use is probed on the CPU
    except MethodError as exc:
        raise CheckpointError(f"checkpoint {file}: {exc}") from None
    try:
        problem = _shapes_problem(cfg, meta, tensors)
    except (RuntimeError, ValueError, TypeError) as exc:
        problem = _first_line(exc)
    if problem:
        raise CheckpointError(f"checkpoint {file} does not match its config: {problem}")
    bad = sorted(name for name, t in tensors.items()
                 if (t.is_floating_point() or t.is_complex()) and not bool(torch.isfinite(t).all()))
    if bad:
        raise CheckpointError(f"checkpoint {file} has non-finite weights (nan or inf in {', '.join(bad[:3])}"
                              f"{', ...' if len(bad) > 3 else ''})")
    try:
        policy = build_policy(cfg, meta["obs_dim"], meta["act_dim"])
        policy.load_state_dict(tensors)
    except (RuntimeError, ValueError, TypeError) as exc:
        raise CheckpointError(f"checkpoint {file} does not match its config: {_first_line(exc)}") from None
    policy.eval()
    return Checkpoint(cfg=cfg, policy=policy, obs_norm=_norm_from_json(meta["obs_norm"]),
                      act_norm=_norm_from_json(meta["act_norm"]), epoch=int(meta["epoch"]), meta=meta,
                      sha256=hashlib.sha256(file.read_bytes()).hexdigest())


def load_train_state(out_dir: Path) -> dict | None:
    """The optimizer state and epoch in `out_dir/train_state.pt`, or None when there is none.

    Loaded with `torch.load(weights_only=True)`; a file that is refused, truncated or not of
    the expected structure (a dict with an `optimizer` state dict and an integer `epoch`) is a
    one-line CheckpointError.
    """
    path = Path(out_dir) / TRAIN_STATE_FILE
    if not path.exists() and not path.is_symlink():
        return None
    if not path.is_file():
        raise CheckpointError(f"training state {path} is not a regular file")
    try:
        state = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as exc:  # noqa: BLE001 - any failure here means a file we cannot trust
        raise CheckpointError(f"training state {path} {_load_failure(exc)}") from None
    problem = _train_state_problem(state)
    if problem:
        raise CheckpointError(f"training state {path} is not an slfm training state ({problem})")
    return state


def _load_failure(exc: Exception) -> str:
    """One line on why torch.load refused a file, without torch's advice to load it unsafely."""
    text = str(exc)
    found = re.search(r"\bGLOBAL ([\w.]+)", text)
    if found:
        return f"was refused: it names the global {found.group(1)}, which no training state holds"
    if "weights_only" in text or "Weights only load failed" in text:
        return "was refused by the safe loader (it holds objects a training state never holds)"
    first = text.strip().splitlines()[0] if text.strip() else type(exc).__name__
    return f"is truncated or corrupt ({first[:200]})"


def _train_state_problem(state) -> str | None:
    if not isinstance(state, dict):
        return f"a {type(state).__name__}, not a dict"
    missing = [k for k in ("optimizer", "epoch") if k not in state]
    if missing:
        return f"no {' or '.join(repr(k) for k in missing)} entry"
    epoch = state["epoch"]
    if isinstance(epoch, bool) or not isinstance(epoch, int) or epoch < 0:
        return f"epoch is {epoch!r}, not a non-negative integer"
    if not isinstance(state.get("run_id", ""), str):
        return f"run_id is {state['run_id']!r}, not a string"
    weights = state.get("trained_weights", {})
    if not isinstance(weights, dict) or not all(isinstance(v, torch.Tensor) for v in weights.values()):
        return "trained_weights is not a dict of tensors"
    opt = state["optimizer"]
    if not isinstance(opt, dict) or not isinstance(opt.get("state"), dict) \
            or not isinstance(opt.get("param_groups"), list):
        return "optimizer is not an optimizer state dict with 'state' and 'param_groups'"
    for group in opt["param_groups"]:
        if not isinstance(group, dict) or not isinstance(group.get("params"), list):
            return "an optimizer parameter group without a 'params' list"
    for key, value in opt["state"].items():
        if not isinstance(value, dict) or not all(isinstance(v, torch.Tensor | float | int) for v in value.values()):
            return f"optimizer state of parameter {key!r} is not a dict of tensors"
    return None


MAX_SAMPLER_STEPS = 1000  # as model.n_steps allows


def with_sampler_steps(ck: Checkpoint, n_steps: int) -> Checkpoint:
    """The same weights sampled with `n_steps` integration (Euler) or denoising steps: a deployment setting,
    no retraining. The returned config records the steps, so tables written with it say what was run."""
    import dataclasses

    from .config import ConfigError

    if not 1 <= n_steps <= MAX_SAMPLER_STEPS:
        raise ConfigError(f"--steps must lie in [1, {MAX_SAMPLER_STEPS}], got {n_steps}")
    if n_steps == ck.cfg.model.n_steps:
        return ck
    cfg = dataclasses.replace(ck.cfg, model=dataclasses.replace(ck.cfg.model, n_steps=n_steps))
    policy = build_policy(cfg, ck.meta["obs_dim"], ck.meta["act_dim"])
    policy.load_state_dict(ck.policy.state_dict())
    policy.eval()
    return dataclasses.replace(ck, cfg=cfg, policy=policy)
