"""The same-prefix counterfactual protocol, for any simulated task (slfm_cli/core/task_contract.py).

1. Matched states. Free rollouts of episodes 0, 1, ... (the deployment streams). A decision rule of the
   task (`Task.protocol`: Avoiding's band and depths, PushT's contact rule, ...) names the decision call
   of an episode: its first policy call, at or after call `min_prefix_calls`, whose handle distribution
   pi(.|s) has entropy at least `entropy_threshold * ln K` (methods without a handle prior skip that
   test, so their rows record threshold 0; the task gives each rule family's default) and at which the
   rule holds on the state just before the call. All rules are searched on the same free episodes. For
   each rule the first `n_states` episodes that have a decision call are its matched states. The
   search advances episodes one policy call at a time and drops an episode once every rule has its call
   or the episode has ended (or can no longer meet a rule).
2. Replay. Each matched episode is replayed from reset with the same streams up to, not
   including, its decision call; the replayed state equals the original rollout's.
3. Branch. From that state every branch forces its handle (or, for FM, draws its source
   noise from a branch-specific stream) for `window` policy calls, then resumes free
   sampling. Draws are keyed by (seed, episode, call), so outside the window both branches
   of a pair draw identical numbers and the intervention is the only difference. Per state
   and handle k, methods with handles run three branches: k with the shared noise (the
   changed-handle pairs compare these across handles), k again with the shared noise (the
   exact control: separation 0), and k with a branch-specific noise stream inside the
   window (`same_handle_new_noise`: how much noise alone changes, with the handle held).
   Methods without handles run K noise branches and their exact controls.
4. Label. The task writes one row per pair (`Task.pair_row`): the outcome and success of each branch,
   how far apart they went after the decision, the distance between the two action chunks the policy
   produced at the decision call itself (how far apart the intervention puts the actions before any
   feedback), and, for the first PATH_STATES states of each rule, each exact control's path.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import re
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from slfm_cli.core.checkpoint import Checkpoint, training_provenance
from slfm_cli.core.config import ConfigError
from slfm_cli.core.tables import BOOL, INT, STR, TableSchema, read_table, write_table
from slfm_cli.core.task_contract import Evaluation, PairContext, ProtocolSetting, Task

from .rollout import CallLog, Intervention, Rollouts, RolloutState, StepLog, per_row

PATH_STATES = 4  # per rule, the first matched states whose exact-control rows keep the branch's path
NOISE_CONTROL = "same_handle_new_noise"


@dataclass(frozen=True)
class InterveneConfig:
    pairs: tuple[tuple[int, int], ...]
    window: int = 5
    n_states: int = 64  # matched states per decision rule
    entropy_threshold: float = 0.0  # fraction of ln K
    candidates: int = 0  # free episodes searched for matched states; 0 = the task's default per state
    chunk: int = 40  # matched states per resumable part
    seed: int = 0
    min_prefix_calls: int = 0
    task_options: dict = field(default_factory=dict)  # what the task's protocol records of its own options

    def to_dict(self) -> dict:
        out = asdict(self)
        return {**{k: v for k, v in out.items() if k != "task_options"}, **out["task_options"]}


def interventions_schema(task: Task) -> TableSchema:
    """The per-pair table (`TASK_interventions`): the matched state, the intervention and both branches' outcome
    and success, and the task's own columns."""
    prefix = task.pair_outcome_prefix or task.outcome_name
    return TableSchema({"method": STR, "seed": INT, "state_id": INT, "intervention": STR, "handle_a": INT,
                        "handle_b": INT, f"{prefix}_a": STR, f"{prefix}_b": STR, "success_a": BOOL, "success_b": BOOL,
                        **task.pair_schema},
                       ("method", "seed", "decision_rule", "state_id", "intervention", "handle_a", "handle_b"))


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
    return ck.policy.change_kind, "same_handle"


