"""The report's input: every slfm table under the given folders, checked and labelled by kind."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from ..core.config import preset_of
from ..core.tables import META_KEY, TableError, read_table


def collect(dirs: list[Path]) -> dict[str, pd.DataFrame]:
    """All slfm tables under `dirs`, concatenated by kind.

    Training logs and readable Parquet files without slfm metadata are skipped; a `*.parquet`
    entry that cannot be read (truncated, a dangling link, a folder, corrupt metadata) is a
    TableError naming it, so a report never silently covers fewer runs than the folders hold.
    """
    found: dict[str, list[pd.DataFrame]] = {}
    for d in dirs:
        if not d.exists():
            raise TableError(f"report: folder not found: {d}")
        for path in sorted(d.glob("*.parquet")):
            kind = _kind_or_fail(path)
            if kind is None or kind == "train_log":
                continue
            try:
                df, meta = read_table(path)
            except TableError as exc:
                raise TableError(f"report: {_first_line(exc)}") from None
            except pa.ArrowException as exc:
                raise TableError(f"report: cannot read {path}: {_first_line(exc)}") from None
            _check_columns(path, kind, df)
            if kind.startswith("avoiding_"):
                df = _label_avoiding_rows(df, meta, path)
            elif kind.startswith("pusht_"):
                df = _label_pusht_rows(df, meta, path)
            found.setdefault(kind, []).append(df)
    if not found:
        raise TableError(f"report: no slfm result tables under {', '.join(map(str, dirs))}")
    return {k: pd.concat(v, ignore_index=True) for k, v in found.items()}


# The columns the report reads from each primary table; a table of one of these kinds without
# them, or without rows, is not a run's output and is refused by name.
REQUIRED_COLUMNS = {
    "avoiding_episodes": ("method", "seed", "episode", "success", "collision", "steps", "route"),
    "avoiding_interventions": ("method", "seed", "state_id", "intervention", "handle_a", "handle_b", "route_a",
                               "route_b", "success_a", "success_b", "future_sep_m"),
    "crossing_samples": ("method", "seed", "kind", "handle", "a_x", "a_y"),
    "pusht_episodes": ("method", "seed", "episode", "reset_seed", "max_coverage", "success", "steps"),
    "pusht_interventions": ("method", "seed", "state_id", "decision_rule", "decision_step", "decision_state",
                            "intervention", "handle_a", "handle_b", "side_a", "side_b", "strategy_changed",
                            "future_sep_px", "block_sep_px", "agent_path", "block_path"),
}


def _check_columns(path: Path, kind: str, df: pd.DataFrame) -> None:
    required = REQUIRED_COLUMNS.get(kind)
    if required is None:
        return
    missing = [c for c in required if c not in df.columns]
    if missing:
        raise TableError(f"report: {path} is a {kind} table without the column(s) {', '.join(missing)}")
    if len(df) == 0:
        raise TableError(f"report: {path} is a {kind} table with no rows")


def _first_line(exc: Exception) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _kind_or_fail(path: Path) -> str | None:
    """The slfm kind of the Parquet file at path, None for a readable Parquet file that is not ours."""
    if not path.is_file():
        what = ("a dangling link" if path.is_symlink() and not path.exists()
                else "a folder" if path.is_dir() else "not a regular file")
        raise TableError(f"report: cannot read {path}: {what}")
    try:
        raw = (pq.read_schema(path).metadata or {}).get(META_KEY)
    except (OSError, pa.ArrowException) as exc:
        raise TableError(f"report: cannot read {path}: {_first_line(exc)}") from None
    if raw is None:
        return None
    try:
        meta = json.loads(raw)
        kind = meta["kind"]
    except (ValueError, KeyError, TypeError):
        raise TableError(f"report: {path} has corrupt slfm metadata") from None
    if not isinstance(kind, str):
        raise TableError(f"report: {path} has corrupt slfm metadata (kind {kind!r})")
    return kind


def _label_avoiding_rows(df: pd.DataFrame, meta: dict, path: Path | None = None) -> pd.DataFrame:
    """Backend, obstacle radius and preset of every Avoiding row, so no report row mixes them.

    Tables written before backends existed were all made on the point mass. Metadata whose
    config is not a dict of sections is a TableError naming the file.
    """
    from tasks.avoiding_task import AvoidingTask

    config = meta.get("config") or {}
    if not isinstance(config, dict) or not all(isinstance(config.get(s, {}), dict)
                                               for s in ("data", "model", "loss", "train")):
        raise TableError(f"report: {path} has corrupt slfm metadata (config is not a dict of sections)")
    try:
        execute_steps = int(config.get("data", {}).get("execute_steps", 1))
        preset = preset_of(config, AvoidingTask().defaults())
    except (TypeError, ValueError, AttributeError, KeyError):
        raise TableError(f"report: {path} has corrupt slfm metadata (its config)") from None
    df = df.copy()
    if "backend" not in df.columns:
        df["backend"] = meta.get("backend", "pointmass")
    if "l3_radius" not in df.columns:
        df["l3_radius"] = meta.get("l3_radius", 0.025)
    df["preset"] = preset
    df["execute_steps"] = execute_steps
    protocol = meta.get("intervene")
    if isinstance(protocol, dict):  # the protocol's window: tables of different windows never share a row
        df["window"] = int(protocol.get("window", 5))
    return df



def recipe_of(config: dict) -> str:
    """'PRESET, N epochs': the preset whose values the stored config carries apart from the epoch
    count (named changes beside it, or 'custom'; see preset_of), and the epochs it trained for."""
    from tasks.pusht_task import PushTTask

    preset = preset_of(config, PushTTask().defaults(), ignore=("epochs",))
    return f"{preset}, {int(config.get('train', {}).get('epochs', 0))} epochs"


def _label_pusht_rows(df: pd.DataFrame, meta: dict, path: Path | None = None) -> pd.DataFrame:
    """The training recipe of every PushT row (from the table's stored config)."""
    config = meta.get("config") or {}
    if not isinstance(config, dict) or not all(isinstance(config.get(s, {}), dict)
                                               for s in ("model", "loss", "train")):
        raise TableError(f"report: {path} has corrupt slfm metadata (config is not a dict of sections)")
    try:
        recipe = recipe_of(config)
    except (TypeError, ValueError, AttributeError, KeyError):
        raise TableError(f"report: {path} has corrupt slfm metadata (its config)") from None
    return df.assign(recipe=recipe)


