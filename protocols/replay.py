"""Open-loop replay of commanded-position sequences on an Avoiding backend.

How a user checks an environment against D3IL's: every sequence of absolute commanded
positions (x, y; z and orientation held as D3IL's evaluation holds them) is sent from reset,
one setpoint per env step, all sequences in one batch. An episode stops at its done step
(success, collision or the step limit) or when its setpoints run out.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from slfm_cli.core.data import DataError
from tasks.avoiding import AvoidingEnv

SETPOINT_COLUMNS = ("episode", "step", "des_x", "des_y")


def read_setpoints(path: Path) -> pd.DataFrame:
    """A user's setpoint Parquet file (any writer; no slfm metadata needed)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not Path(path).is_file():
        raise DataError(f"setpoint file not found (or not a file): {path}")
    try:
        return pq.read_table(path).to_pandas()
    except (OSError, pa.ArrowInvalid) as exc:
        raise DataError(f"cannot read setpoint file {path}: {exc}") from None


def setpoints_from_table(df: pd.DataFrame) -> tuple[list[int], list[np.ndarray]]:
    """Episode ids and (T_i, 2) setpoint arrays from a table with SETPOINT_COLUMNS."""
    missing = [c for c in SETPOINT_COLUMNS if c not in df.columns]
    if missing:
        raise DataError(f"setpoint table lacks column(s) {', '.join(missing)} (needs {', '.join(SETPOINT_COLUMNS)})")
    if len(df) == 0:
        raise DataError("setpoint table has no rows")
    xy = df[["des_x", "des_y"]].to_numpy(dtype=np.float64)
    if not np.isfinite(xy).all():
        raise DataError("setpoint table has non-finite des_x/des_y values")
    episodes, sequences = [], []
    for episode, group in df.groupby("episode", sort=True):
        steps = group["step"].to_numpy()
        if not np.array_equal(np.sort(steps), np.arange(len(steps))):
            raise DataError(f"setpoint table: episode {episode} has steps that are not 0..{len(steps) - 1}")
        order = np.argsort(steps)
        episodes.append(int(episode))
        sequences.append(group[["des_x", "des_y"]].to_numpy(dtype=np.float64)[order])
    return episodes, sequences


def replay(physics, sequences: Sequence[np.ndarray]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(per-step, per-episode) tables of replaying each (T_i, 2) sequence from reset, batched.

    `step` is the index of the env step (0-based) and each per-step row describes the
    episode after it; `steps` of an episode counts the steps it took.
    """
    n = len(sequences)
    lengths = np.array([len(s) for s in sequences])
    longest = int(lengths.max())
    # finished sequences hold their last setpoint; their rows are inactive anyway
    padded = np.stack([np.pad(s, ((0, longest - len(s)), (0, 0)), mode="edge") for s in sequences])
    env = AvoidingEnv(n, physics)
    rows = []
    for t in range(longest):
        active = env.live() & (t < lengths)
        if not active.any():
            break
        result = env.step_to(padded[:, t], active=active)
        idx = np.flatnonzero(active)
        routes = env.routes()
        rows.append(pd.DataFrame({"episode": idx, "step": t, "obs_x": result.obs[idx, 2],
                                  "obs_y": result.obs[idx, 3], "done": result.done[idx],
                                  "success": result.success[idx], "route": [routes[i] for i in idx]}))
    steps = pd.concat(rows, ignore_index=True).sort_values(["episode", "step"], kind="stable")
    episodes = pd.DataFrame({"episode": np.arange(n), "setpoints": lengths, "steps": env.steps(),
                             "done": env.done(), "success": env.success(), "collision": env.collision(),
                             "route": env.routes(), "backend": physics.name, "l3_radius": physics.l3_radius})
    return steps.reset_index(drop=True), episodes
