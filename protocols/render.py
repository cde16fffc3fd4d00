"""Videos of what the tables describe: free episodes and the branches of a matched state.

A video shows exactly the episode its table row describes, and rendering never changes a table:
- a free Avoiding episode is replayed from reset by sending its stored commanded positions
  (the steps table's `des_x`, `des_y`) to the backend, one per env step, and each replayed
  position is checked against the stored one; a PushT episode is drawn from its stored poses;
- the branches of a matched state are re-simulated from the checkpoint on the table's own
  streams (keyed by seed, episode, call and purpose; nothing is drawn that the protocol did not
  draw) and checked against the stored rows (route, success, steps, and the stored TCP path
  where the row kept one) before a frame is drawn.
Any disagreement is an error naming the first difference, never a video of something else.

Frame t of a track shows the state after env step t (t = 0: the reset). A branch clip shows the
shared prefix in every panel, then each branch; panels are framed in orange while the
intervention window is open, and the header says so.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from slfm_cli.core.checkpoint import Checkpoint
from slfm_cli.core.config import ConfigError, changed_keys, with_defaults
from tasks.avoiding import AvoidingEnv

from .intervene import intervention_kind, plan_branches
from .rollout import CallLog, Intervention, Rollouts
from .video import Panel, compose, write_gif, write_mp4, write_poster

FREE_COLOUR = 7  # grey (tab10): the trail of a method without handles outside its noise window


class ReproductionError(ValueError):
    """The stored rows and their replay disagree: the video would show another episode."""


@dataclass
class Track:
    """One panel's history: the drawable state and the TCP after every env step (index 0: reset)."""

    states: list  # per time: what the scene draws (a backend state row, or a PushT pose)
    xy: np.ndarray  # (T + 1, 2) trail positions
    colours: np.ndarray  # (T + 1,) colour index of each trail point (the active handle)
    caption: str
    window_steps: tuple[int, int] | None = None  # (first, last) env step made inside the window

    @property
    def length(self) -> int:
        return len(self.states)


@dataclass
class Clip:
    tracks: list[Track]
    header: str
    shared_prefix: int = 0  # frames 0..shared_prefix-1 are the same state in every track
    poster_frame: int = -1  # the frame the report shows (default: the last)
    meta: dict = field(default_factory=dict)
    step_label: str = "step"  # what the header counts: env steps, or the crossing flow's Euler steps
    frame_steps: list[int] | None = None  # the step each frame shows (default: the frame index)


def _tcp(physics, rows: np.ndarray) -> np.ndarray:
    """The TCP (x, y) of backend state rows, as the scene draws them (after the step)."""
    layout = getattr(physics, "layout", None)
    if layout is not None:  # d3il: the observation is one step stale; the picture is not
        return rows[:, layout.tcp][:, :2].copy()
    return physics.observed_xy(rows)


def _call_colours(handles: np.ndarray, n_steps: int, execute_steps: int) -> np.ndarray:
    """Colour of the position after each step 0..n_steps: the handle of the call that made the step."""
    calls = np.maximum(np.arange(n_steps + 1) - 1, 0) // execute_steps
    handles = np.asarray(handles, dtype=np.int64)
    return handles[np.minimum(calls, len(handles) - 1)] if len(handles) else np.zeros(n_steps + 1, dtype=np.int64)


# --- free episodes ---------------------------------------------------------------------------

