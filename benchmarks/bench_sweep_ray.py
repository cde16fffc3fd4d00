"""What running a sweep on Ray costs: scheduling overhead per job on a local two-node cluster, and the wall
time of a small grid on the local pool against the same grid through Ray on the same cores.

The cluster is tests/ray_cluster.py's (`ray start` head + second node of 1 CPU each, token authentication,
a loopback-only network namespace). Usage: python -m benchmarks.bench_sweep_ray [--seeds 4] [--epochs 20]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from ray_cluster import LoopbackCluster  # noqa: E402

SLFM = [sys.executable, "-c", "from slfm_cli.cli import main; main()"]
OVERHEAD = """
import json, time, ray
ray.init(address="{address}", logging_level="ERROR")
@ray.remote(num_cpus=1)
def noop(i):
    return i
ray.get([noop.remote(i) for i in range(4)])  # workers started
t = time.perf_counter()
for i in range({n}):
    ray.get(noop.remote(i))
sequential = (time.perf_counter() - t) / {n}
t = time.perf_counter()
ray.get([noop.remote(i) for i in range({n})])
parallel = (time.perf_counter() - t) / {n}
print(json.dumps({{"sequential_s": sequential, "parallel_s": parallel}}))
"""


def grid(seeds: int, epochs: int) -> list[str]:
    return ["sweep", "--task", "crossing", "--methods", "fm", "--seeds", ",".join(str(s) for s in range(seeds)),
            "--set", f"train.epochs={epochs}", "--set", "model.width=64", "--set", "data.n_samples=2048",
            "--set", "train.batch_size=256", "--no-report"]


def timed(run) -> float:
    t = time.perf_counter()
    done = run()
    if done.returncode != 0:
        raise SystemExit(f"failed:\n{done.stdout[-2000:]}\n{done.stderr[-2000:]}")
    return time.perf_counter() - t


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--tasks", type=int, default=40, help="no-op tasks for the scheduling overhead")
    args = parser.parse_args()
    root = Path(tempfile.mkdtemp(prefix="slfm-bench-", dir="/tmp"))
    cluster = LoopbackCluster()
    t = time.perf_counter()
    cluster.start()
    out = {"cluster_start_s": time.perf_counter() - t}
    try:
        done = cluster.run([sys.executable, "-c", OVERHEAD.format(address=cluster.address, n=args.tasks)], root, 600)
        out.update(json.loads(done.stdout.strip().splitlines()[-1]))
        cmd = grid(args.seeds, args.epochs)
        local = ["--runs", str(root / "local/runs"), "--results", str(root / "local/res"), "--workers", "2"]
        out["local_pool_s"] = timed(lambda: subprocess.run([*SLFM, *cmd, *local], capture_output=True, text=True))
        out["local_pool_rerun_s"] = timed(lambda: subprocess.run([*SLFM, *cmd, *local], capture_output=True,
                                                                 text=True))
        store = f"file://{root}/store"
        ray_args = ["--runs", f"{store}/runs", "--results", f"{store}/res", "--address", cluster.address]
        out["ray_s"] = timed(lambda: cluster.run([*SLFM, *cmd, *ray_args], root, 1200))
        out["ray_rerun_s"] = timed(lambda: cluster.run([*SLFM, *cmd, *ray_args], root, 1200))
    finally:
        cluster.stop()
    out.update(seeds=args.seeds, epochs=args.epochs)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
