"""Training step time against torch's intra-op threads, on idle cores and beside one other CPU-bound job.

Each point runs `benchmarks.bench_train` in a fresh process with `train.threads=T`; "busy" starts one
other CPU-bound process (a pure-Python loop, one core's worth of work) for the point's duration. The
networks are slfm's: the crossing diagnostic's FM, Avoiding's SL-FM at the paper preset, PushT's SL-FM and
Diffusion Policy's U-Net at width 64 (four million weights; at its own width 256, 66 million, one step
takes over a minute on two cores). What slfm_cli.core.threads chooses is read off this table.
Run: python -m benchmarks.bench_threads [--threads 1,2] [--scale 1] [--only NAME]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

NETWORKS = (  # (name, bench_train arguments, timed steps, warm-up steps)
    ("crossing fm", ["--task", "crossing", "--method", "fm"], 30, 3),
    ("avoiding slfm paper", ["--task", "avoiding", "--method", "slfm", "--preset", "paper"], 30, 3),
    ("pusht slfm cpu", ["--task", "pusht", "--method", "slfm", "--preset", "cpu"], 30, 3),
    ("pusht dp-unet cpu, width 64", ["--task", "pusht", "--method", "dp-unet", "--preset", "cpu", "--set",
                                     "model.width=64"], 3, 1),
)
SPIN = "while True: pass"


def point(args: list[str], threads: int, steps: int, warmup: int, busy: bool) -> dict:
    spinner = subprocess.Popen([sys.executable, "-c", SPIN]) if busy else None
    try:
        out = subprocess.run([sys.executable, "-m", "benchmarks.bench_train", *args, "--data", "scripted",
                              "--set", f"train.threads={threads}", "--steps", str(steps), "--warmup", str(warmup)],
                             check=True, capture_output=True, text=True).stdout
    finally:
        if spinner is not None:
            spinner.kill()
            spinner.wait()
    return json.loads(out[out.index("{"):])


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--threads", default="1,2")
    parser.add_argument("--scale", type=float, default=1.0, help="multiplies every network's timed steps")
    parser.add_argument("--only", default=None, help="one network's name")
    args = parser.parse_args()
    counts = [int(t) for t in args.threads.split(",")]
    print("| network | weights | busy | " + " | ".join(f"{t} thread(s), ms/step" for t in counts) + " |")
    print("|---|---|---|" + "---|" * len(counts))
    for name, net, steps, warmup in NETWORKS:
        if args.only and name != args.only:
            continue
        for busy in (False, True):
            results = [point(net, t, max(1, round(steps * args.scale)), warmup, busy) for t in counts]
            print(f"| {name} | {results[0].get('weights', '')} | {'one other job' if busy else 'idle'} | "
                  + " | ".join(f"{r['harness_step_ms']:.1f}" for r in results) + " |", flush=True)


if __name__ == "__main__":
    main()
