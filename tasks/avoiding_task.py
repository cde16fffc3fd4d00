"""D3IL Avoiding through the task contract (slfm_cli/core/task_contract.py): its demonstrations, its simulator
backends (tasks/avoiding.py), the route as the outcome and the same-prefix protocol's decision rules.

Decision rules (`--decision`): `band`, the first call whose observed TCP y lies in the pre-obstacle band
[-0.30, -0.02] (the paper's wording; the start y = -0.28 lies in it, so with the default entropy threshold
0.5 this is usually the first call); `depth` (one rule per y of `--depths`), the first call whose observed y
reaches y, so the prefix reaches that far into the course (entropy threshold 0 by default: the depth alone
defines the decision, and a threshold would pick other states for a method with a handle prior than for one
without)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from slfm_cli.core.config import ConfigError, RunConfig
from slfm_cli.core.data import Dataset, Episode, episodes_to_dataset
from slfm_cli.core.tables import BOOL, FLOAT
from slfm_cli.core.task_contract import (
    DecisionRule,
    Evaluation,
    PairContext,
    ProtocolSetting,
    Replay,
    Task,
    refuse_options,
)

BAND = (-0.30, -0.02)
DECISIONS = ("band", "depth")
# Default entropy threshold (fraction of ln K) per rule family (see the module docstring).
DEFAULT_ENTROPY_THRESHOLD = {"band": 0.5, "depth": 0.0}


class AvoidingTask(Task):
    name = "avoiding"
    label = "D3IL Avoiding"
    obs_dim = 4  # [des_x, des_y, c_x, c_y]
    act_dim = 2  # change of the commanded position
    outcome_name = "route"
    metrics = ("collision",)
    episode_schema = {"collision": BOOL}
    step_schema = {"x": FLOAT, "y": FLOAT}
    pair_schema = {"future_sep_m": FLOAT}
    default_episodes = 480  # the paper's evaluation
    horizon = 250  # tasks.avoiding.MAX_STEPS

    @property
    def outcome_labels(self) -> tuple[str, ...]:
        return tuple(f"{a}{b}{c}" for a in range(2) for b in range(3) for c in range(4))

    def defaults(self) -> dict[str, Any]:
        # A 3-frame history consistent with the simulator (re-simulated actual positions)
        # is what gave route diversity in early runs; 4-step chunks executed open-loop.
        return {"data": {"obs_history": 3, "action_chunk": 4, "execute_steps": 4, "resimulate": True}}

    def resolve(self, cfg: RunConfig, data_root: Path | None) -> RunConfig:
        """The config with env.backend resolved ("auto" -> d3il when D3IL's model files are found)."""
        from tasks.data_root import d3il_models_dir

        backend = cfg.env.backend
        if backend == "auto":
            # the scripted demonstrator is generated on the point mass, so it trains for it
            found = d3il_models_dir(data_root).is_dir() and cfg.data.source != "scripted"
            backend = "d3il" if found else "pointmass"
        if backend == "none":
            raise ConfigError("env.backend 'none' has no Avoiding simulator (choose d3il | pointmass)")
        if backend == "d3il" and cfg.data.source == "scripted":
            raise ConfigError("data.source=scripted is generated on the point mass: use env.backend=pointmass")
        data = cfg.data
        if backend == "d3il":
            # the recordings are the Panda's own positions: nothing to re-simulate
            data = dataclasses.replace(data, resimulate=False)
        return dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, backend=backend), data=data)

    def demos(self, cfg: RunConfig, data_root: Path | None):
        from tasks.avoiding_data import load_avoiding_demos, scripted_demos
        from tasks.data_root import avoiding_data_dir

        if cfg.data.source == "scripted":
            return scripted_demos(cfg.data.n_demos, cfg.seed)
        if cfg.data.source != "real":
            raise ConfigError(f"unknown avoiding data source '{cfg.data.source}' (real | scripted)")
        return load_avoiding_demos(avoiding_data_dir(data_root), resimulate=cfg.data.resimulate)

    def smallest_run(self, folder: Path) -> dict[str, Any]:
        """The built-in data's smallest run (no files)."""
        return {**super().smallest_run(folder), "data": {"source": "scripted", "n_demos": 24},
                "env": {"backend": "pointmass"}}

    def dataset(self, cfg: RunConfig, data_root: Path | None) -> Dataset:
        episodes = [Episode(obs=d.obs, actions=d.actions) for d in self.demos(cfg, data_root)]
        return episodes_to_dataset(episodes, cfg.data.obs_history, cfg.data.action_chunk)

    # -- evaluation ------------------------------------------------------------------------------
    def evaluation(self, cfg: RunConfig, options: dict[str, Any], data_root: Path | None) -> Evaluation:
        """The checkpoint's backend and obstacle radius unless `backend` / `l3_radius` say otherwise (another
        backend than the training one needs `allow_backend_change`); tables of another setting carry a tag."""
        from tasks.avoiding import evaluation_backend, make_physics

        refuse_options(self.name, options, ("backend", "l3_radius", "allow_backend_change"))
        name, radius = evaluation_backend(cfg.env.backend, cfg.env.l3_radius, options.get("backend"),
                                          options.get("l3_radius"), bool(options.get("allow_backend_change")))
        trained = "pointmass" if cfg.env.backend == "auto" else cfg.env.backend
        tag = ("" if name == trained else f"-on-{name}") + ("" if radius == cfg.env.l3_radius else f"-r{radius:g}")
        return self.on_physics(make_physics(name, radius, data_root), tag, owned=True)

    def trained_setting(self, cfg: RunConfig) -> dict[str, Any]:
        from tasks.avoiding import evaluation_backend

        backend, radius = evaluation_backend(cfg.env.backend, cfg.env.l3_radius)
        return {"backend": backend, "l3_radius": radius}

    def stored_evaluation(self, meta: dict[str, Any], rows) -> dict[str, Any]:
        first = lambda key: rows[key].iloc[0] if key in rows.columns and len(rows) else meta.get(key)  # noqa: E731
        return {"backend": str(first("backend")), "l3_radius": float(first("l3_radius")),
                "allow_backend_change": True}

    def replay(self, sequences: Path | None, options: dict[str, Any],
               data_root: Path | None) -> Callable[[], Replay]:
        """Commanded-position sequences (the demonstrations' recorded setpoints, or a user's table of columns
        episode, step, des_x, des_y) sent from reset on a backend (`backend`: d3il | pointmass | auto, d3il when
        its model files are found; `l3_radius`), all in one batch."""
        from slfm_cli.core.config import BACKENDS, L3_RADII
        from tasks.avoiding import make_physics
        from tasks.avoiding_data import load_avoiding_demos
        from tasks.avoiding_replay import read_setpoints, replay, setpoints_from_table
        from tasks.data_root import avoiding_data_dir, d3il_models_dir

        refuse_options(self.name, options, ("backend", "l3_radius"))
        backend, radius = options.get("backend") or "auto", options.get("l3_radius") or 0.025
        if backend not in (*BACKENDS, "auto"):
            raise ConfigError(f"--backend must be one of {', '.join(BACKENDS)} or auto, got '{backend}'")
        if radius not in L3_RADII:
            raise ConfigError(f"--l3-radius must be one of {L3_RADII}, got {radius}")
        if sequences is not None:  # a bad table is refused before the simulator is built
            episodes, commanded = setpoints_from_table(read_setpoints(sequences))
            names, source = [str(e) for e in episodes], sequences.stem
        if backend == "auto":
            backend = "d3il" if d3il_models_dir(data_root).is_dir() else "pointmass"
        physics = make_physics(backend, radius, data_root)  # refuses missing or altered model files first
        try:
            if sequences is None:
                loaded = load_avoiding_demos(avoiding_data_dir(data_root))
                names, commanded, source = [d.name for d in loaded], [d.commanded for d in loaded], "demos"
        except BaseException:
            physics.close()
            raise

        def run() -> Replay:
            try:
                steps, episodes_df = replay(physics, commanded)
            finally:
                physics.close()
            episodes_df.insert(1, "name", names)
            meta = {"backend": backend, "l3_radius": radius, "source": str(sequences) if sequences else "demos"}
            summary = (f"replayed {len(episodes_df)} sequences on {backend}: success "
                       f"{episodes_df.success.mean():.3f}, collisions {int(episodes_df.collision.sum())}"
                       + (f", unstable {int(episodes_df.unstable.sum())} (the simulator found a step unstable: "
                          "failed)" if episodes_df.unstable.any() else ""))
            return Replay(steps, episodes_df, meta, f"{source}-{backend}-r{radius:g}", summary)

        return run

    def on_physics(self, physics, tag: str = "", owned: bool = False) -> Evaluation:
        """The evaluation on a backend's physics (closed with the evaluation when `owned`)."""
        from tasks.avoiding import MAX_STEPS, AvoidingEnv

        columns = {"backend": physics.name, "l3_radius": physics.l3_radius}
        return Evaluation(make=lambda: AvoidingEnv(1, physics), columns=columns, protocol_columns=columns,
                          meta=columns, tag=tag, horizon=MAX_STEPS, release=physics.close if owned else lambda: None)

    def outcomes(self, state) -> list[str]:
        from tasks.avoiding import route_string

        return [route_string(d) for d in state.route_digits]

    def success(self, state) -> np.ndarray:
        return state.success.copy()

    def episode_columns(self, state, episodes: np.ndarray, evaluation: Evaluation) -> dict[str, Any]:
        return {"success": state.success.copy(), "collision": state.collision.copy(), "steps": state.steps.copy(),
                "route": self.outcomes(state), "unstable": state.unstable.copy()}

    def step_columns(self, frames: np.ndarray) -> dict[str, np.ndarray]:
        return {"des_x": frames[:, 0], "des_y": frames[:, 1], "x": frames[:, 2], "y": frames[:, 3]}

    def protocol(self, options: dict[str, Any]) -> ProtocolSetting:
        refuse_options(self.name, options, ("decision", "depths"))
        decision = options.get("decision") or "band"
        depths = parse_depths(options.get("depths") or "", decision)
        if decision == "band":
            rules = (DecisionRule("band", math.nan, _in_band, _before_band_end),)
        else:
            rules = tuple(DecisionRule(f"depth>={y:g}", float(y), _reached(y)) for y in depths)
        return ProtocolSetting(rules=rules, options={"decision": decision, "depths": depths},
                               tag="" if decision == "band" else f"-{decision}",
                               entropy_threshold=DEFAULT_ENTROPY_THRESHOLD[decision], n_states=64,
                               candidates_per_state=4, chunk=40,
                               hint="lower --entropy-threshold or raise --candidates")

    def state_key(self, prefix, row: int) -> bytes:
        return (np.ascontiguousarray(prefix.history[row]).tobytes()
                + np.ascontiguousarray(prefix.env.commanded[row]).tobytes())

    def pair_row(self, pair: PairContext) -> dict[str, Any]:
        return {**pair.state_columns(), "route_at_decision": pair.outcome_at_decision,
                **pair.intervention_columns(), "route_a": pair.outcome_a, "route_b": pair.outcome_b,
                "success_a": pair.success_a, "success_b": pair.success_b, "steps_a": pair.steps_a,
                "steps_b": pair.steps_b, "future_sep_m": pair.separation(), "first_chunk_gap": pair.chunk_gap,
                "path": pair.path_a() if pair.keep_path else None}


    # -- rendering ------------------------------------------------------------------------------
    pair_outcome_prefix = "route"

    def drawables(self, sim) -> list:
        """The backend's state rows (D3IL's scene sets them into its model; the point mass draws their TCP)."""
        return list(sim.snapshot().physics.copy())

    def trail(self, sim, drawables: np.ndarray) -> np.ndarray:
        """The TCP after each step, as the scene draws it (D3IL observes it one step stale; the picture does not)."""
        rows = np.asarray(drawables)
        layout = getattr(sim.physics, "layout", None)
        if layout is not None:
            return rows[:, layout.tcp][:, :2].copy()
        return sim.physics.observed_xy(rows)

    def describe(self, state, row: int) -> str:
        from tasks.avoiding import MAX_STEPS

        outcome = ("success" if state.success[row] else "unstable" if state.unstable[row]
                   else "timeout" if state.steps[row] >= MAX_STEPS else "collision")
        return f"{self.outcomes(state)[row]} | {outcome}"

    def replay_episode(self, sim, steps, episode_row) -> tuple[list, np.ndarray, str]:
        """Replay a free episode's stored commanded positions (`des_x`, `des_y`) on the backend, one per env step;
        each replayed observed TCP must equal the stored one, and the replay must end as the table says."""
        from slfm_cli.core.task_contract import ReproductionError, _stored_steps

        ep = _stored_steps(steps, episode_row)
        sim.restore(sim.initial_state(np.array([int(episode_row.episode)])))
        states = [sim.snapshot().physics[0].copy()]
        stored = ep[["x", "y"]].to_numpy()
        for t, setpoint in enumerate(ep[["des_x", "des_y"]].to_numpy()):
            sim.step_to(setpoint[None])
            state = sim.snapshot()
            if not np.allclose(state.observed[0], stored[t], rtol=0.0, atol=1e-9):
                raise ReproductionError(
                    f"episode {episode_row.episode}, step {t + 1}: replaying the stored commands on the "
                    f"{sim.physics.name} backend gives position {state.observed[0].round(6).tolist()}, the table "
                    f"stores {stored[t].round(6).tolist()} (another backend, radius or simulator version?)")
            states.append(state.physics[0].copy())
        final = sim.snapshot()
        if int(final.steps[0]) != int(episode_row.steps) or bool(final.success[0]) != bool(episode_row.success):
            raise ReproductionError(f"episode {episode_row.episode}: the replay ends after {int(final.steps[0])} "
                                    f"steps (success {bool(final.success[0])}); the table says "
                                    f"{int(episode_row.steps)} (success {bool(episode_row.success)})")
        outcome = ("success" if episode_row.success else "collision" if episode_row.collision
                   else "unstable" if getattr(episode_row, "unstable", False) else "timeout")
        return states, self.trail(sim, np.asarray(states)), (f"episode {episode_row.episode} | route "
                                                             f"{episode_row.route} | {outcome}")

    def scene(self, sim, width: int, height: int, camera: str, links: bool | None = None):
        from tasks import scenes

        if sim.physics.name == "d3il":
            scene = scenes.D3ILScene(sim.physics, width, height, camera, links)
            return (lambda s, xy, c: scene.frame(s, xy, c)), scene.close
        scene = scenes.TopDownScene(getattr(sim.physics, "l3_radius", 0.025), width, height)
        return (lambda s, xy, c: scene.frame(xy[-1], xy, c)), scene.close


