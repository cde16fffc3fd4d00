"""Training loop: AdamW over the policy's loss, periodic checkpoints, resumable."""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from . import checkpoint, rng
from .config import RunConfig
from .data import Dataset, Normalizer
from .method_contract import TrainDraws
from .methods import build_policy
from .tables import TableError, read_table
from .threads import use_threads

LOG_FILE = checkpoint.LOG_FILE


class TrainingError(RuntimeError):
    """Training cannot go on (non-finite loss, incompatible resume)."""


@dataclass
class TrainResult:
    out_dir: Path
    epochs: int  # the epoch the run folder's checkpoint ends at
    seconds: float
    final: dict[str, float]
    trained: int = 0  # epochs this call trained (0: a resumed run that was already finished)


def step_draws(cfg: RunConfig, step: int, batch: int, n_handles: int, act_dim: int) -> TrainDraws:
    """The noise, times and handle uniforms of one optimisation step, keyed by (seed, step)."""
    rows = np.arange(batch)
    eps = rng.normal(cfg.seed, rows, step, "train/source_noise", n_handles * act_dim)
    t = rng.uniform(cfg.seed, rows, step, "train/time", n_handles)
    u = rng.uniform(cfg.seed, rows, step, "train/handle", 1)[:, 0]
    return TrainDraws(eps=torch.from_numpy(eps.reshape(batch, n_handles, act_dim)).float(),
                      t=torch.from_numpy(t).float(), handle_u=torch.from_numpy(u).float())


def epoch_order(cfg: RunConfig, epoch: int, n: int) -> np.ndarray:
    return np.argsort(rng.uniform(cfg.seed, np.arange(n), epoch, "train/shuffle", 1)[:, 0], kind="stable")


def ema_decay_at(update: int, cap: float) -> float:
    """The moving average's decay at optimizer update `update` (0-based), as Diffusion Policy's EMAModel
    sets it (inv_gamma 1, power 0.75, no delay): 0 for the first two updates (a copy), then 1 - update^-0.75,
    capped at `cap`."""
    if update <= 1:
        return 0.0
    return min(cap, 1.0 - update ** -0.75)


@torch.no_grad()
def update_average(average: torch.nn.Module, policy: torch.nn.Module, decay: float) -> None:
    for a, p in zip(average.parameters(), policy.parameters(), strict=True):
        a.mul_(decay).add_(p, alpha=1.0 - decay)
    for a, b in zip(average.buffers(), policy.buffers(), strict=True):
        a.copy_(b)


