"""Same-prefix counterfactual protocol on Avoiding.

1. Matched states. Free rollouts of episodes 0, 1, ... (the deployment streams); the
   decision call of an episode is its first policy call whose observed actual y lies in
   the pre-obstacle band and whose handle distribution pi(.|s) has entropy at least
   `entropy_threshold * ln K` (methods without a handle prior use the first call in the
   band). The first `n_states` episodes that have one are the matched states. The search
   advances episodes one policy call at a time and drops an episode once it has ended or
   its actual y has passed the band's upper edge.
2. Replay. Each matched episode is replayed from reset with the same streams up to, not
   including, its decision call; the replayed state equals the original rollout's.
3. Branch. From that state every branch forces its handle (or, for FM, draws its source
   noise from a branch-specific stream) for `window` policy calls, then resumes free
   sampling. Draws are keyed by (seed, episode, call), so outside the window both branches
   of a pair draw identical numbers and the intervention is the only difference. Each
   handle is run once per state for the changed-handle pairs and once more, as a separate
   row, for the same-handle control (the replay check).
4. Label. Route and success of each branch; `future_sep_m` is the mean distance between
   the two branches' actual positions over the control steps after the decision call,
   up to the later branch's end, a finished branch holding its final position.
"""

from __future__ import annotations

import itertools
import json
import math
import re
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from slfm_cli.checkpoint import Checkpoint
from slfm_cli.config import ConfigError
from slfm_cli.tables import read_table, write_table
from tasks.avoiding import AvoidingEnv, route_string

from .rollout import CallLog, Intervention, Rollouts, RolloutState, StepLog

BAND = (-0.30, -0.02)


@dataclass(frozen=True)
class InterveneConfig:
    pairs: tuple[tuple[int, int], ...]
    window: int = 5
    n_states: int = 64
    entropy_threshold: float = 0.5  # fraction of ln K
    candidates: int = 0  # free episodes searched for matched states; 0 = 4 * n_states
    chunk: int = 16  # matched states per resumable part
    seed: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


def parse_pairs(text: str, n_handles: int) -> tuple[tuple[int, int], ...]:
    """'all' -> every unordered pair of distinct handles; '0-1,2-3' -> that list."""
    text = text.strip()
    if text == "all":
        return tuple(itertools.combinations(range(n_handles), 2))
    pairs = []
    for item in text.split(","):
        m = re.fullmatch(r"\s*(\d+)\s*-\s*(\d+)\s*", item)
        if not m:
            raise ConfigError(f"--pairs: cannot read '{item}' (expected 'all' or a list like 0-1,2-3)")
        a, b = int(m.group(1)), int(m.group(2))
        if a >= n_handles or b >= n_handles:
            raise ConfigError(f"--pairs: handle {max(a, b)} does not exist (K = {n_handles})")
        if a == b:
            raise ConfigError(f"--pairs: '{item}' pairs a handle with itself (same-handle controls always run)")
        pairs.append((min(a, b), max(a, b)))
    return tuple(dict.fromkeys(pairs))


def intervention_kind(ck: Checkpoint) -> tuple[str, str]:
    """(changed, control) intervention names for this checkpoint's method."""
    if not ck.policy.has_handles:
        return "noise_resample", "same_noise"
    return ("change_z" if ck.cfg.method == "z-field" else "change_handle"), "same_handle"