def _y(state) -> np.ndarray:
    """The observed TCP y of every row's latest observation frame."""
    return state.history[:, -1, 3]


def _in_band(state) -> np.ndarray:
    y = _y(state)
    return (y >= BAND[0]) & (y <= BAND[1])


def _before_band_end(state) -> np.ndarray:
    return _y(state) <= BAND[1]


def _reached(depth: float):
    return lambda state: _y(state) >= depth


def parse_depths(text: str, decision: str) -> tuple[float, ...]:
    """`--depths Y1,Y2,...`: increasing y values before the finish line (decision rule `depth` only)."""
    from tasks.avoiding import SUCCESS_Y

    if decision not in DECISIONS:
        raise ConfigError(f"--decision must be one of {', '.join(DECISIONS)}, got '{decision}'")
    if decision == "band":
        if text.strip():
            raise ConfigError("--depths needs --decision depth")
        return ()
    try:
        depths = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise ConfigError(f"--depths must be comma-separated numbers, got '{text}'") from None
    if not depths:
        raise ConfigError("--decision depth needs --depths Y1,Y2,... (e.g. -0.25,-0.05,0.2)")
    if any(not math.isfinite(y) for y in depths) or list(depths) != sorted(set(depths)):
        raise ConfigError(f"--depths must be finite and strictly increasing, got '{text}'")
    if depths[-1] >= SUCCESS_Y:
        raise ConfigError(f"--depths: {depths[-1]:g} is at or past the finish line y = {SUCCESS_Y:g}")
    return depths
