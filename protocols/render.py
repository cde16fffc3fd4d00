"""Videos of what the tables describe, for any simulated task: free episodes, the branches of a matched
state and route-control rollouts.

A video shows exactly the episode its table row describes, and rendering never changes a table:
- a free episode is drawn from its per-step table by the task (`Task.replay_episode`: Avoiding replays
  the stored commanded positions on the backend and checks every replayed position; PushT draws its
  stored poses);
- the branches of a matched state are re-simulated from the checkpoint on the table's own
  streams (keyed by seed, episode, call and purpose; nothing is drawn that the protocol did not
  draw) and checked against the stored rows (outcome, success, steps, and the stored path
  where the row kept one) before a frame is drawn.
What a frame pictures is the task's (`Task.scene`, `Task.drawables`, `Task.trail`).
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
from slfm_cli.core.task_contract import Evaluation, ReproductionError, Task

from .intervene import intervention_kind, plan_branches
from .rollout import CallLog, Intervention, Rollouts
from .video import Panel, VideoWriter, compose, write_poster

FREE_COLOUR = 7  # grey (tab10): the trail of a method without handles outside its noise window
__all__ = ["ReproductionError"]  # raised here, defined with the task contract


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


def _call_colours(handles: np.ndarray, n_steps: int, execute_steps: int) -> np.ndarray:
    """Colour of the position after each step 0..n_steps: the handle of the call that made the step."""
    calls = np.maximum(np.arange(n_steps + 1) - 1, 0) // execute_steps
    handles = np.asarray(handles, dtype=np.int64)
    return handles[np.minimum(calls, len(handles) - 1)] if len(handles) else np.zeros(n_steps + 1, dtype=np.int64)


# --- free episodes ---------------------------------------------------------------------------

def episode_track(task: Task, sim, steps: pd.DataFrame, episode_row, execute_steps: int) -> Track:
    """One stored free episode, as the task replays it, its trail coloured by the handle of each step's call."""
    states, xy, caption = task.replay_episode(sim, steps, episode_row)
    colours = _call_colours(episode_row.handles, len(states) - 1, execute_steps)
    return Track(states, np.asarray(xy), colours, caption)


# --- branches of a matched state ---------------------------------------------------------------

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