def avoiding_episode_track(physics, steps: pd.DataFrame, episode_row, execute_steps: int) -> Track:
    """Replay one free Avoiding episode's stored commands; refuse if the positions differ."""
    ep = steps.sort_values("step", kind="stable")
    if len(ep) == 0:
        raise ReproductionError(f"the steps table has no rows of episode {episode_row.episode}")
    if not np.array_equal(ep.step.to_numpy(), np.arange(1, len(ep) + 1)):
        raise ReproductionError(f"episode {episode_row.episode}: the steps table's steps are not 1..{len(ep)}")
    env = AvoidingEnv(1, physics)
    env.reset()
    states, xy = [env.snapshot().physics[0]], [_tcp(physics, env.snapshot().physics)[0]]
    stored = ep[["x", "y"]].to_numpy()
    for t, setpoint in enumerate(ep[["des_x", "des_y"]].to_numpy()):
        env.step_to(setpoint[None])
        state = env.snapshot()
        if not np.allclose(state.observed[0], stored[t], rtol=0.0, atol=1e-9):
            raise ReproductionError(
                f"episode {episode_row.episode}, step {t + 1}: replaying the stored commands on the "
                f"{physics.name} backend gives position {state.observed[0].round(6).tolist()}, the table "
                f"stores {stored[t].round(6).tolist()} (another backend, radius or simulator version?)")
        states.append(state.physics[0])
        xy.append(_tcp(physics, state.physics)[0])
    if int(env.steps()[0]) != int(episode_row.steps) or bool(env.success()[0]) != bool(episode_row.success):
        raise ReproductionError(f"episode {episode_row.episode}: the replay ends after {int(env.steps()[0])} steps "
                                f"(success {bool(env.success()[0])}); the table says {int(episode_row.steps)} "
                                f"(success {bool(episode_row.success)})")
    colours = _call_colours(episode_row.handles, len(ep), execute_steps)
    outcome = "success" if episode_row.success else ("collision" if episode_row.collision else "timeout")
    return Track(states, np.asarray(xy), colours, f"episode {episode_row.episode} | route {episode_row.route} | "
                 f"{outcome}")


def pusht_episode_track(steps: pd.DataFrame, episode_row, execute_steps: int, first_seed: int) -> Track:
    """One PushT episode drawn from its reset pose (gym-pusht's reset with the episode's seed) and its
    stored poses (agent; block x, y, angle) after every step."""
    from tasks.pusht import PushTEnv

    ep = steps.sort_values("step", kind="stable")
    if len(ep) == 0:
        raise ReproductionError(f"the steps table has no rows of episode {episode_row.episode}")
    if not np.array_equal(ep.step.to_numpy(), np.arange(1, len(ep) + 1)):
        raise ReproductionError(f"episode {episode_row.episode}: the steps table's steps are not 1..{len(ep)}")
    reset = PushTEnv(first_seed=first_seed).initial_state(np.array([int(episode_row.episode)]))
    start = np.r_[reset.agent[0], reset.block[0]]
    poses = np.vstack([start, ep[["agent_x", "agent_y", "block_x", "block_y", "block_angle"]].to_numpy(np.float64)])
    colours = _call_colours(episode_row.handles, len(ep), execute_steps)
    outcome = "success" if episode_row.success else f"max coverage {episode_row.max_coverage:.2f}"
    return Track(list(poses), poses[:, :2], colours, f"episode {episode_row.episode} (reset seed "
                 f"{first_seed + int(episode_row.episode)}) | first contact {episode_row.first_contact_side} | "
                 f"{outcome}")


# --- branches of a matched state ---------------------------------------------------------------

def _outcome(success: bool, steps: int, max_steps: int) -> str:
    return "success" if success else ("timeout" if steps >= max_steps else "collision")


def _check_prefix(first, decision_call: int, prefix_steps: int) -> None:
    if prefix_steps != int(first.decision_step):
        raise ReproductionError(f"state {int(first.state_id)}: the replayed prefix reaches call {decision_call} "
                                f"at step {prefix_steps}, the table says {int(first.decision_step)}")


def _primary_branches(ck: Checkpoint, decision_call: int, window: int) -> Intervention:
    """The protocol's primary branches of one state: handle k (shared noise), or noise stream k + 1."""
    plan = plan_branches(ck, np.array([decision_call]), window)
    arms = np.arange(ck.cfg.model.n_handles)
    return Intervention(first_call=plan.intervention.first_call[arms], window=window,
                        handle=plan.intervention.handle[arms], noise_branch=plan.intervention.noise_branch[arms])