def find_matched_states(ck: Checkpoint, cfg: InterveneConfig, protocol: ProtocolSetting, evaluation: Evaluation,
                        timing: dict | None = None) -> pd.DataFrame:
    """Decision calls of free episodes 0..candidates-1 under every rule; each episode is advanced one policy
    call at a time and dropped as soon as every rule has its call or it can no longer have one, so the search
    costs only the prefixes."""
    n_candidates = cfg.candidates or protocol.candidates_per_state * cfg.n_states
    sim = evaluation.make()
    try:
        runner = Rollouts(ck, cfg.seed, sim)
        state = runner.initial(np.arange(n_candidates))
        threshold = cfg.entropy_threshold * math.log(ck.policy.n_handles) if ck.policy.has_handles else -1.0
        rules = protocol.rules
        found: list[dict] = []
        resolved: set[tuple[int, int]] = set()  # (rule index, episode)
        steps = 0
        while len(state.episode):
            before_call = state.take(np.arange(len(state.episode)))  # the rules read the state just before a call
            at = [rule.at(before_call) for rule in rules]
            calls = CallLog()
            before = state.env.steps.copy()
            state = runner.run(state, calls_log=calls, stop_at_call=state.calls + 1)
            steps += int((state.env.steps - before).sum())
            if calls.row:
                rows, call, step = (np.concatenate(x) for x in (calls.row, calls.call, calls.step))
                entropy = np.concatenate(calls.entropy)
                eligible = (entropy >= threshold) & (call >= cfg.min_prefix_calls)
                for r, rule in enumerate(rules):
                    for i in np.flatnonzero(eligible & at[r][rows]):
                        episode = int(before_call.episode[rows[i]])
                        if (r, episode) not in resolved:
                            resolved.add((r, episode))
                            found.append({"decision_rule": rule.label, "decision_depth": rule.depth,
                                          "episode": episode, "decision_call": int(call[i]),
                                          "decision_step": int(step[i]), "decision_entropy": float(entropy[i])})
            possible = [np.ones(len(state.episode), bool) if rule.possible is None else rule.possible(state)
                        for rule in rules]
            live = sim.live()  # the simulator holds the state the run ended in
            keep = [i for i, e in enumerate(state.episode) if live[i] and any(
                (r, int(e)) not in resolved and possible[r][i] for r in range(len(rules)))]
            state = state.take(np.asarray(keep, dtype=np.int64))
    finally:
        sim.close()
    if timing is not None:
        timing["search_steps"] = steps
    columns = ["decision_rule", "decision_depth", "episode", "decision_call", "decision_step", "decision_entropy"]
    table = pd.DataFrame(found, columns=columns)
    order = {rule.label: r for r, rule in enumerate(rules)}
    table = table.assign(_rule=table.decision_rule.map(order)).sort_values(["_rule", "episode"])
    first = table.groupby("_rule", sort=True).head(cfg.n_states).drop(columns="_rule").reset_index(drop=True)
    first["rule_rank"] = first.groupby("decision_rule", sort=False).cumcount()
    first.insert(0, "state_id", np.arange(len(first)))
    return first


def replay_prefix(runner: Rollouts, episodes: np.ndarray, decision_calls: np.ndarray) -> RolloutState:
    """Replay episodes from reset up to (not including) their decision calls."""
    return runner.run(runner.initial(episodes), stop_at_call=decision_calls)


def first_chunks(log: CallLog, first_call: np.ndarray) -> np.ndarray:
    """(rows, chunk * act_dim) the raw action chunk each branch row's policy made at its decision call."""
    rows, calls, actions = (np.concatenate(x) for x in (log.row, log.call, log.action))
    at = calls == first_call[rows]
    out = np.full((len(first_call), actions.shape[1]), np.nan)
    out[rows[at]] = actions[at]
    return out


@dataclass(frozen=True)
class BranchPlan:
    """The branch rows of a chunk of matched states, arms per state: K primary branches (one per
    handle / noise branch), K exact controls and, with handles, K same-handle branches whose noise
    inside the window is their own."""

    n_handles: int
    n_arms: int
    take: np.ndarray  # (rows,) the matched state each branch row continues
    first_call: np.ndarray  # (rows,) its decision call
    intervention: Intervention

    def jobs(self, s_idx: int, pairs, changed: str, control: str) -> list[tuple[str, int, int, int, int]]:
        """(kind, handle a, handle b, row a, row b) of every pair the state's rows are compared in."""
        K, base = self.n_handles, s_idx * self.n_arms
        out = [(changed, a, b, base + a, base + b) for a, b in pairs]
        out += [(control, k, k, base + k, base + K + k) for k in range(K)]
        if self.n_arms == 3 * K:
            out += [(NOISE_CONTROL, k, k, base + k, base + 2 * K + k) for k in range(K)]
        return out