def branch_clip(ck: Checkpoint, task: Task, evaluation: Evaluation, rows: pd.DataFrame, intervene_meta: dict,
                sim) -> Clip:
    """The prefix and the primary branches (one per handle, or per noise stream) of one matched state,
    re-simulated on `sim` and checked against the state's stored rows."""
    first = rows.iloc[0]
    seed, window = int(intervene_meta["seed"]), int(intervene_meta["window"])
    episode, decision_call = int(first.episode), int(first.decision_call)
    changed, control = intervention_kind(ck)
    K, execute = ck.cfg.model.n_handles, ck.cfg.data.execute_steps
    label = task.pair_outcome_prefix or task.outcome_name

    runner = Rollouts(ck, seed, sim)
    state = runner.initial(np.array([episode]))
    sim.restore(state.env)
    prefix = [task.drawables(sim)[0]]
    prefix_calls = CallLog()
    state = runner.run(state, calls_log=prefix_calls, stop_at_call=np.array([decision_call]),
                       on_step=lambda live: prefix.append(task.drawables(sim)[0]))
    P = len(prefix) - 1  # prefix env steps
    _check_prefix(first, decision_call, int(task.episode_steps(state.env)[0]))
    iv = _primary_branches(ck, decision_call, window)
    branches = state.take(np.zeros(K, dtype=np.int64))
    calls, history, observed = CallLog(), [], []

    def record(live: int) -> None:
        history.append(task.drawables(sim))
        observed.append(sim.observation()[:, sim.POSITION].copy())

    final = runner.run(branches, intervention=iv, calls_log=calls, on_step=record)
    outcomes, success, steps = task.outcomes(final.env), task.success(final.env), task.episode_steps(final.env)
    expected: dict[int, tuple[str, bool, int]] = {}
    for r in rows[rows.intervention == changed].itertuples():
        expected.setdefault(int(r.handle_a), (getattr(r, f"{label}_a"), bool(r.success_a), int(r.steps_a)))
        expected.setdefault(int(r.handle_b), (getattr(r, f"{label}_b"), bool(r.success_b), int(r.steps_b)))
    for k, (outcome, ok, n) in sorted(expected.items()):
        got = (outcomes[k], bool(success[k]), int(steps[k]))
        if got != (outcome, ok, n):
            raise ReproductionError(
                f"state {int(first.state_id)}, branch {k}: the checkpoint gives {label} {got[0]}, success {got[1]}, "
                f"{got[2]} steps; the table stores {label} {outcome}, success {ok}, {n} steps (is this the "
                "checkpoint that made the table, on the same kind of CPU?)")
    path_column = task.pair_path_column
    if path_column in rows.columns:
        for r in rows[(rows.intervention == control) & rows[path_column].notna()].itertuples():
            k = int(r.handle_a)
            mine = np.asarray([observed[t][k] for t in range(int(steps[k]) - P)], dtype=np.float32)
            if not np.array_equal(mine.reshape(-1), np.asarray(getattr(r, path_column), dtype=np.float32)):
                raise ReproductionError(f"state {int(first.state_id)}, branch {k}: the re-simulated path differs "
                                        "from the stored path")
    prefix_xy = task.trail(sim, np.asarray(prefix))
    prefix_handles, branch_handles = calls_handles(prefix_calls, 1)[0], calls_handles(calls, K)
    window_steps = (P + 1, P + window * execute)
    tracks = []
    for k in range(K):
        n_k = int(steps[k]) - P
        states = prefix + [history[t][k] for t in range(n_k)]
        tail = task.trail(sim, np.asarray([history[t][k] for t in range(n_k)])) if n_k else np.zeros((0, 2))
        xy = np.concatenate([prefix_xy, tail.reshape(-1, 2)])
        colours, text = _branch_colours_and_label(ck, k, np.concatenate([prefix_handles, branch_handles[k]]),
                                                  P + n_k, window_steps, window)
        tracks.append(Track(states, xy, colours, f"{text} | {task.describe(final.env, k)}",
                            window_steps=window_steps))
    where = evaluation.columns.get("backend", task.name)
    header = (f"{ck.cfg.method} seed {ck.cfg.seed} | {where} | state {int(first.state_id)} ({first.decision_rule}) | "
              f"episode {episode} | decision: call {decision_call}, step {P}")
    return Clip(tracks, header, shared_prefix=P + 1,
                meta={"state_id": int(first.state_id), "episode": episode, "decision_call": decision_call,
                      "decision_step": P, "window": window, "outcomes": outcomes})


def calls_handles(log: CallLog, n_rows: int) -> list[np.ndarray]:
    """Per batch row, the handle of each of its policy calls in order."""
    if not log.row:
        return [np.zeros(0, dtype=np.int64)] * n_rows
    rows, calls, handles = (np.concatenate(x) for x in (log.row, log.call, log.handle))
    return [handles[rows == r][np.argsort(calls[rows == r], kind="stable")] for r in range(n_rows)]


# --- drawing -----------------------------------------------------------------------------------

def render_clip(clip: Clip, draw, on_frame=None) -> list[np.ndarray]:
    """The frames of a clip (`clip_frames`), as a list."""
    frames = []
    for frame in clip_frames(clip, draw):
        frames.append(frame)
        if on_frame is not None:
            on_frame()
    return frames


def clip_frames(clip: Clip, draw):
    """The frames of a clip, one at a time. `draw(state, trail_xy, trail_colours)` pictures one panel; a panel
    whose track has ended holds its last picture, and the shared prefix is drawn once per frame."""
    n_frames = max(t.length for t in clip.tracks)
    last = [None] * len(clip.tracks)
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
        yield compose(panels, header)


