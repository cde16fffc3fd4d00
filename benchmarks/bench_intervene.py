"""Cost of the same-prefix protocol relative to free deployment of the same number of steps.

ratio = (protocol wall time) / (free-deployment seconds per control step x the protocol's branch
steps). The protocol's time includes the decision-state search, the prefix replays, the branches
and writing the parts.
Run: python -m benchmarks.bench_intervene --checkpoint RUN_DIR [--states 64] [--episodes 480]
     [--decision depth --depths=-0.25,-0.05,0.2 --entropy-threshold 0]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from protocols.deploy import deploy
from protocols.intervene import InterveneConfig, intervene, parse_pairs
from slfm_cli.core import checkpoint
from tasks.avoiding import evaluation_backend, make_physics
from tasks.avoiding_task import AvoidingTask


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--states", type=int, default=64)
    parser.add_argument("--episodes", type=int, default=480)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--chunk", type=int, default=16, help="matched states per part (one batch)")
    parser.add_argument("--decision", default="band")
    parser.add_argument("--depths", default="")
    parser.add_argument("--entropy-threshold", type=float, default=0.5)
    args = parser.parse_args()
    ck = checkpoint.load(args.checkpoint, expect_task="avoiding")
    physics = make_physics(*evaluation_backend(ck.cfg.env.backend, ck.cfg.env.l3_radius), nthread=2)
    task = AvoidingTask()
    evaluation = task.on_physics(physics)
    _, _, free = deploy(ck, task, evaluation, args.seed, args.episodes, progress=False, keep_trajectories=False)
    protocol = task.protocol({"decision": args.decision, "depths": args.depths or None})
    cfg = InterveneConfig(pairs=parse_pairs("all", ck.cfg.model.n_handles), window=5, n_states=args.states,
                          seed=args.seed, entropy_threshold=args.entropy_threshold, chunk=args.chunk,
                          task_options=protocol.options)
    with tempfile.TemporaryDirectory() as tmp:
        _, timing = intervene(ck, task, cfg, protocol, evaluation, Path(tmp), "bench", progress=False)
    physics.close()
    per_step = free["total_s"] / free["env_steps"]
    result = {"backend": physics.name, "decision": args.decision, "depths": args.depths, "chunk": args.chunk,
              "free_episodes": args.episodes, "free_total_s": free["total_s"],
              "free_control_steps": free["env_steps"], "free_s_per_step": per_step,
              **{f"protocol_{k}": v for k, v in timing.items()},
              "free_s_for_branch_steps": per_step * timing["branch_steps"],
              "ratio_protocol_to_free": timing["total_s"] / (per_step * timing["branch_steps"])}
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