def _branch_colours_and_label(ck: Checkpoint, k: int, handles: np.ndarray, n_steps: int,
                              window_steps: tuple[int, int], window: int) -> tuple[np.ndarray, str]:
    """Branch k's per-step colours (the handle of each step's call; without handles, FREE_COLOUR with the
    branch's own colour inside the window) and its label."""
    if not ck.policy.has_handles:
        colours = np.full(n_steps + 1, FREE_COLOUR)
        colours[window_steps[0]:min(window_steps[1], n_steps) + 1] = k
        return colours, f"noise stream {k + 1} for {window} calls"
    return _call_colours(handles, n_steps, ck.cfg.data.execute_steps), f"z={k} for {window} calls"


def avoiding_branch_clip(ck: Checkpoint, rows: pd.DataFrame, intervene_meta: dict, physics) -> Clip:
    """The prefix and the primary branches (one per handle, or per noise stream) of one matched state,
    re-simulated and checked against the state's stored rows."""
    from tasks.avoiding import MAX_STEPS, route_string

    first = rows.iloc[0]
    seed, window = int(intervene_meta["seed"]), int(intervene_meta["window"])
    episode, decision_call = int(first.episode), int(first.decision_call)
    changed, control = intervention_kind(ck)
    K = ck.cfg.model.n_handles
    execute = ck.cfg.data.execute_steps

    env = AvoidingEnv(1, physics)
    runner = Rollouts(ck, seed, env)
    prefix_states = []
    state = runner.initial(np.array([episode]))
    prefix_states.append(state.env.physics[0].copy())
    prefix_calls = CallLog()
    state = runner.run(state, calls_log=prefix_calls, stop_at_call=np.array([decision_call]),
                       on_step=lambda live: prefix_states.append(env.snapshot().physics[0].copy()))
    _check_prefix(first, decision_call, int(state.env.steps[0]))
    iv = _primary_branches(ck, decision_call, window)
    branch_env = AvoidingEnv(K, physics)
    branch_runner = Rollouts(ck, seed, branch_env)
    branches = state.take(np.zeros(K, dtype=np.int64))
    calls = CallLog()
    history, observed = [], []

    def record(live: int) -> None:
        snap = branch_env.snapshot()
        history.append(snap.physics.copy())
        observed.append(snap.observed.copy())

    final = branch_runner.run(branches, intervention=iv, calls_log=calls, on_step=record)
    routes = [route_string(r) for r in final.env.route_digits]

    expected: dict[int, tuple[str, bool, int]] = {}
    for r in rows[rows.intervention == changed].itertuples():
        expected.setdefault(int(r.handle_a), (r.route_a, bool(r.success_a), int(r.steps_a)))
        expected.setdefault(int(r.handle_b), (r.route_b, bool(r.success_b), int(r.steps_b)))
    for k, (route, success, steps) in sorted(expected.items()):
        got = (routes[k], bool(final.env.success[k]), int(final.env.steps[k]))
        if got != (route, success, steps):
            raise ReproductionError(
                f"state {int(first.state_id)}, branch {k}: the checkpoint gives route {got[0]}, success {got[1]}, "
                f"{got[2]} steps; the table stores route {route}, success {success}, {steps} steps (is this the "
                "checkpoint that made the table, on the same kind of CPU?)")
    P = len(prefix_states) - 1  # prefix env steps
    for r in rows[(rows.intervention == control) & rows.path.notna()].itertuples():
        k = int(r.handle_a)
        stored = np.asarray(r.path, dtype=np.float32).reshape(-1, 2)
        mine = np.asarray([observed[t][k] for t in range(int(final.env.steps[k]) - P)], dtype=np.float32)
        if not np.array_equal(mine.reshape(-1, 2), stored):
            raise ReproductionError(f"state {int(first.state_id)}, branch {k}: the re-simulated TCP path differs from "
                                    "the stored path")
    tcp_rows = [_tcp(physics, h) for h in history]  # per step, (K, 2)

    prefix_xy = _tcp(physics, np.asarray(prefix_states))
    prefix_handles = calls_handles(prefix_calls, 1)[0]
    branch_handles = calls_handles(calls, K)
    window_steps = (P + 1, P + window * execute)
    tracks = []
    for k in range(K):
        n_k = int(final.env.steps[k]) - P
        states = prefix_states + [history[t][k] for t in range(n_k)]
        xy = np.concatenate([prefix_xy, np.asarray([tcp_rows[t][k] for t in range(n_k)]).reshape(-1, 2)])
        colours, label = _branch_colours_and_label(ck, k, np.concatenate([prefix_handles, branch_handles[k]]),
                                                   P + n_k, window_steps, window)
        tracks.append(Track(states, xy, colours, f"{label} | {routes[k]} | "
                            f"{_outcome(bool(final.env.success[k]), int(final.env.steps[k]), MAX_STEPS)}",
                            window_steps=window_steps))
    header = (f"{ck.cfg.method} seed {ck.cfg.seed} | {physics.name} | state {int(first.state_id)} "
              f"({first.decision_rule}) | episode {episode} | decision: call {decision_call}, step {P}")
    return Clip(tracks, header, shared_prefix=P + 1,
                meta={"state_id": int(first.state_id), "episode": episode, "decision_call": decision_call,
                      "decision_step": P, "window": window, "routes": routes})