def train(cfg: RunConfig, data: Dataset, out_dir: Path, resume: bool = False, progress: bool = True,
          obs_dim: int | None = None) -> TrainResult:
    if not np.isfinite(data.obs).all() or not np.isfinite(data.actions).all():
        raise TrainingError("training data contains NaN or infinite values")
    tc = cfg.train
    device = torch.device(tc.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise TrainingError("--device cuda requested but no CUDA device is available")
    obs_norm = Normalizer.fit(data.obs, cfg.data.normalize_obs)
    act_norm = Normalizer.fit(data.actions, cfg.data.normalize_actions)
    obs = torch.from_numpy(obs_norm.encode(data.obs)).float().to(device)
    act = torch.from_numpy(act_norm.encode(data.actions)).float().to(device)
    labels = torch.from_numpy(data.labels).to(device) if data.labels is not None else None
    policy = build_policy(cfg, obs.shape[1], act.shape[1])  # weights from the run seed (never the global generator)
    use_threads(tc.threads, policy)
    policy.fit_source(act, cfg.seed)
    policy.to(device)
    optimizer = torch.optim.AdamW(policy.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    # one run writes a folder at a time: a second one would interleave its checkpoints with ours
    with checkpoint.run_lock(out_dir):
        # the deployed weights: the policy itself, or a moving average of it (train.ema_decay > 0)
        average = copy.deepcopy(policy) if tc.ema_decay > 0 else None
        machines: list[dict] = []
        if resume:
            start_epoch, log_rows, run_id, machines = _resume_state(cfg, out_dir, policy, optimizer, average)
        elif (out_dir / checkpoint.MODEL_FILE).exists():
            raise TrainingError(f"{out_dir} already holds a checkpoint; pass --resume to continue it or choose "
                                f"another --out")
        else:
            start_epoch, log_rows, run_id = 0, [], checkpoint.new_run_id(cfg)
        return _train_epochs(cfg, policy, optimizer, obs, act, labels, obs_norm, act_norm, out_dir, device,
                             start_epoch, log_rows, run_id, progress, average, machines)


def _train_epochs(cfg: RunConfig, policy, optimizer, obs, act, labels, obs_norm, act_norm, out_dir: Path, device,
                  start_epoch: int, log_rows: list[dict], run_id: str, progress: bool,
                  average: torch.nn.Module | None, machines: list[dict]) -> TrainResult:
    tc = cfg.train
    n = len(obs)
    batch = min(tc.batch_size, n)
    steps_per_epoch = math.ceil(n / batch)
    t0 = time.perf_counter()
    parts_mean: dict[str, float] = {}
    bar = _progress(progress)
    with bar:
        task_id = bar.add_task(f"{cfg.method} on {cfg.task}", total=tc.epochs, completed=start_epoch, info="")
        for epoch in range(start_epoch, tc.epochs):
            order = torch.from_numpy(epoch_order(cfg, epoch, n)).to(device)
            sums: dict[str, float] = {}
            for i in range(steps_per_epoch):
                idx = order[i * batch : (i + 1) * batch]
                step = epoch * steps_per_epoch + i
                draws = step_draws(cfg, step, idx.shape[0], policy.n_handles, act.shape[1])
                draws = TrainDraws(eps=draws.eps.to(device), t=draws.t.to(device),
                                   handle_u=draws.handle_u.to(device))
                out = policy.loss(obs[idx], act[idx], draws, labels[idx] if labels is not None else None)
                if not torch.isfinite(out.total):
                    raise TrainingError(f"loss became non-finite at epoch {epoch + 1}")
                optimizer.zero_grad(set_to_none=True)
                out.total.backward()
                if tc.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(policy.parameters(), tc.grad_clip)
                optimizer.step()
                if average is not None:
                    update_average(average, policy, ema_decay_at(step, tc.ema_decay))
                for k, v in out.parts.items():
                    sums[k] = sums.get(k, 0.0) + float(v.detach())
            parts_mean = {k: v / steps_per_epoch for k, v in sums.items()}
            log_rows.append({"epoch": epoch + 1, **parts_mean})
            info = " ".join(f"{k}={v:.3f}" for k, v in parts_mean.items())
            bar.update(task_id, advance=1, info=info)
            last = epoch + 1 == tc.epochs
            if last or (epoch + 1) % tc.checkpoint_every == 0:
                deployed = policy if average is None else average
                policy.cpu()
                deployed.cpu()
                # weights, optimizer state and log are written as one unit (see checkpoint.save)
                trained_on = checkpoint.add_training_machine(machines, start_epoch + 1, epoch + 1)
                checkpoint.save(out_dir, deployed, cfg, obs_norm, act_norm, epoch + 1, optimizer,
                                extra={"training_machines": trained_on}, log=pd.DataFrame(log_rows), run_id=run_id,
                                trained_weights=None if average is None else policy.state_dict())
                policy.to(device)
                deployed.to(device)
    return TrainResult(out_dir=out_dir, epochs=max(tc.epochs, start_epoch), seconds=time.perf_counter() - t0,
                       final=parts_mean, trained=max(tc.epochs - start_epoch, 0))


def _resume_state(cfg: RunConfig, out_dir: Path, policy, optimizer, average=None
                  ) -> tuple[int, list[dict], str, list[dict]]:
    """Load the checkpoint in out_dir into policy and optimizer (and the moving average, when the run
    keeps one: the checkpoint's weights are then the average, the train state holds the policy's);
    the epoch it ends, its log rows, its run identity and the machines that trained its epochs.

    A folder without a checkpoint starts fresh (epoch 0, a new identity). A folder with weights
    but no usable train state, whose log does not cover the checkpoint's epochs, whose files
    name different runs, or that already holds more epochs than asked for, is refused:
    continuing it could not reproduce an uninterrupted run, and retraining would overwrite a
    finished model.
    """
    out_dir = Path(out_dir)
    if out_dir.is_dir():
        checkpoint.recover(out_dir)  # finish (or discard) a checkpoint write that was killed
    model = out_dir / checkpoint.MODEL_FILE
    state_file = out_dir / checkpoint.TRAIN_STATE_FILE
    fix = (f"to train this run again from scratch remove {out_dir} or choose another --out; "
           f"to keep its model as it is, just deploy it")
    try:
        state = checkpoint.load_train_state(out_dir)
    except checkpoint.CheckpointError as exc:
        if not model.exists():
            raise
        raise TrainingError(f"--resume: {out_dir} holds {checkpoint.MODEL_FILE} but no usable "
                            f"{checkpoint.TRAIN_STATE_FILE} ({exc}); {fix}") from None
    if state is None:
        if model.exists() or model.is_symlink():
            raise TrainingError(f"--resume: {out_dir} holds {checkpoint.MODEL_FILE} but no "
                                f"{checkpoint.TRAIN_STATE_FILE}, so the run cannot be continued; {fix}")
        return 0, [], checkpoint.new_run_id(cfg), []  # nothing to continue: a fresh run
    if not model.exists():
        raise TrainingError(f"--resume: {out_dir} holds {state_file.name} but no {checkpoint.MODEL_FILE}; "
                            f"delete {state_file} to train this run from scratch")
    try:
        ck = checkpoint.load(out_dir, expect_task=cfg.task)
    except checkpoint.RunIdentityError as exc:  # a train state or log copied in from another run
        raise TrainingError(f"--resume: {exc}, so the run cannot be continued; {fix}") from None
    if replace(ck.cfg, train=cfg.train) != cfg or ck.cfg.train.batch_size != cfg.train.batch_size:
        raise TrainingError(f"--resume: the checkpoint in {out_dir} was made with a different config")
    if ck.cfg.train.ema_decay != cfg.train.ema_decay:
        raise TrainingError(f"--resume: the checkpoint in {out_dir} was trained with train.ema_decay="
                            f"{ck.cfg.train.ema_decay:g}, not {cfg.train.ema_decay:g}; the moving average cannot "
                            "change mid-run")
    start_epoch = int(state["epoch"])
    if start_epoch != ck.epoch:
        raise TrainingError(f"--resume: {out_dir} holds weights of epoch {ck.epoch} but optimizer "
                            f"state of epoch {start_epoch}")
    if start_epoch > cfg.train.epochs:
        raise TrainingError(f"--resume: {out_dir} already holds {start_epoch} epochs, more than the "
                            f"{cfg.train.epochs} asked for; nothing trained (a run is never cut back): ask for "
                            f"--epochs {start_epoch} or more, or choose another --out")
    if average is None:
        policy.load_state_dict(ck.policy.state_dict())
    else:
        if "trained_weights" not in state:
            raise TrainingError(f"--resume: {state_file} holds no trained weights beside the moving average in "
                                f"{checkpoint.MODEL_FILE}, so the run cannot be continued; {fix}")
        average.load_state_dict(ck.policy.state_dict())
        try:
            policy.load_state_dict(state["trained_weights"])
        except RuntimeError:
            raise TrainingError(f"--resume: the trained weights in {state_file} do not fit the model; {fix}") from None
    try:
        optimizer.load_state_dict(state["optimizer"])
    except (ValueError, KeyError, TypeError, RuntimeError) as exc:
        raise TrainingError(f"--resume: the optimizer state in {state_file} does not fit the model "
                            f"({str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__}); "
                            f"{fix}") from None
    log_rows: list[dict] = []
    log_file = out_dir / LOG_FILE
    if start_epoch > 0:
        try:
            log_rows = read_table(log_file)[0].to_dict("records")[:start_epoch] if log_file.exists() else []
        except TableError as exc:
            raise TrainingError(f"--resume: {exc}".splitlines()[0] + f"; {fix}") from None
        epochs = [int(r.get("epoch", -1)) for r in log_rows]
        if epochs != list(range(1, start_epoch + 1)):
            raise TrainingError(f"--resume: {log_file} does not hold the log of epochs 1-{start_epoch} of the "
                                f"checkpoint (its write was interrupted), so the log cannot be continued; {fix}")
    return (start_epoch, log_rows, ck.meta.get("run_id") or checkpoint.new_run_id(cfg),
            checkpoint.training_machines(ck))


def _progress(enabled: bool):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), TextColumn("{task.fields[info]}"), disable=not enabled)
