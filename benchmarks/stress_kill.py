"""Kill-and-resume stress test (issue #13; not run in CI).

SIGKILLs `slfm train` and `slfm intervene` at random moments, resumes after every kill
(`train --resume`, the same intervene command), and compares the final result with an
uninterrupted run: model weights, optimizer state and training log (pandas `equals`), and the
intervention table. Prints a JSON summary.

Run: python -m benchmarks.stress_kill --repeats 6 [--seed 0] [--workdir DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SLFM = str(Path(sys.executable).with_name("slfm"))
TRAIN = ["train", "--task", "crossing", "--set", "model.width=16", "--set", "model.depth=1",
         "--set", "train.epochs=30", "--set", "train.checkpoint_every=1", "--set", "data.n_samples=256",
         "--no-progress"]
AVOIDING_CK = ["train", "--task", "avoiding", "--set", "data.source=scripted", "--set", "data.n_demos=24",
               "--set", "env.backend=pointmass", "--set", "model.width=16", "--set", "model.depth=1",
               "--set", "model.head_depth=0", "--set", "model.n_steps=2", "--epochs", "2", "--no-progress"]
INTERVENE = ["intervene", "--states", "8", "--chunk", "2", "--window", "2", "--no-progress"]


def run(args: list[str]) -> float:
    """Run `slfm args` to completion; its wall time. A failure stops the test."""
    t0 = time.perf_counter()
    done = subprocess.run([SLFM, *args], capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"slfm {' '.join(args)} failed ({done.returncode}): {done.stderr.strip()[-500:]}")
    return time.perf_counter() - t0


def run_killed(args: list[str], delay: float) -> tuple[bool, int | None, str]:
    """Start `slfm args`, SIGKILL its process group after `delay` s unless it ended first.

    Returns (killed, exit status when it ended by itself, its stderr tail)."""
    proc = subprocess.Popen([SLFM, *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        proc.wait(timeout=delay)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        proc.stderr.close()
        return True, None, ""
    err = proc.stderr.read()
    proc.stderr.close()
    return False, proc.returncode, err.strip()[-300:]


def same_training(a: Path, b: Path) -> bool:
    import torch

    from slfm_cli.core import checkpoint
    from slfm_cli.core.tables import read_table

    wa, wb = checkpoint.load(a).policy.state_dict(), checkpoint.load(b).policy.state_dict()
    if wa.keys() != wb.keys() or not all(torch.equal(wa[k], wb[k]) for k in wa):
        return False
    sa, sb = checkpoint.load_train_state(a), checkpoint.load_train_state(b)
    if sa["epoch"] != sb["epoch"]:
        return False
    for k, v in sa["optimizer"]["state"].items():
        for name, t in v.items():
            other = sb["optimizer"]["state"][k][name]
            if not (torch.equal(t, other) if isinstance(t, torch.Tensor) else t == other):
                return False
    return read_table(a / checkpoint.LOG_FILE)[0].equals(read_table(b / checkpoint.LOG_FILE)[0])


def same_interventions(a: Path, b: Path) -> bool:
    from slfm_cli.core.tables import read_table

    fa, fb = sorted(a.glob("avoiding_interventions-*.parquet")), sorted(b.glob("avoiding_interventions-*.parquet"))
    if len(fa) != 1 or [p.name for p in fa] != [p.name for p in fb]:
        return False
    leftovers = [p.name for p in b.iterdir() if p.name.startswith(".")]
    return read_table(fa[0])[0].equals(read_table(fb[0])[0]) and not leftovers


def stress(name: str, args_for, reference_s: float, repeats: int, rng: np.random.Generator) -> dict:
    """`repeats` runs of args_for(i), each SIGKILLed after a uniform delay in [0, reference_s]."""
    kills, ended, failures = 0, 0, []
    for i in range(repeats):
        killed, code, err = run_killed(args_for(i), float(rng.uniform(0.0, reference_s)))
        kills += killed
        if not killed:
            ended += 1
            if code != 0:
                failures.append(f"{name} run {i} exited {code}: {err}")
    return {"kills": kills, "ended_before_kill": ended, "failures": failures}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=6, help="kills attempted per command")
    parser.add_argument("--seed", type=int, default=0, help="seed of the kill delays")
    parser.add_argument("--workdir", type=Path, default=None, help="keep the run folders here")
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    with tempfile.TemporaryDirectory(prefix="slfm-stress-") as tmp:
        work = args.workdir or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)

        train_ref_s = run([*TRAIN, "--out", str(work / "train_ref")])
        train = stress("train", lambda i: [*TRAIN, "--out", str(work / "train_kill"), "--resume"], train_ref_s,
                       args.repeats, rng)
        run([*TRAIN, "--out", str(work / "train_kill"), "--resume"])
        train_equal = same_training(work / "train_ref", work / "train_kill")

        run([*AVOIDING_CK, "--out", str(work / "avoiding_ck")])
        ck = ["--checkpoint", str(work / "avoiding_ck")]
        intervene_ref_s = run([*INTERVENE, *ck, "--out", str(work / "int_ref")])
        intervene = stress("intervene", lambda i: [*INTERVENE, *ck, "--out", str(work / "int_kill")],
                           intervene_ref_s, args.repeats, rng)
        run([*INTERVENE, *ck, "--out", str(work / "int_kill")])
        intervene_equal = same_interventions(work / "int_ref", work / "int_kill")

    summary = {"repeats": args.repeats, "kills_delivered": train["kills"] + intervene["kills"],
               "train_kills": train["kills"], "intervene_kills": intervene["kills"],
               "train_equal": train_equal, "intervene_equal": intervene_equal,
               "train_reference_s": round(train_ref_s, 1), "intervene_reference_s": round(intervene_ref_s, 1),
               "failures": train["failures"] + intervene["failures"]}
    print(json.dumps(summary))
    if not (train_equal and intervene_equal) or summary["failures"]:
        sys.exit(1)


if __name__ == "__main__":
    main()
