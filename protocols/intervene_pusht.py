"""Same-prefix counterfactual protocol on PushT: which side of the T does the agent push?

1. Matched states. Free rollouts of test episodes 0, 1, ... (reset seeds first_seed + e, the
   deployment streams). The decision call of an episode is its first policy call, at or after
   `min_prefix_calls`, at which the agent is within `near` px of the T's outline and has not yet
   touched it, so every branch's first contact is decided after the prefix. The first
   `n_states` episodes with a decision call are the matched states.
2. Replay the prefix with the same streams; 3. branch exactly as on Avoiding (protocols/
   intervene.py): per state and handle k a branch forcing k for `window` calls with the shared
   noise, its exact control (the same again) and, with handles, k with a branch-specific noise
   stream inside the window; methods without handles branch by noise.
4. Label. The contact strategy of a branch is the side of the T it touches first (tasks/
   pusht.py: cap, left, right, foot; none if it never touches); `strategy_changed` compares the
   two branches of a pair; `main_side_changed` compares the sides they touched for the most env
   steps (the pushing strategy rather than the approach). Also each branch's max coverage and success, the mean distance
   between the two agents (`future_sep_px`) and between the two blocks (`block_sep_px`) over the
   env steps after the decision, and `first_chunk_gap_px`, the distance between the two target
   chunks (flattened) the policy produced at the decision call. The exact-control rows (one per
   handle or noise branch) of the first PATH_STATES states carry the branch's agent path (x, y
   per step) and block poses (x, y, angle per step) from the decision on, as flat float32 lists,
   for the branch figure.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from slfm_cli.core.checkpoint import Checkpoint
from slfm_cli.core.config import ConfigError
from tasks.pusht import (
    MAX_STEPS,
    NO_CONTACT,
    POSITION,
    TEST_SEED,
    PushTEnv,
    block_pose,
    main_side,
    outline_distance,
    side_name,
    to_block_frame,
)

from .intervene import (
    PATH_STATES,
    _separation,
    _state_key,
    first_chunks,
    intervention_kind,
    plan_branches,
    replay_prefix,
    run_protocol,
)
from .rollout import CallLog, Rollouts, StepLog, per_row


@dataclass(frozen=True)
class PushTInterveneConfig:
    pairs: tuple[tuple[int, int], ...]
    window: int = 5
    n_states: int = 50
    near: float = 60.0  # px between the agent's centre and the T's outline at the decision call
    candidates: int = 0  # free episodes searched; 0 = 2 * n_states
    chunk: int = 10
    seed: int = 0
    first_seed: int = TEST_SEED
    min_prefix_calls: int = 0

    def to_dict(self) -> dict:
        return asdict(self)

    def rules(self) -> list[tuple[str, float]]:
        return [(f"near<={self.near:g}px", float(self.near))]


def check_config(cfg: PushTInterveneConfig) -> None:
    if not 15.0 < cfg.near <= 512.0:
        raise ConfigError(f"--near must lie in (15, 512] px (the agent's radius is 15), got {cfg.near:g}")
    if not 1 <= cfg.window <= MAX_STEPS:
        raise ConfigError(f"--window must lie in [1, {MAX_STEPS}] (policy calls)")


def _gap(state) -> np.ndarray:
    """(n,) distance from each agent's centre to its T's outline."""
    local = to_block_frame(state.agent, state.block[:, :2], state.block[:, 2])
    return outline_distance(local)[0]


def find_matched_states(ck: Checkpoint, cfg: PushTInterveneConfig, timing: dict | None = None) -> pd.DataFrame:
    n_candidates = cfg.candidates or 2 * cfg.n_states
    runner = Rollouts(ck, cfg.seed, PushTEnv(first_seed=cfg.first_seed))
    state = runner.initial(np.arange(n_candidates))
    label, near = cfg.rules()[0]
    found, steps = [], 0
    while len(state.episode):
        env = state.env
        untouched = env.first_contact_side == NO_CONTACT
        hit = ~env.done & untouched & (state.calls >= cfg.min_prefix_calls) & (_gap(env) <= near)
        for i in np.flatnonzero(hit):
            found.append({"decision_rule": label, "decision_depth": near, "episode": int(state.episode[i]),
                          "decision_call": int(state.calls[i]), "decision_step": int(env.steps[i])})
        state = state.take(np.flatnonzero(~hit & ~env.done & untouched))
        if not len(state.episode):
            break
        before = state.env.steps.copy()
        state = runner.run(state, stop_at_call=state.calls + 1)
        steps += int((state.env.steps - before).sum())
    if timing is not None:
        timing["search_steps"] = steps
    columns = ["decision_rule", "decision_depth", "episode", "decision_call", "decision_step"]
    table = pd.DataFrame(found, columns=columns).sort_values("episode").head(cfg.n_states).reset_index(drop=True)
    table.insert(0, "state_id", np.arange(len(table)))
    return table


def run_chunk(ck: Checkpoint, cfg: PushTInterveneConfig, states: pd.DataFrame,
              timing: dict | None = None) -> pd.DataFrame:
    changed, control = intervention_kind(ck)
    env = PushTEnv(first_seed=cfg.first_seed)
    runner = Rollouts(ck, cfg.seed, env)
    prefix = replay_prefix(runner, states.episode.to_numpy(), states.decision_call.to_numpy())
    plan = plan_branches(ck, states.decision_call.to_numpy(), cfg.window)
    branches = prefix.take(plan.take)
    log, calls = StepLog(), CallLog()
    start_steps = branches.env.steps.copy()
    replayed_before = env.replayed_steps
    final = runner.run(branches, intervention=plan.intervention, steps_log=log, calls_log=calls)
    chunks = first_chunks(calls, plan.first_call)
    if timing is not None:
        timing["policy_s"] = timing.get("policy_s", 0.0) + runner.policy_s
        timing["env_s"] = timing.get("env_s", 0.0) + runner.env_s
        timing["branch_steps"] = timing.get("branch_steps", 0) + int((final.env.steps - start_steps).sum())
        timing["replay_steps"] = timing.get("replay_steps", 0) + int(prefix.env.steps.sum()) + (
            env.replayed_steps - replayed_before)
    frames = per_row(log, len(plan.take))  # agent position and block pose after each step
    agent = [f[:, POSITION] if len(f) else np.zeros((0, 2)) for f in frames]
    block = [block_pose(f) if len(f) else np.zeros((0, 3)) for f in frames]
    fe = final.env
    main = main_side(fe.contact_steps)
    out = []
    for s_idx, st in enumerate(states.itertuples()):
        key = _state_key(prefix.history[s_idx], prefix.env.block[s_idx])
        for kind, ha, hb, ra, rb in plan.jobs(s_idx, cfg.pairs, changed, control):
            side_a, side_b = side_name(fe.first_contact_side[ra]), side_name(fe.first_contact_side[rb])
            row = {"state_id": st.state_id, "decision_rule": st.decision_rule, "decision_depth": st.decision_depth,
                   "episode": st.episode, "reset_seed": cfg.first_seed + int(st.episode),
                   "decision_call": st.decision_call, "decision_step": st.decision_step, "decision_state": key,
                   "intervention": kind, "handle_a": ha, "handle_b": hb, "side_a": side_a, "side_b": side_b,
                   "strategy_changed": side_a != side_b,
                   "main_side_a": side_name(main[ra]), "main_side_b": side_name(main[rb]),
                   "main_side_changed": bool(main[ra] != main[rb]),
                   "contact_step_a": int(fe.first_contact_step[ra]), "contact_step_b": int(fe.first_contact_step[rb]),
                   "coverage_a": float(fe.score[ra]), "coverage_b": float(fe.score[rb]),
                   "success_a": bool(fe.success[ra]), "success_b": bool(fe.success[rb]),
                   "steps_a": int(fe.steps[ra]), "steps_b": int(fe.steps[rb]),
                   "future_sep_px": _separation(agent[ra], agent[rb]),
                   "block_sep_px": _separation(block[ra][:, :2], block[rb][:, :2]),
                   "first_chunk_gap_px": float(np.linalg.norm(chunks[ra] - chunks[rb])),
                   "agent_path": None, "block_path": None}
            if kind == control and st.state_id < PATH_STATES:
                row["agent_path"] = agent[ra].astype(np.float32).reshape(-1).tolist()
                row["block_path"] = block[ra].astype(np.float32).reshape(-1).tolist()
            out.append(row)
    return pd.DataFrame(out)


def intervene_pusht(ck: Checkpoint, cfg: PushTInterveneConfig, out_dir: Path, tag: str, progress: bool = True
                    ) -> tuple[Path, dict]:
    from tasks.pusht import simulator_version

    check_config(cfg)
    return run_protocol(ck, cfg, out_dir, tag, {"backend": "gym-pusht", "simulator": simulator_version()},
                        lambda timing: find_matched_states(ck, cfg, timing),
                        lambda chunk, timing: run_chunk(ck, cfg, chunk, timing), "pusht_interventions", progress,
                        hint="raise --near or --candidates")