def scene_of(task: Task, sim, opts) -> tuple:
    """(draw, close) of the task's own scene, or the trail of its positions on a plain canvas."""
    own = task.scene(sim, opts.width, opts.height, opts.camera, opts.links)
    if own is not None:
        return own
    from tasks.scenes import PositionScene

    scene = PositionScene(task.position_bounds, opts.width, opts.height)
    return (lambda d, xy, c: scene.frame(xy, c)), scene.close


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


MAX_FRAMES = 10_000  # frames of one video (a 1000-step crossing flow held 5 frames a step: 5005)


def check_frames(n_frames: int, what: str) -> None:
    if n_frames > MAX_FRAMES:
        raise ConfigError(f"{what} would make a video of {n_frames} frames, over the limit of {MAX_FRAMES}; is the "
                          "table as slfm wrote it?")


def _write(clip: Clip, draw, stem: Path, opts: VideoOptions, progress: bool, label: str) -> dict[str, Path]:
    """The clip's MP4, poster and GIF, its frames streamed to the encoder as they are drawn."""
    n_frames = max(t.length for t in clip.tracks)
    check_frames(n_frames, label)
    poster_at = clip.poster_frame % n_frames
    named = lambda ext: stem.parent / f"{stem.name}.{ext}"  # noqa: E731 (stems may hold dots)
    bar, task = _progress(progress, n_frames, label)
    with bar, VideoWriter(named("mp4"), opts.fps, n_frames, named("gif") if opts.gif else None) as writer:
        for i, frame in enumerate(clip_frames(clip, draw)):
            writer.append(frame)
            if i == poster_at:
                poster = frame
            bar.advance(task)
    out = {"mp4": named("mp4"), "poster": write_poster(poster, named("png"))}
    if opts.gif:
        out["gif"] = named("gif")
    return out


def render_episodes(task: Task, evaluation: Evaluation, episodes: pd.DataFrame, steps: pd.DataFrame,
                    execute_steps: int, which: list[int], out_dir: Path, prefix: str, opts: VideoOptions,
                    progress: bool = True) -> list[dict[str, Path]]:
    """One clip per chosen episode of a deployment (episodes and steps tables of one run)."""
    known = set(episodes.episode.tolist())
    missing = [e for e in which if e not in known]
    if missing:
        raise ConfigError(f"episode(s) {missing[:5]} are not in the table (it holds {len(known)} episodes)")
    _check_finite(steps[steps.episode.isin(which)])
    sim = evaluation.make()
    draw, close = scene_of(task, sim, opts)
    written = []
    try:
        by_episode = dict(tuple(steps.groupby("episode", sort=False)))
        for e in which:
            row = next(episodes[episodes.episode == e].itertuples())
            track = episode_track(task, sim, by_episode.get(e, steps.iloc[0:0]), row, execute_steps)
            header = f"{row.method} seed {row.seed} | {getattr(row, 'backend', task.name)} | eval seed {row.eval_seed}"
            written.append(_write(Clip([track], header), draw, out_dir / f"{prefix}-e{e}", opts, progress,
                                  f"episode {e}"))
    finally:
        close()
        sim.close()
    return written


def _check_finite(steps: pd.DataFrame) -> None:
    """The per-step rows a clip replays hold numbers: a NaN there is the table's, not the policy's."""
    for column in steps.columns:
        values = steps[column]
        if pd.api.types.is_float_dtype(values) and not np.isfinite(values.to_numpy()).all():
            bad = steps[~np.isfinite(values.to_numpy())].iloc[0]
            raise ConfigError(f"the steps table holds a non-finite {column} (NaN or inf) at episode "
                              f"{int(bad.episode)}, step {int(bad.step)}: it is not as slfm deploy wrote it")