def pusht_branch_clip(ck: Checkpoint, rows: pd.DataFrame, intervene_meta: dict) -> Clip:
    """The prefix and primary branches of one PushT matched state, re-simulated and checked against the
    state's stored rows (first-contact side, success, steps; the stored agent path where kept)."""
    from tasks.pusht import PushTEnv, side_name

    first = rows.iloc[0]
    seed, window = int(intervene_meta["seed"]), int(intervene_meta["window"])
    episode, decision_call = int(first.episode), int(first.decision_call)
    changed, control = intervention_kind(ck)
    K, execute = ck.cfg.model.n_handles, ck.cfg.data.execute_steps
    env = PushTEnv(first_seed=int(intervene_meta["first_seed"]))
    runner = Rollouts(ck, seed, env)
    poses = lambda: np.concatenate([env.state().agent, env.state().block], axis=1).copy()  # noqa: E731
    state = runner.initial(np.array([episode]))
    prefix = [poses()[0]]
    prefix_calls = CallLog()
    state = runner.run(state, calls_log=prefix_calls, stop_at_call=np.array([decision_call]),
                       on_step=lambda live: prefix.append(poses()[0]))
    P = len(prefix) - 1
    _check_prefix(first, decision_call, P)
    iv = _primary_branches(ck, decision_call, window)
    branches = state.take(np.zeros(K, dtype=np.int64))
    calls, history = CallLog(), []
    final = runner.run(branches, intervention=iv, calls_log=calls, on_step=lambda live: history.append(poses()))
    fe = final.env
    sides = [side_name(s) for s in fe.first_contact_side]
    for r in rows[rows.intervention == changed].itertuples():
        for k, side, success, steps in ((r.handle_a, r.side_a, r.success_a, r.steps_a),
                                        (r.handle_b, r.side_b, r.success_b, r.steps_b)):
            got = (sides[k], bool(fe.success[k]), int(fe.steps[k]))
            if got != (side, bool(success), int(steps)):
                raise ReproductionError(
                    f"state {int(first.state_id)}, branch {k}: the checkpoint gives first contact {got[0]}, success "
                    f"{got[1]}, {got[2]} steps; the table stores {side}, {bool(success)}, {int(steps)} (is this the "
                    "checkpoint that made the table, on the same kind of CPU?)")
    for r in rows[(rows.intervention == control) & rows.agent_path.notna()].itertuples():
        k = int(r.handle_a)
        mine = np.asarray([history[t][k, :2] for t in range(int(fe.steps[k]) - P)], dtype=np.float32)
        if not np.array_equal(mine.reshape(-1), np.asarray(r.agent_path, dtype=np.float32)):
            raise ReproductionError(f"state {int(first.state_id)}, branch {k}: the re-simulated agent path differs "
                                    "from the stored path")
    prefix_handles, branch_handles = calls_handles(prefix_calls, 1)[0], calls_handles(calls, K)
    window_steps = (P + 1, P + window * execute)
    tracks = []
    for k in range(K):
        n_k = int(fe.steps[k]) - P
        states = prefix + [history[t][k] for t in range(n_k)]
        colours, label = _branch_colours_and_label(ck, k, np.concatenate([prefix_handles, branch_handles[k]]),
                                                   P + n_k, window_steps, window)
        outcome = "success" if fe.success[k] else f"coverage {float(fe.score[k]):.2f}"
        tracks.append(Track(states, np.asarray(states)[:, :2], colours, f"{label} | first contact {sides[k]} | "
                            f"{outcome}", window_steps=window_steps))
    header = (f"{ck.cfg.method} seed {ck.cfg.seed} | gym-pusht | state {int(first.state_id)} | reset seed "
              f"{int(first.reset_seed)} | decision: call {decision_call}, step {P}")
    return Clip(tracks, header, shared_prefix=P + 1,
                meta={"state_id": int(first.state_id), "episode": episode, "decision_step": P, "sides": sides})


