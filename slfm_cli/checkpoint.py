"""Checkpoints: safetensors weights plus JSON metadata; nothing is unpickled.

`model.safetensors` holds the policy's tensors and, in its string metadata, the run
config, the normaliser, task, method, commit and versions. `train_state.pt` (optimizer
moments and the epoch) is loaded with `torch.load(weights_only=True)` for --resume.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .config import RunConfig, from_dict
from .data import Normalizer
from .policy import FlowPolicy, build_policy
from .provenance import stamp
from .tables import atomic_path

MODEL_FILE = "model.safetensors"
TRAIN_STATE_FILE = "train_state.pt"


class CheckpointError(ValueError):
    """A checkpoint that is missing, truncated, corrupt or for another task."""


@dataclass
class Checkpoint:
    cfg: RunConfig
    policy: FlowPolicy
    obs_norm: Normalizer
    act_norm: Normalizer
    epoch: int
    meta: dict


def _norm_to_json(n: Normalizer) -> dict:
    return {"mean": n.mean.tolist(), "std": n.std.tolist()}


def _norm_from_json(d: dict) -> Normalizer:
    return Normalizer(np.asarray(d["mean"], dtype=np.float64), np.asarray(d["std"], dtype=np.float64))


def model_path(path: Path) -> Path:
    return path / MODEL_FILE if path.is_dir() else path


def save(out_dir: Path, policy: FlowPolicy, cfg: RunConfig, obs_norm: Normalizer, act_norm: Normalizer,
         epoch: int, optimizer: torch.optim.Optimizer | None = None, extra: dict | None = None) -> Path:
    from safetensors.torch import save_file

    meta = {"config": cfg.to_dict(), "task": cfg.task, "method": cfg.method, "epoch": epoch,
            "obs_norm": _norm_to_json(obs_norm), "act_norm": _norm_to_json(act_norm),
            "obs_dim": policy.obs_dim, "act_dim": policy.act_dim, **stamp(), **(extra or {})}
    tensors = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / MODEL_FILE
    tmp = atomic_path(target)
    state_tmp = atomic_path(out_dir / TRAIN_STATE_FILE) if optimizer is not None else None
    try:
        # both files are complete before either is replaced; the model goes first, and a
        # resume only trusts a train state whose epoch matches the model's
        save_file(tensors, str(tmp), metadata={"slfm": json.dumps(meta, sort_keys=True)})
        if state_tmp is not None:
            torch.save({"optimizer": optimizer.state_dict(), "epoch": epoch}, state_tmp)
        os.replace(tmp, target)
        if state_tmp is not None:
            os.replace(state_tmp, out_dir / TRAIN_STATE_FILE)
    finally:
        tmp.unlink(missing_ok=True)
        if state_tmp is not None:
            state_tmp.unlink(missing_ok=True)
    return target


def load(path: Path, expect_task: str | None = None) -> Checkpoint:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    file = model_path(Path(path))
    if not file.exists():
        raise CheckpointError(f"checkpoint not found: {file}")
    try:
        from safetensors import safe_open

        with safe_open(str(file), framework="pt") as fh:
            raw = (fh.metadata() or {}).get("slfm")
        tensors = load_file(str(file))
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"checkpoint {file} is truncated or corrupt ({exc})") from None
    if raw is None:
        raise CheckpointError(f"{file} is not an slfm checkpoint (no slfm metadata)")
    try:
        meta = json.loads(raw)
    except json.JSONDecodeError:
        raise CheckpointError(f"{file} has corrupt slfm metadata") from None
    if expect_task is not None and meta["task"] != expect_task:
        raise CheckpointError(f"checkpoint {file} was trained on task '{meta['task']}', not '{expect_task}'")
    cfg = from_dict(meta["config"])
    policy = build_policy(cfg, meta["obs_dim"], meta["act_dim"])
    try:
        policy.load_state_dict(tensors)
    except RuntimeError as exc:
        raise CheckpointError(f"checkpoint {file} does not match its config: {exc}".splitlines()[0]) from None
    policy.eval()
    return Checkpoint(cfg=cfg, policy=policy, obs_norm=_norm_from_json(meta["obs_norm"]),
                      act_norm=_norm_from_json(meta["act_norm"]), epoch=int(meta["epoch"]), meta=meta)


def load_train_state(out_dir: Path) -> dict | None:
    path = out_dir / TRAIN_STATE_FILE
    if not path.exists():
        return None
    try:
        return torch.load(path, weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any failure here means a corrupt file
        raise CheckpointError(f"training state {path} is corrupt ({exc})") from None