def render_branches(ck: Checkpoint, task: Task, evaluation: Evaluation, table: pd.DataFrame, meta: dict,
                    state_ids: list[int], rule: str | None, out_dir: Path, prefix: str, opts: VideoOptions,
                    progress: bool = True) -> list[dict[str, Path]]:
    """One branch clip per chosen matched state of an intervention table."""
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
    K = ck.cfg.model.n_handles
    chosen = of_rule[of_rule.state_id.isin(state_ids)]
    for column in ("handle_a", "handle_b"):
        values = pd.to_numeric(chosen[column], errors="coerce")
        bad = chosen[~values.between(-1, K - 1) | (values != values.round())]
        if len(bad):
            raise ConfigError(f"state {int(bad.state_id.iloc[0])}: {column} {bad[column].iloc[0]} is not a branch "
                              f"of this checkpoint (-1 or a handle 0..{K - 1}); the table does not match it")
    sim = evaluation.make()
    draw, close = scene_of(task, sim, opts)
    written = []
    rule_tag = rule.replace(">=", "").replace(".", "p")  # depth>=-0.15 -> depth-0p15
    try:
        for s in state_ids:
            clip = branch_clip(ck, task, evaluation, of_rule[of_rule.state_id == s], meta, sim)
            written.append(_write(clip, draw, out_dir / f"{prefix}-{rule_tag}-state{s}", opts, progress,
                                  f"state {s}"))
    finally:
        close()
        sim.close()
    return written


def record_path(mp4: Path) -> Path:
    """Where a video's record of its source tables lies: `NAME.json` beside `NAME.mp4`."""
    return mp4.with_suffix(".json")


def record_sources(written: list[dict[str, Path]], sources: list[Path]) -> list[dict[str, Path]]:
    """Write beside each video the digests of the tables it was rendered from (atomically), so that a report
    shows it only while those tables are the ones in its folders."""
    import json

    from slfm_cli.core.tables import table_digest, write_text

    record = json.dumps({"rendered_from": {p.name: table_digest(p) for p in sources}}, sort_keys=True)
    for files in written:
        target = record_path(files["mp4"])
        write_text(target, record)
        files["record"] = target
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
    """Refuse to re-simulate a table's branches with a checkpoint of another run: another config, or (tables
    that record it) other weights."""
    import json

    stored = meta.get("config")
    mine = json.loads(json.dumps(ck.cfg.to_dict()))  # as the table stored it (tuples become lists)
    if isinstance(stored, dict):
        stored = with_defaults(stored)  # keys added since the table was made
    if stored is not None and stored != mine:
        keys = changed_keys(stored, mine) if isinstance(stored, dict) else []
        raise ConfigError(f"the checkpoint is not the run that made {table} (its config differs at "
                          f"{', '.join(keys[:4]) or 'some key'})")
    recorded, weights = meta.get("checkpoint_sha256"), getattr(ck, "sha256", None)
    if isinstance(recorded, str) and weights is not None and recorded != weights:
        raise ConfigError(f"the checkpoint is not the one that made {table}: its weights differ from the ones "
                          "the table records (another training of the same config?)")


# --- route control -------------------------------------------------------------------------------

def control_track(ck: Checkpoint, task: Task, row, control_meta: dict, sim) -> Track:
    """The stored held-out rollout of one reached target's schedule (`path_episode`), re-simulated on
    its stream and checked against the stored path."""
    from .control import fixed_draws, row_plans
    from .rollout import OpenLoopSchedule

    every, seed = int(control_meta["every"]), int(control_meta["seed"])
    plans = row_plans(row)
    per_call = np.repeat(plans.handles, every, axis=1).T  # (calls, 1)
    noise = None if plans.noise is None else np.repeat(plans.noise, every, axis=1).transpose(1, 0, 2)
    runner = Rollouts(ck, seed, sim)
    state = runner.initial(np.array([int(row.path_episode)]))
    sim.restore(state.env)
    states, observed = [task.drawables(sim)[0]], [sim.observation()[0, sim.POSITION].copy()]

    def record(live: int) -> None:
        states.append(task.drawables(sim)[0])
        observed.append(sim.observation()[0, sim.POSITION].copy())

    calls = CallLog()
    zero_noise, fixed_handle_draw, fixed_tail = fixed_draws(
        control_meta.get("source_noise", "stream"), control_meta.get("interface", "handle"),
        getattr(row, "tail_noise", "stream"))  # a table made before the column sampled the calls after the slots
    schedule = OpenLoopSchedule(per_call, zero_noise, noise, fixed_handle_draw, fixed_tail)
    final = runner.run(state, schedule=schedule, calls_log=calls, on_step=record)
    stored = np.asarray(row.path, dtype=np.float32).reshape(-1, 2)
    outcome = task.outcomes(final.env)[0]
    if not np.array_equal(np.asarray(observed, dtype=np.float32), stored) or outcome != row.target:
        raise ReproductionError(f"target {row.target}: re-simulating schedule {row.schedule} on stream episode "
                                f"{int(row.path_episode)} does not give the stored path ({task.outcome_name} "
                                f"{outcome}); is this the checkpoint that made the table, on the same kind of CPU?")
    n = len(states) - 1
    colours = _call_colours(calls_handles(calls, 1)[0], n, ck.cfg.data.execute_steps)
    return Track(states, task.trail(sim, np.asarray(states)), colours,
                 f"target {row.target} | schedule {row.schedule} (every {every} calls) | "
                 f"stream {int(row.path_episode)}")