def calls_handles(log: CallLog, n_rows: int) -> list[np.ndarray]:
    """Per batch row, the handle of each of its policy calls in order."""
    if not log.row:
        return [np.zeros(0, dtype=np.int64)] * n_rows
    rows, calls, handles = (np.concatenate(x) for x in (log.row, log.call, log.handle))
    return [handles[rows == r][np.argsort(calls[rows == r], kind="stable")] for r in range(n_rows)]


# --- drawing -----------------------------------------------------------------------------------

def render_clip(clip: Clip, draw, on_frame=None) -> list[np.ndarray]:
    """The frames of a clip. `draw(state, trail_xy, trail_colours)` pictures one panel; a panel whose
    track has ended holds its last picture, and the shared prefix is drawn once per frame."""
    n_frames = max(t.length for t in clip.tracks)
    frames, last = [], [None] * len(clip.tracks)
    for t in range(n_frames):
        shared = None
        panels = []
        for i, track in enumerate(clip.tracks):
            if t < track.length:
                if t < clip.shared_prefix and shared is not None:
                    image = shared
                else:
                    image = draw(track.states[t], track.xy[: t + 1], track.colours[: t + 1])
                    if t < clip.shared_prefix:
                        shared = image
                last[i] = image
            lo, hi = track.window_steps or (0, -1)
            panels.append(Panel(last[i], track.caption, highlight=lo <= t <= hi and t < track.length))
        open_ = any(p.highlight for p in panels)
        step = t if clip.frame_steps is None else clip.frame_steps[t]
        header = clip.header + (" | WINDOW OPEN" if open_ else "") + f" | {clip.step_label} {step}"
        frames.append(compose(panels, header))
        if on_frame is not None:
            on_frame()
    return frames


def scene_drawer(task: str, physics, width: int, height: int, camera: str, links: bool | None = None):
    """draw(state, trail_xy, trail_colours) for a task's scene; returns (draw, close)."""
    from tasks import scenes

    if task == "pusht":
        scene = scenes.PushTScene(width, height)
        return (lambda s, xy, c: scene.frame(s[:2], s[2:], xy, c)), scene.close
    if physics is not None and physics.name == "d3il":
        scene = scenes.D3ILScene(physics, width, height, camera, links)
        return (lambda s, xy, c: scene.frame(s, xy, c)), scene.close
    scene = scenes.TopDownScene(getattr(physics, "l3_radius", 0.025), width, height)
    return (lambda s, xy, c: scene.frame(xy[-1], xy, c)), scene.close


# --- whole videos ------------------------------------------------------------------------------