def find_matched_states(ck: Checkpoint, cfg: InterveneConfig, physics,
                        timing: dict | None = None) -> pd.DataFrame:
    """Decision calls of free episodes 0..candidates-1; each episode is advanced one policy call
    at a time and dropped as soon as its decision call is found or it can no longer have one
    (it ended, or its actual y passed the band), so the search costs only the prefixes."""
    n_candidates = cfg.candidates or 4 * cfg.n_states
    runner = Rollouts(ck, cfg.seed, AvoidingEnv(n_candidates, physics))
    state = runner.initial(np.arange(n_candidates))
    threshold = cfg.entropy_threshold * math.log(ck.policy.n_handles) if ck.policy.has_handles else -1.0
    found: list[dict] = []
    steps = 0
    while len(state.episode):
        calls = CallLog()
        before = state.env.steps.copy()
        state = runner.run(state, calls_log=calls, stop_at_call=state.calls + 1)
        steps += int((state.env.steps - before).sum())
        made = calls.frame()
        hit = (made.y >= BAND[0]) & (made.y <= BAND[1]) & (made.entropy >= threshold)
        for row in made[hit].itertuples():
            found.append({"episode": row.episode, "decision_call": row.call, "decision_step": row.step,
                          "decision_entropy": row.entropy})
        resolved = set(made[hit].episode)
        y_now = state.history[:, -1, 3]
        keep = [i for i, e in enumerate(state.episode)
                if e not in resolved and not state.env.done[i] and y_now[i] <= BAND[1]]
        state = state.take(np.asarray(keep, dtype=np.int64))
    if timing is not None:
        timing["search_steps"] = steps
    first = pd.DataFrame(found, columns=["episode", "decision_call", "decision_step", "decision_entropy"])
    first = first.sort_values("episode").head(cfg.n_states).reset_index(drop=True)
    first.insert(0, "state_id", np.arange(len(first)))
    return first


def replay_prefix(runner: Rollouts, episodes: np.ndarray, decision_calls: np.ndarray) -> RolloutState:
    """Replay episodes from reset up to (not including) their decision calls."""
    return runner.run(runner.initial(episodes), stop_at_call=decision_calls)


def _separation(pos_a: np.ndarray, pos_b: np.ndarray) -> float:
    n = max(len(pos_a), len(pos_b))
    if n == 0:
        return 0.0
    pad = lambda p: np.concatenate([p, np.repeat(p[-1:], n - len(p), 0)]) if len(p) < n else p  # noqa: E731
    return float(np.linalg.norm(pad(pos_a) - pad(pos_b), axis=1).mean())


def run_chunk(ck: Checkpoint, cfg: InterveneConfig, states: pd.DataFrame, physics,
              runner_timing: dict | None = None) -> pd.DataFrame:
    K = ck.cfg.model.n_handles
    changed, control = intervention_kind(ck)
    runner = Rollouts(ck, cfg.seed, AvoidingEnv(len(states), physics))
    prefix = replay_prefix(runner, states.episode.to_numpy(), states.decision_call.to_numpy())
    # rows per state: K primary branches (one per handle / noise branch), then K controls
    arms = np.concatenate([np.arange(K), np.arange(K)])
    n_arms = len(arms)
    take = np.repeat(np.arange(len(states)), n_arms)
    branches = prefix.take(take)
    arm = np.tile(arms, len(states))
    first_call = np.repeat(states.decision_call.to_numpy(), n_arms)
    if ck.policy.has_handles:
        iv = Intervention(first_call=first_call, window=cfg.window, handle=arm, noise_branch=np.zeros_like(arm))
    else:
        iv = Intervention(first_call=first_call, window=cfg.window, handle=np.full_like(arm, -1),
                          noise_branch=arm + 1)
    steps = StepLog()
    start_steps = branches.env.steps.copy()
    final = runner.run(branches, intervention=iv, steps_log=steps)
    if runner_timing is not None:
        runner_timing["policy_s"] = runner_timing.get("policy_s", 0.0) + runner.policy_s
        runner_timing["env_s"] = runner_timing.get("env_s", 0.0) + runner.env_s
        runner_timing["branch_steps"] = runner_timing.get("branch_steps", 0) + int(
            (final.env.steps - start_steps).sum())
        runner_timing["replay_steps"] = runner_timing.get("replay_steps", 0) + int(prefix.env.steps.sum())
    row_ids = np.concatenate([r[0] for r in steps.rows])
    positions = np.concatenate([r[3] for r in steps.rows])[:, 2:4]
    order = np.argsort(row_ids, kind="stable")
    bounds = np.searchsorted(row_ids[order], np.arange(len(take) + 1))
    traj = [positions[order[bounds[i]:bounds[i + 1]]] for i in range(len(take))]
    routes = [route_string(row) for row in final.env.route_digits]
    out = []
    for s_idx, st in enumerate(states.itertuples()):
        base = s_idx * n_arms
        jobs = [(changed, a, b, base + a, base + b) for a, b in cfg.pairs]
        jobs += [(control, k, k, base + k, base + K + k) for k in range(K)]
        for kind, ha, hb, ra, rb in jobs:
            out.append({"state_id": st.state_id, "episode": st.episode, "decision_call": st.decision_call,
                        "decision_step": st.decision_step, "decision_entropy": st.decision_entropy,
                        "intervention": kind, "handle_a": ha, "handle_b": hb,
                        "route_a": routes[ra], "route_b": routes[rb],
                        "success_a": bool(final.env.success[ra]), "success_b": bool(final.env.success[rb]),
                        "steps_a": int(final.env.steps[ra]), "steps_b": int(final.env.steps[rb]),
                        "future_sep_m": _separation(traj[ra], traj[rb])})
    return pd.DataFrame(out)