def _check_schedule(ck: Checkpoint, row) -> None:
    """A control row's schedule as this checkpoint can follow it: whole handles in [-1, K), one per slot."""
    from .control import row_plans

    K = ck.cfg.model.n_handles
    try:
        handles = row_plans(row).handles
    except (ValueError, TypeError):
        handles = None
    if handles is None or ((handles < -1) | (handles >= K)).any():
        raise ConfigError(f"target {row.target}: schedule {row.schedule!r} is not a schedule of this checkpoint's "
                          f"handles (one digit 0..{K - 1} per slot); the table does not match it")


def render_control(ck: Checkpoint, task: Task, evaluation: Evaluation, table: pd.DataFrame, meta: dict,
                   targets: list[str] | None, out_dir: Path, prefix: str, opts: VideoOptions,
                   progress: bool = True) -> list[dict[str, Path]]:
    """One clip per reached target of a route-control table (open-loop searches)."""
    control_meta = meta["control"]
    if meta.get("ppo") is not None:
        raise ConfigError("a PPO selector's rollouts depend on its network, which the table does not store: "
                          "render the exhaustive or CEM tables")
    if targets is not None and task.outcome_labels:
        unknown = [x for x in targets if x not in task.outcome_labels]
        if unknown:
            raise ConfigError(f"--targets: {', '.join(unknown[:5])} is not a {task.outcome_name} of {task.name} "
                              f"(e.g. {', '.join(task.outcome_labels[:3])})")
    reached = table[table.path_episode >= 0]
    chosen = reached if targets is None else reached[reached.target.isin(targets)]
    if targets is not None and len(chosen) < len(targets):
        missing = sorted(set(targets) - set(chosen.target))
        raise ConfigError(f"target(s) {', '.join(missing[:5])} were not reached on a held-out stream (no rollout "
                          "to show)")
    if chosen.empty:
        raise ConfigError("no target was reached on a held-out stream: no rollout to show")
    for row in chosen.itertuples():
        _check_schedule(ck, row)
    sim = evaluation.make()
    draw, close = scene_of(task, sim, opts)
    written = []
    try:
        for row in chosen.itertuples():
            track = control_track(ck, task, row, control_meta, sim)
            header = (f"{ck.cfg.method} seed {ck.cfg.seed} | {evaluation.columns.get('backend', task.name)} | "
                      f"route control ({control_meta['search']})")
            written.append(_write(Clip([track], header), draw, out_dir / f"{prefix}-{row.target}", opts, progress,
                                  f"target {row.target}"))
    finally:
        close()
        sim.close()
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
    n_steps = int(paths.step.max())
    check_frames((n_steps + 1) * CROSSING_HOLD, f"a crossing flow of {n_steps} Euler steps")
    groups = list(paths.groupby(["state", "kind"], sort=True))
    side = min(opts.width, opts.height)
    scenes = [CrossingScene(g, side, side) for _, g in groups]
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
