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
    except (OSError, pa.ArrowException) as exc:
        raise DataError(f"cannot read setpoint file {path}: {str(exc).splitlines()[0][:200]}") from None


def _integer_column(df: pd.DataFrame, name: str) -> np.ndarray:
    """Column name as int64, refusing missing values and anything but integers (floats only if whole)."""
    column = df[name]
    if column.isna().any():
        raise DataError(f"setpoint table: column '{name}' has {int(column.isna().sum())} missing (null/NaN) "
                        "value(s); every row needs one")
    if pd.api.types.is_bool_dtype(column) or not pd.api.types.is_numeric_dtype(column):
        raise DataError(f"setpoint table: column '{name}' must hold integers, not {column.dtype} values")
    values = column.to_numpy()
    if values.dtype.kind == "f":
        if not (np.isfinite(values) & (values == np.round(values)) & (np.abs(values) < 2.0**53)).all():
            raise DataError(f"setpoint table: column '{name}' must hold integers, found non-integral values")
    elif values.dtype.kind == "u" and (values > np.iinfo(np.int64).max).any():
        raise DataError(f"setpoint table: column '{name}' holds values beyond int64")
    return values.astype(np.int64)


def _float_column(df: pd.DataFrame, name: str) -> np.ndarray:
    column = df[name]
    if pd.api.types.is_bool_dtype(column) or not pd.api.types.is_numeric_dtype(column):
        raise DataError(f"setpoint table: column '{name}' must hold numbers, not {column.dtype} values")
    values = column.to_numpy(dtype=np.float64, na_value=np.nan)
    if not np.isfinite(values).all():
        raise DataError(f"setpoint table has non-finite des_x/des_y values (in '{name}')")
    return values


def setpoints_from_table(df: pd.DataFrame) -> tuple[list[int], list[np.ndarray]]:
    """Episode ids and (T_i, 2) setpoint arrays from a table with SETPOINT_COLUMNS.

    Every row counts: episode and step must be integers in every row (a null episode is refused,
    not dropped) and des_x/des_y finite numbers."""
    missing = [c for c in SETPOINT_COLUMNS if c not in df.columns]
    if missing:
        raise DataError(f"setpoint table lacks column(s) {', '.join(missing)} (needs {', '.join(SETPOINT_COLUMNS)})")
    if len(df) == 0:
        raise DataError("setpoint table has no rows")
    episode_ids, steps = _integer_column(df, "episode"), _integer_column(df, "step")
    xy = np.stack([_float_column(df, "des_x"), _float_column(df, "des_y")], axis=1)
    order = np.lexsort((steps, episode_ids))
    episode_ids, steps, xy = episode_ids[order], steps[order], xy[order]
    unique, starts, counts = np.unique(episode_ids, return_index=True, return_counts=True)
    episodes, sequences = [], []
    for episode, start, count in zip(unique.tolist(), starts, counts, strict=True):
        if not np.array_equal(steps[start:start + count], np.arange(count)):
            raise DataError(f"setpoint table: episode {episode} has steps that are not 0..{count - 1}")
        episodes.append(episode)
        sequences.append(xy[start:start + count])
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
                             "unstable": env.unstable(), "route": env.routes(), "backend": physics.name,
                             "l3_radius": physics.l3_radius})
    return steps.reset_index(drop=True), episodes
