"""Training step time vs the bare forward+backward of the same networks at the same batch.

The harness step = batch indexing + stream draws + loss + backward + clip + AdamW; the
bare step = loss forward + backward on fixed tensors. Their ratio is the harness overhead.
Run: python -m benchmarks.bench_train [--task avoiding|pusht] [--preset cpu] [--method slfm] [--steps 60] [--warmup 5]
     [--data scripted] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from slfm_cli.core import config
from slfm_cli.core.data import Normalizer
from slfm_cli.core.methods import build_policy
from slfm_cli.core.train import epoch_order, step_draws
from tasks.registry import get_task


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--task", default="avoiding", choices=["crossing", "avoiding", "pusht"])
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--method", default="slfm")
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--data", default="real", choices=["real", "scripted"])
    parser.add_argument("--estimator", default=None, choices=[None, "full", "sampled"])
    parser.add_argument("--set", action="append", default=[], help="a config override KEY=VALUE (repeatable)")
    args = parser.parse_args()
    task = get_task(args.task)
    overrides = config.parse_sets(args.set)
    if args.task != "crossing":  # the crossing diagnostic's data is generated
        overrides.setdefault("data", {})["source"] = args.data
    if args.estimator:
        overrides.setdefault("loss", {})["estimator"] = args.estimator
    cfg = config.build(args.task, args.method, 0, task.defaults(), args.preset, None, overrides)
    if cfg.train.threads:
        torch.set_num_threads(cfg.train.threads)
    ds = task.dataset(cfg, None)
    obs = torch.from_numpy(Normalizer.fit(ds.obs).encode(ds.obs)).float()
    act = torch.from_numpy(Normalizer.fit(ds.actions).encode(ds.actions)).float()
    policy = build_policy(cfg, obs.shape[1], act.shape[1])
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.train.lr)
    batch = cfg.train.batch_size
    order = torch.from_numpy(epoch_order(cfg, 0, len(obs)))

    def harness_step(i: int) -> None:
        idx = order[(i * batch) % (len(obs) - batch):][:batch]
        draws = step_draws(cfg, i, batch, policy.n_handles, act.shape[1])
        out = policy.loss(obs[idx], act[idx], draws)
        opt.zero_grad(set_to_none=True)
        out.total.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.train.grad_clip)
        opt.step()

    fixed_obs, fixed_act = obs[:batch].clone(), act[:batch].clone()
    fixed_draws = step_draws(cfg, 0, batch, policy.n_handles, act.shape[1])

    def bare_step(i: int) -> None:
        out = policy.loss(fixed_obs, fixed_act, fixed_draws)
        policy.zero_grad(set_to_none=True)
        out.total.backward()

    result = {"task": args.task, "preset": args.preset, "method": args.method, "estimator": cfg.loss.estimator,
              "batch": batch, "width": cfg.model.width, "depth": cfg.model.depth, "threads": torch.get_num_threads(),
              "weights": sum(p.numel() for p in policy.parameters())}
    for name, fn in (("bare_fwd_bwd", bare_step), ("harness_step", harness_step)):
        for i in range(args.warmup):
            fn(i)
        t0 = time.perf_counter()
        for i in range(args.steps):
            fn(i)
        result[f"{name}_ms"] = 1000 * (time.perf_counter() - t0) / args.steps
    result["overhead_ratio"] = result["harness_step_ms"] / result["bare_fwd_bwd_ms"]
    result["steps_per_epoch"] = int(np.ceil(len(obs) / batch))
    result["epoch_s"] = result["harness_step_ms"] * result["steps_per_epoch"] / 1000
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