@dataclass(frozen=True)
class VideoOptions:
    width: int = 320
    height: int = 240
    fps: int = 10
    camera: str = "top"
    links: bool | None = None  # d3il: draw the arm's translucent links (default: D3IL's cameras only)
    gif: bool = True

    def __post_init__(self) -> None:
        from tasks.scenes import CAMERAS

        if not (16 <= self.width <= 1920 and 16 <= self.height <= 1080):
            raise ConfigError(f"frame size must lie within 16x16 and 1920x1080, got {self.width}x{self.height}")
        if not 1 <= self.fps <= 60:
            raise ConfigError(f"--fps must lie in [1, 60], got {self.fps}")
        if self.camera not in CAMERAS:
            raise ConfigError(f"--camera must be one of {', '.join(CAMERAS)}, got '{self.camera}'")


def _progress(enabled: bool, total: int, label: str):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    bar = Progress(TextColumn(label), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), disable=not enabled)
    return bar, bar.add_task(label, total=total)


def _write(clip: Clip, draw, stem: Path, opts: VideoOptions, progress: bool, label: str) -> dict[str, Path]:
    bar, task = _progress(progress, max(t.length for t in clip.tracks), label)
    with bar:
        frames = render_clip(clip, draw, on_frame=lambda: bar.advance(task))
    named = lambda ext: stem.parent / f"{stem.name}.{ext}"  # noqa: E731 (stems may hold dots)
    out = {"mp4": write_mp4(frames, named("mp4"), opts.fps),
           "poster": write_poster(frames[clip.poster_frame], named("png"))}
    if opts.gif:
        out["gif"] = write_gif(frames, named("gif"), opts.fps)
    return out


def render_episodes(task: str, physics, episodes: pd.DataFrame, steps: pd.DataFrame, execute_steps: int,
                    which: list[int], out_dir: Path, prefix: str, opts: VideoOptions,
                    progress: bool = True, first_seed: int | None = None) -> list[dict[str, Path]]:
    """One clip per chosen episode of a deployment (episodes and steps tables of one run)."""
    known = set(episodes.episode.tolist())
    missing = [e for e in which if e not in known]
    if missing:
        raise ConfigError(f"episode(s) {missing[:5]} are not in the table (it holds {len(known)} episodes)")
    draw, close = scene_drawer(task, physics, opts.width, opts.height, opts.camera, opts.links)
    written = []
    try:
        by_episode = dict(tuple(steps.groupby("episode", sort=False)))
        for e in which:
            row = next(episodes[episodes.episode == e].itertuples())
            ep_steps = by_episode.get(e, steps.iloc[0:0])
            track = (pusht_episode_track(ep_steps, row, execute_steps, first_seed) if task == "pusht"
                     else avoiding_episode_track(physics, ep_steps, row, execute_steps))
            header = f"{row.method} seed {row.seed} | {getattr(row, 'backend', task)} | eval seed {row.eval_seed}"
            written.append(_write(Clip([track], header), draw, out_dir / f"{prefix}-e{e}", opts, progress,
                                  f"episode {e}"))
    finally:
        close()
    return written


def render_branches(ck: Checkpoint, table: pd.DataFrame, meta: dict, physics, state_ids: list[int],
                    rule: str | None, out_dir: Path, prefix: str, opts: VideoOptions,
                    progress: bool = True) -> list[dict[str, Path]]:
    """One branch clip per chosen matched state of an intervention table (Avoiding: physics is its
    backend; PushT: physics is None)."""
    rules = list(dict.fromkeys(table.decision_rule.tolist()))
    rule = rules[0] if rule is None else rule
    if rule not in rules:
        raise ConfigError(f"--rule '{rule}' is not in the table (it has {', '.join(rules)})")
    of_rule = table[table.decision_rule == rule]
    known = set(of_rule.state_id.tolist())
    missing = [s for s in state_ids if s not in known]
    if missing:
        raise ConfigError(f"state(s) {missing[:5]} are not in the table under rule {rule} (it has "
                          f"{len(known)} states)")
    task = "avoiding" if physics is not None else "pusht"
    draw, close = scene_drawer(task, physics, opts.width, opts.height, opts.camera, opts.links)
    written = []
    rule_tag = rule.replace(">=", "").replace(".", "p")  # depth>=-0.15 -> depth-0p15
    try:
        for s in state_ids:
            rows = of_rule[of_rule.state_id == s]
            clip = (avoiding_branch_clip(ck, rows, meta, physics) if physics is not None
                    else pusht_branch_clip(ck, rows, meta))
            written.append(_write(clip, draw, out_dir / f"{prefix}-{rule_tag}-state{s}", opts, progress,
                                  f"state {s}"))
    finally:
        close()
    return written