def intervene(ck: Checkpoint, cfg: InterveneConfig, out_dir: Path, tag: str, physics, progress: bool = True
              ) -> tuple[Path, dict]:
    """Run the protocol on a backend's physics with resumable parts under out_dir; returns the final
    table's path and timing."""
    import time

    t0 = time.perf_counter()
    parts = out_dir / f".intervene-{tag}"
    parts.mkdir(parents=True, exist_ok=True)
    args = {"intervene": cfg.to_dict(), "checkpoint_config": ck.cfg.to_dict(), "epoch": ck.epoch,
            "backend": physics.name, "l3_radius": physics.l3_radius}
    args_file = parts / "args.json"
    if args_file.exists():
        if json.loads(args_file.read_text()) != json.loads(json.dumps(args)):
            raise ConfigError(f"{parts} holds parts of a run with other arguments; remove it or use another --out")
    else:
        args_file.write_text(json.dumps(args, sort_keys=True))
    timing: dict = {}
    states_file = parts / "states.parquet"
    if states_file.exists():
        states = read_table(states_file)[0]
    else:
        states = find_matched_states(ck, cfg, physics, timing)
        write_table(states, states_file, "intervene_states", ck.cfg.to_dict())
    if len(states) == 0:
        raise ConfigError("no matched decision state found: lower --entropy-threshold or raise --candidates")
    chunks = [states.iloc[i:i + cfg.chunk] for i in range(0, len(states), cfg.chunk)]
    from rich.progress import Progress

    with Progress(disable=not progress) as bar:
        task = bar.add_task("matched states", total=len(states))
        for i, chunk in enumerate(chunks):
            part = parts / f"part-{i:04d}.parquet"
            if not part.exists():
                write_table(run_chunk(ck, cfg, chunk, physics, timing), part, "intervene_part",
                            ck.cfg.to_dict())
            bar.update(task, advance=len(chunk))
    table = pd.concat([read_table(parts / f"part-{i:04d}.parquet")[0] for i in range(len(chunks))],
                      ignore_index=True)
    table.insert(0, "l3_radius", physics.l3_radius)
    table.insert(0, "backend", physics.name)
    table.insert(0, "seed", ck.cfg.seed)
    table.insert(0, "method", ck.cfg.method)
    timing["total_s"] = time.perf_counter() - t0
    target = out_dir / f"avoiding_interventions-{tag}.parquet"
    write_table(table, target, "avoiding_interventions", ck.cfg.to_dict(), {"intervene": cfg.to_dict(),
                                                                            "timing": timing})
    shutil.rmtree(parts)
    return target, timing
