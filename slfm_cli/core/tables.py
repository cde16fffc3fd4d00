"""Parquet result tables: atomic writes, provenance in the schema metadata."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from .provenance import stamp

META_KEY = b"slfm"


class TableError(ValueError):
    """A result table that is missing, unreadable or not one of ours."""


def atomic_path(path: Path):
    """A temporary sibling to write into; `os.replace` it onto `path` when complete."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    os.chmod(tmp, 0o644)  # mkstemp's 0600 would make shared result files unreadable to others
    return Path(tmp)


def write_table(df: pd.DataFrame, path: Path, kind: str, config: dict | None = None,
                extra: dict | None = None) -> Path:
    """Write `df` to `path` (zstd Parquet), carrying kind, config, commit and versions."""
    meta = {"kind": kind, "config": config, **stamp(), **(extra or {})}
    table = pa.Table.from_pandas(df, preserve_index=False)
    table = table.replace_schema_metadata({**(table.schema.metadata or {}),
                                           META_KEY: json.dumps(meta, sort_keys=True).encode()})
    tmp = atomic_path(path)
    try:
        pq.write_table(table, tmp, compression="zstd")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def read_table(path: Path) -> tuple[pd.DataFrame, dict]:
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowInvalid) as exc:
        raise TableError(f"cannot read result table {path}: {exc}") from None
    raw = (table.schema.metadata or {}).get(META_KEY)
    if raw is None:
        raise TableError(f"{path} is not an slfm result table (no slfm metadata)")
    return table.to_pandas(), json.loads(raw)


def table_kind(path: Path) -> str | None:
    try:
        raw = (pq.read_schema(path).metadata or {}).get(META_KEY)
    except (OSError, pa.ArrowInvalid):
        return None
    return json.loads(raw).get("kind") if raw else None