def plan_branches(ck: Checkpoint, decision_calls: np.ndarray, window: int) -> BranchPlan:
    K = ck.cfg.model.n_handles
    handles = ck.policy.has_handles
    arms = np.concatenate([np.arange(K)] * (3 if handles else 2))
    n_states, n_arms = len(decision_calls), len(arms)
    arm = np.tile(arms, n_states)
    first_call = np.repeat(np.asarray(decision_calls), n_arms)
    if handles:
        noise = np.tile(np.r_[np.zeros(2 * K, dtype=np.int64), np.ones(K, dtype=np.int64)], n_states)
        iv = Intervention(first_call=first_call, window=window, handle=arm, noise_branch=noise)
    else:
        iv = Intervention(first_call=first_call, window=window, handle=np.full_like(arm, -1),
                          noise_branch=arm + 1)
    return BranchPlan(K, n_arms, np.repeat(np.arange(n_states), n_arms), first_call, iv)


def run_chunk(ck: Checkpoint, task: Task, cfg: InterveneConfig, states: pd.DataFrame, evaluation: Evaluation,
              runner_timing: dict | None = None) -> pd.DataFrame:
    """The rows of the pairs of a chunk of matched states: replay, branch, and the task's row per pair."""
    changed, control = intervention_kind(ck)
    sim = evaluation.make()
    try:
        runner = Rollouts(ck, cfg.seed, sim)
        prefix = replay_prefix(runner, states.episode.to_numpy(), states.decision_call.to_numpy())
        plan = plan_branches(ck, states.decision_call.to_numpy(), cfg.window)
        branches = prefix.take(plan.take)
        steps, calls = StepLog(), CallLog()
        start_steps = branches.env.steps.copy()
        replayed_before = getattr(sim, "replayed_steps", 0)
        final = runner.run(branches, intervention=plan.intervention, steps_log=steps, calls_log=calls)
        replayed = getattr(sim, "replayed_steps", 0) - replayed_before
    finally:
        sim.close()
    chunks = first_chunks(calls, plan.first_call)
    if runner_timing is not None:
        runner_timing["policy_s"] = runner_timing.get("policy_s", 0.0) + runner.policy_s
        runner_timing["env_s"] = runner_timing.get("env_s", 0.0) + runner.env_s
        runner_timing["branch_steps"] = runner_timing.get("branch_steps", 0) + int(
            (final.env.steps - start_steps).sum())
        runner_timing["replay_steps"] = runner_timing.get("replay_steps", 0) + int(prefix.env.steps.sum()) + replayed
    frames = per_row(steps, len(plan.take))
    threshold = float(cfg.entropy_threshold) if ck.policy.has_handles else 0.0  # no prior: no entropy test
    outcomes, successes = task.outcomes(final.env), task.success(final.env)
    n_steps, at_decision = task.episode_steps(final.env), task.outcomes(prefix.env)
    out = []
    for s_idx, st in enumerate(states.itertuples()):
        key = hashlib.blake2b(task.state_key(prefix, s_idx), digest_size=8).hexdigest()
        keep_path = getattr(st, "rule_rank", PATH_STATES) < PATH_STATES
        for kind, ha, hb, ra, rb in plan.jobs(s_idx, cfg.pairs, changed, control):
            out.append(task.pair_row(PairContext(
                state=st, decision_state=key, entropy_threshold=threshold, min_prefix_calls=cfg.min_prefix_calls,
                outcome_at_decision=at_decision[s_idx], kind=kind, handle_a=ha, handle_b=hb, row_a=ra, row_b=rb,
                final=final.env, outcomes=outcomes, successes=successes, steps=n_steps, frames=frames,
                chunks=chunks, keep_path=keep_path and kind == control, position=sim.POSITION,
                evaluation=evaluation)))
    return pd.DataFrame(out)


LOCK_FILE = ".lock"  # inside the parts folder; flock-ed by the run writing it
ARGS_FILE = "args.json"
_PART = re.compile(r"states\.parquet|part-\d{4}\.parquet")


def _run_id(args: dict) -> str:
    """The identity of a run's arguments: a hash of their canonical JSON, stored in every part."""
    return hashlib.sha256(json.dumps(args, sort_keys=True).encode()).hexdigest()[:32]