MAX_CLIPS = 64  # clips one render call writes


def parse_ids(text: str, option: str) -> list[int]:
    """Episode or state ids: '3', '0,2,5' or an inclusive range '0-3'."""
    ids: list[int] = []
    for part in (p.strip() for p in str(text).split(",")):
        lo, sep, hi = part.partition("-")
        try:
            first, last = (int(lo), int(hi)) if sep else (int(part), int(part))
        except ValueError:
            raise ConfigError(f"{option} takes ids like 3, 0,2,5 or 0-3, got '{text}'") from None
        if first < 0 or last < first:
            raise ConfigError(f"{option}: '{part}' is not a range of non-negative ids")
        ids.extend(range(first, min(last, first + MAX_CLIPS) + 1))
    ids = list(dict.fromkeys(ids))
    if len(ids) > MAX_CLIPS:
        raise ConfigError(f"{option} names {len(ids)} clips; at most {MAX_CLIPS} per call")
    return ids


def check_table_checkpoint(ck: Checkpoint, meta: dict, table: Path) -> None:
    """Refuse to re-simulate a table's branches with a checkpoint of another run."""
    import json

    stored = meta.get("config")
    mine = json.loads(json.dumps(ck.cfg.to_dict()))  # as the table stored it (tuples become lists)
    if isinstance(stored, dict):
        stored = with_defaults(stored)  # keys added since the table was made
    if stored is not None and stored != mine:
        keys = changed_keys(stored, mine) if isinstance(stored, dict) else []
        raise ConfigError(f"the checkpoint is not the run that made {table} (its config differs at "
                          f"{', '.join(keys[:4]) or 'some key'})")


# --- route control -------------------------------------------------------------------------------

def control_track(ck: Checkpoint, row, control_meta: dict, physics) -> Track:
    """The stored held-out rollout of one reached target's schedule (`path_episode`), re-simulated on
    its stream and checked against the stored path."""
    from .control import row_plans
    from .rollout import OpenLoopSchedule

    every, seed = int(control_meta["every"]), int(control_meta["seed"])
    plans = row_plans(row)
    per_call = np.repeat(plans.handles, every, axis=1).T  # (calls, 1)
    noise = None if plans.noise is None else np.repeat(plans.noise, every, axis=1).transpose(1, 0, 2)
    zero, interface = control_meta.get("source_noise") == "zero", control_meta.get("interface", "handle")
    env = AvoidingEnv(1, physics)
    runner = Rollouts(ck, seed, env)
    state = runner.initial(np.array([int(row.path_episode)]))
    states, observed = [state.env.physics[0].copy()], [state.env.observed[0].copy()]

    def record(live: int) -> None:
        snap = env.snapshot()
        states.append(snap.physics[0].copy())
        observed.append(snap.observed[0].copy())

    calls = CallLog()
    schedule = OpenLoopSchedule(per_call, zero and interface == "handle", noise, zero and interface == "noise")
    final = runner.run(state, schedule=schedule, calls_log=calls, on_step=record)
    from tasks.avoiding import route_string

    stored = np.asarray(row.path, dtype=np.float32).reshape(-1, 2)
    route = route_string(final.env.route_digits[0])
    if not np.array_equal(np.asarray(observed, dtype=np.float32), stored) or route != row.target:
        raise ReproductionError(f"target {row.target}: re-simulating schedule {row.schedule} on stream episode "
                                f"{int(row.path_episode)} does not give the stored path (route {route}); is this "
                                "the checkpoint that made the table, on the same kind of CPU?")
    n = len(states) - 1
    colours = _call_colours(calls_handles(calls, 1)[0], n, ck.cfg.data.execute_steps)
    return Track(states, _tcp(physics, np.asarray(states)), colours,
                 f"target {row.target} | schedule {row.schedule} (every {every} calls) | "
                 f"stream {int(row.path_episode)}")