def _lock_parts(parts: Path) -> int:
    """Create `parts` if missing and take an exclusive flock on its lock file; the locked descriptor.

    Another live run holding it is a one-line ConfigError. The kernel drops a flock when its
    process dies, so the lock file a killed run leaves behind never blocks the next run.
    """
    import errno
    import fcntl
    import os

    for _ in range(100):
        parts.mkdir(parents=True, exist_ok=True)
        lock = parts / LOCK_FILE
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip() if exc.errno in (
                errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES) else None
            os.close(fd)
            if holder is None:
                raise ConfigError(f"cannot lock {lock}: {exc.strerror}") from None
            pid = f" (pid {holder})" if holder.isdigit() else ""
            raise ConfigError(f"another slfm intervene is writing {parts}{pid}; wait for it or use another --out"
                              ) from None
        except BaseException:
            os.close(fd)
            raise
        # a finished run moves its folder aside; if that happened between open and flock, the
        # lock taken is on the moved folder's file: take the one now at `parts` instead
        try:
            here = os.stat(lock)
            current = (here.st_dev, here.st_ino) == (os.fstat(fd).st_dev, os.fstat(fd).st_ino)
        except FileNotFoundError:
            current = False
        if current:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            return fd
        os.close(fd)
    raise ConfigError(f"cannot lock {parts}: it keeps being replaced")


def _discard_parts(parts: Path) -> None:
    """Remove the parts folder without any instant at which `parts` holds parts but no args.json:
    one atomic rename to a unique trash name first (what a kill leaves is trash, which no run
    reads and the next run deletes), then the delete."""
    import os
    import uuid

    trash = parts.with_name(f"{parts.name}.trash-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    os.rename(parts, trash)
    shutil.rmtree(trash, ignore_errors=True)


def _write_args(path: Path, args: dict) -> None:
    import os
    import tempfile

    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(tmp, 0o644)  # as the tables: readable by others sharing the results folder
        with os.fdopen(fd, "w") as fh:
            fh.write(json.dumps(args, sort_keys=True))
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)


def _check_parts(parts: Path, args: dict, run_id: str) -> None:
    """Refuse a parts folder that is not this run's: args.json of other arguments, an unreadable
    args.json, or any part whose stored run identity is missing or another one."""
    import pyarrow.parquet as pq

    args_file = parts / ARGS_FILE
    fix = "remove it or use another --out"
    if args_file.exists():
        try:
            stored = json.loads(args_file.read_text())
        except (OSError, UnicodeDecodeError, ValueError, RecursionError):
            stored = None
        if not isinstance(stored, dict):
            raise ConfigError(f"{parts} holds an empty or corrupt {ARGS_FILE}, so its parts cannot be matched "
                              f"to these arguments; {fix}")
        if stored != json.loads(json.dumps(args)):
            raise ConfigError(f"{parts} holds parts of a run with other arguments; {fix}")
    for path in sorted(parts.iterdir()):
        if not _PART.fullmatch(path.name):
            continue
        try:
            meta = json.loads((pq.read_schema(path).metadata or {})[b"slfm"])
            found = meta.get("run_id") if isinstance(meta, dict) else None
        except Exception:  # noqa: BLE001 - an unreadable part is not this run's part
            found = None
        if found is None:
            raise ConfigError(f"{parts} holds {path.name} without a run identity (unreadable, or written by an "
                              f"older slfm), so it may be a part of a run with other arguments; {fix}")
        if found != run_id:
            raise ConfigError(f"{parts} holds parts of a run with other arguments ({path.name}); {fix}")


def _rows_digest(df: pd.DataFrame) -> str:
    """A digest of a part's rows: every column's values as Arrow holds them, which a Parquet round trip keeps."""
    import pyarrow as pa

    table = pa.Table.from_pandas(df, preserve_index=False)
    digest = hashlib.sha256()
    for name in table.column_names:
        digest.update(json.dumps([name, table.column(name).to_pylist()], default=str).encode())
    return digest.hexdigest()


def _write_part(df: pd.DataFrame, path: Path, kind: str, config: dict, run_id: str) -> None:
    """A part carrying its run identity, its row count and the digest of its rows."""
    write_table(df, path, kind, config, {"run_id": run_id, "rows": len(df), "rows_sha256": _rows_digest(df)})


def _read_part(path: Path, run_id: str) -> pd.DataFrame | None:
    """The rows of a part of this run, or None when they are not the rows it was written with (cut, edited,
    or a part without a row digest): such a part is recomputed."""
    df, meta = read_table(path)
    if meta.get("run_id") != run_id:
        raise ConfigError(f"{path} is a part of a run with other arguments; remove {path.parent} or use another --out")
    if meta.get("rows") != len(df) or meta.get("rows_sha256") != _rows_digest(df):
        return None
    return df


def intervene(ck: Checkpoint, task: Task, cfg: InterveneConfig, protocol: ProtocolSetting, evaluation: Evaluation,
              out_dir: Path, tag: str, progress: bool = True) -> tuple[Path, dict]:
    """Run the protocol with resumable parts under out_dir; returns the final table's path and timing."""
    return run_protocol(
        ck, cfg, out_dir, tag, evaluation.protocol_columns,
        lambda timing: find_matched_states(ck, cfg, protocol, evaluation, timing),
        lambda chunk, timing: run_chunk(ck, task, cfg, chunk, evaluation, timing), f"{task.name}_interventions",
        [rule.label for rule in protocol.rules], progress, hint=protocol.hint)


def run_protocol(ck: Checkpoint, cfg, out_dir: Path, tag: str, env_columns: dict, find_states, run_part,
                 kind: str, rule_labels: list[str], progress: bool = True,
                 hint: str = "raise --candidates") -> tuple[Path, dict]:
    """A protocol run of any task in resumable parts: `find_states(timing)` names the matched
    states, `run_part(states, timing)` makes the rows of a chunk of them; the table
    `out_dir/KIND-TAG.parquet` gets env_columns (the environment's identity) in front; `hint`
    says how to find states when there are none.

    The parts folder `out_dir/.intervene-TAG/` is locked while a run writes it (a second run on it
    is refused); every part carries the run identity (a hash of the arguments), its row count and a
    digest of its rows in its metadata, is reused only by a run of the same identity, and is made
    again when its rows fail that check (listed in the timing as `recomputed_parts`).
    """
    import glob
    import os
    import time

    t0 = time.perf_counter()
    out_dir.mkdir(parents=True, exist_ok=True)
    parts = out_dir / f".intervene-{tag}"
    args = {"intervene": cfg.to_dict(), "checkpoint_config": ck.cfg.to_dict(), "epoch": ck.epoch, **env_columns}
    run_id = _run_id(args)
    lock = _lock_parts(parts)
    try:
        for trash in glob.glob(os.path.join(glob.escape(str(out_dir)), glob.escape(parts.name) + ".trash-*")):
            shutil.rmtree(trash, ignore_errors=True)  # what a run killed while removing its parts left
        _check_parts(parts, args, run_id)
        if not (parts / ARGS_FILE).exists():
            _write_args(parts / ARGS_FILE, args)
        timing: dict = {}
        states_file = parts / "states.parquet"
        recomputed: list[str] = []  # parts whose rows failed their check: made again (the run is deterministic)
        states = _read_part(states_file, run_id) if states_file.exists() else None
        if states is None:
            recomputed += [states_file.name] if states_file.exists() else []
            states = find_states(timing)
            _write_part(states, states_file, "intervene_states", ck.cfg.to_dict(), run_id)
        if len(states) == 0:
            _discard_parts(parts)  # nothing to resume: a rerun with other arguments must not be refused
            raise ConfigError(f"no matched decision state found: {hint}")
        missing = [label for label in rule_labels if label not in set(states.decision_rule)]
        if missing:
            timing["rules_without_states"] = missing  # reported as 0 rows, with a warning, by the CLI
        chunks = [states.iloc[i:i + cfg.chunk] for i in range(0, len(states), cfg.chunk)]
        from rich.progress import Progress

        with Progress(disable=not progress) as bar:
            task = bar.add_task("matched states", total=len(states))
            frames = []
            for i, chunk in enumerate(chunks):
                part = parts / f"part-{i:04d}.parquet"
                rows = _read_part(part, run_id) if part.exists() else None
                if rows is None:
                    recomputed += [part.name] if part.exists() else []
                    _write_part(run_part(chunk, timing), part, "intervene_part", ck.cfg.to_dict(), run_id)
                    rows = _read_part(part, run_id)  # as read back, so fresh and resumed parts concatenate alike
                    if rows is None:
                        raise ConfigError(f"{part} changed while it was written; is another process writing "
                                          f"{parts}?")
                frames.append(rows)
                bar.update(task, advance=len(chunk))
        if recomputed:
            timing["recomputed_parts"] = recomputed
        table = pd.concat(frames, ignore_index=True)
        for name, value in reversed(list(env_columns.items())):
            table.insert(0, name, value)
        table.insert(0, "seed", ck.cfg.seed)
        table.insert(0, "method", ck.cfg.method)
        timing["total_s"] = time.perf_counter() - t0
        target = out_dir / f"{kind}-{tag}.parquet"
        write_table(table, target, kind, ck.cfg.to_dict(), {"intervene": cfg.to_dict(), "timing": timing,
                                                            **training_provenance(ck)})
        _discard_parts(parts)
    finally:
        os.close(lock)
    return target, timing