def render_control(ck: Checkpoint, table: pd.DataFrame, meta: dict, physics, targets: list[str] | None,
                   out_dir: Path, prefix: str, opts: VideoOptions, progress: bool = True) -> list[dict[str, Path]]:
    """One clip per reached target of a route-control table (open-loop searches)."""
    control_meta = meta["control"]
    if meta.get("ppo") is not None:
        raise ConfigError("a PPO selector's rollouts depend on its network, which the table does not store: "
                          "render the exhaustive or CEM tables")
    reached = table[table.path_episode >= 0]
    chosen = reached if targets is None else reached[reached.target.isin(targets)]
    if targets is not None and len(chosen) < len(targets):
        missing = sorted(set(targets) - set(chosen.target))
        raise ConfigError(f"target(s) {', '.join(missing[:5])} were not reached on a held-out stream (no rollout "
                          "to show)")
    if chosen.empty:
        raise ConfigError("no target was reached on a held-out stream: no rollout to show")
    draw, close = scene_drawer("avoiding", physics, opts.width, opts.height, opts.camera, opts.links)
    written = []
    try:
        for row in chosen.itertuples():
            track = control_track(ck, row, control_meta, physics)
            header = f"{ck.cfg.method} seed {ck.cfg.seed} | {physics.name} | route control ({control_meta['search']})"
            written.append(_write(Clip([track], header), draw, out_dir / f"{prefix}-{row.target}", opts, progress,
                                  f"target {row.target}"))
    finally:
        close()
    return written


# --- the crossing diagnostic -----------------------------------------------------------------------

CROSSING_HOLD = 5  # video frames per Euler step: the flow has only n_steps + 1 states to show


def render_crossing(paths: pd.DataFrame, out_dir: Path, prefix: str, opts: VideoOptions,
                    progress: bool = True) -> list[dict[str, Path]]:
    """One clip per crossing paths table: a panel per (state, kind) with its stored integration paths,
    drawn up to each Euler step (free paths grey, forced ones in their handle's colour)."""
    from tasks.scenes import CrossingScene

    if paths.empty:
        raise ConfigError("the paths table has no rows (deploy with --paths > 0)")
    groups = list(paths.groupby(["state", "kind"], sort=True))
    side = min(opts.width, opts.height)
    scenes = [CrossingScene(g, side, side) for _, g in groups]
    n_steps = int(paths.step.max())
    steps = [s for s in range(n_steps + 1) for _ in range(CROSSING_HOLD)]
    tracks = [Track(steps, np.zeros((len(steps), 2)), np.zeros(len(steps), dtype=np.int64),
                    f"state {state:g} | {kind} paths" + (" (colour = handle)" if (g.handle >= 0).any() else ""))
              for (state, kind), g in groups]
    # each track draws with its own scene: the panel index rides along as the drawn state
    for i, track in enumerate(tracks):
        track.states = [(i, s) for s in steps]
    row = paths.iloc[0]
    clip = Clip(tracks, f"crossing diagnostic | {row.method} seed {row.seed}", step_label=f"Euler step (of {n_steps})",
                frame_steps=steps)
    try:
        return [_write(clip, lambda s, xy, c: scenes[s[0]].frame(s[1]), out_dir / prefix, opts, progress,
                       "crossing")]
    finally:
        for scene in scenes:
            scene.close()
