"""Parquet result tables: atomic writes, provenance in the schema metadata."""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from .provenance import stamp

META_KEY = b"slfm"
ROWS_DIGEST = "rows_ipc_sha256"
META_DIGEST = "meta_sha256"  # of the metadata itself, both digests left out: an edited config or method is caught

# A table kind's schema, declared beside the code that writes it and read by `slfm report`: the columns the
# report reads and the dtype each must have (checked, never cast; no missing values unless ANY or FLOAT_NA),
# and the columns that name one row (a key that occurs twice is one row counted twice).
STR, INT, BOOL, FLOAT, ANY = "string", "integer", "bool", "float", "present"
FLOAT_NA = "float (NaN where not measured)"


@dataclass(frozen=True)
class TableSchema:
    columns: dict[str, str]
    row_key: tuple[str, ...] = ()


class TableError(ValueError):
    """A result table that is missing, unreadable or not one of ours."""


def atomic_path(path: Path):
    """A temporary sibling to write into; `os.replace` it onto `path` when complete."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    os.chmod(tmp, 0o644)  # mkstemp's 0600 would make shared result files unreadable to others
    return Path(tmp)


def write_text(target: Path, text: str) -> None:
    """Write a text file atomically (a temporary sibling, then renamed)."""
    tmp = atomic_path(target)
    try:
        tmp.write_text(text)
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)


def save_figure(fig, target: Path, rect: tuple[float, float, float, float] | None = None) -> None:
    """Write a matplotlib figure as PNG atomically and close it; `rect`: the part of the figure
    the panels are laid out in (room for a figure legend)."""
    import matplotlib.pyplot as plt

    fig.tight_layout(rect=rect)
    tmp = atomic_path(target)
    try:
        fig.savefig(tmp, dpi=110, format="png")
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)
        plt.close(fig)


def rows_digest(table: pa.Table) -> str:
    """SHA-256 of a table's rows: the Arrow IPC stream of its columns, schema metadata left out (it holds the
    digest), chunks combined (Parquet reads back one chunk per row group), list items named as Arrow names them
    (Parquet renames them) and the values under nulls zeroed (what lies there is not a row's, and Parquet does
    not keep it), the null mask hashed beside them."""
    import pyarrow.compute as pc

    names, columns = [], []
    for name, column in zip(table.column_names, table.columns, strict=True):
        column = column.combine_chunks()
        if pa.types.is_list(column.type):
            column = column.cast(pa.list_(column.type.value_type))
        if column.null_count and (pa.types.is_integer(column.type) or pa.types.is_floating(column.type)):
            names.append(f"{name}\0valid")
            columns.append(pc.is_valid(column))
            column = pc.fill_null(column, pa.scalar(0, column.type))
        names.append(name)
        columns.append(column)
    canonical = pa.table(columns, names=names)
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, canonical.schema) as writer:
        writer.write_table(canonical)
    return hashlib.sha256(sink.getvalue()).hexdigest()


def meta_digest(meta: dict) -> str:
    """SHA-256 of a table's slfm metadata as written (sorted-key JSON), its two digests left out."""
    rest = {k: v for k, v in meta.items() if k not in (ROWS_DIGEST, META_DIGEST)}
    return hashlib.sha256(json.dumps(rest, sort_keys=True).encode()).hexdigest()


def write_table(df: pd.DataFrame, path: Path, kind: str, config: dict | None = None,
                extra: dict | None = None) -> Path:
    """Write `df` to `path` (zstd Parquet), carrying kind, config, commit and versions, the digest of its rows
    (`rows_digest`, checked by `slfm report`), and for a run's table the method's package, version and source
    digest (`methods.method_source`: what `slfm sweep` compares)."""
    table = pa.Table.from_pandas(df, preserve_index=False)
    meta = {"kind": kind, "config": config, **stamp(), **(extra or {}), ROWS_DIGEST: rows_digest(table)}
    if isinstance(config, dict) and isinstance(config.get("method"), str):
        from .config import ConfigError
        from .methods import method_source

        try:
            meta["method_source"] = method_source(config["method"])
        except ConfigError:  # a method no longer registered (a table rewritten from an old run's config)
            meta["method_source"] = None
    meta[META_DIGEST] = meta_digest(meta)
    table = table.replace_schema_metadata({**(table.schema.metadata or {}),
                                           META_KEY: json.dumps(meta, sort_keys=True).encode()})
    tmp = atomic_path(path)
    try:
        pq.write_table(table, tmp, compression="zstd")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def commit_tables(out_dir: Path, unit: str, tables: list[tuple[pd.DataFrame, str, str, dict | None, dict]],
                  drop: tuple[str, ...] = ()) -> list[str]:
    """Write the tables of one run (name, df, kind, config, extra) into out_dir as one unit, removing the
    tables named in `drop` with them; returns the names of the dropped tables that existed.

    As a checkpoint write: every table is written complete into `out_dir/.UNIT.pending/`, that folder
    is renamed to `.UNIT.commit/` (the commit point), then the tables are moved into place and the
    dropped ones removed. `recover_tables` (called first) rolls a committed unit of an earlier, killed
    run forward and discards a pending one, so the folder never pairs a table of this run with one
    of an older run of the same unit, and no temporary file of ours outlives the next run.
    """
    import shutil

    recover_tables(out_dir, unit, [name for _, name, *_ in tables] + list(drop))
    pending = out_dir / f".{unit}.pending"
    try:
        pending.mkdir()
        for df, name, kind, config, extra in tables:
            write_table(df, pending / name, kind, config, extra)
        for name in drop:
            (pending / f"{name}.absent").touch()
    except BaseException:
        shutil.rmtree(pending, ignore_errors=True)
        raise
    dropped = [name for name in drop if (out_dir / name).exists() or (out_dir / name).is_symlink()]
    os.replace(pending, out_dir / f".{unit}.commit")
    recover_tables(out_dir, unit, [])
    return dropped


def recover_tables(out_dir: Path, unit: str, names: list[str]) -> None:
    """Finish a `commit_tables` of `unit` that was killed (roll a committed one forward, drop a pending
    one) and remove the temporary siblings an interrupted `write_table` of `names` left."""
    import glob
    import shutil

    commit = out_dir / f".{unit}.commit"
    if commit.is_dir():
        for entry in sorted(commit.iterdir()):
            if entry.name.endswith(".absent"):
                (out_dir / entry.name.removesuffix(".absent")).unlink(missing_ok=True)
                entry.unlink()
            elif not entry.name.startswith("."):
                os.replace(entry, out_dir / entry.name)
        shutil.rmtree(commit)
    shutil.rmtree(out_dir / f".{unit}.pending", ignore_errors=True)
    for name in names:
        for tmp in glob.glob(os.path.join(glob.escape(str(out_dir)), f".{glob.escape(name)}.*.tmp")):
            Path(tmp).unlink(missing_ok=True)


def read_table(path: Path, check_rows: bool = False) -> tuple[pd.DataFrame, dict]:
    """A table's rows and slfm metadata; with check_rows, rows or metadata that differ from the digests recorded
    when the table was written are a TableError (a table written before digests were recorded has none to
    check)."""
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowInvalid) as exc:
        raise TableError(f"cannot read result table {path}: {exc}") from None
    raw = (table.schema.metadata or {}).get(META_KEY)
    if raw is None:
        raise TableError(f"{path} is not an slfm result table (no slfm metadata)")
    meta = json.loads(raw)
    if check_rows and isinstance(meta, dict) and ROWS_DIGEST in meta and meta[ROWS_DIGEST] != rows_digest(table):
        raise TableError(f"{path}: rows do not match their recorded digest (edited?)")
    if check_rows and isinstance(meta, dict) and META_DIGEST in meta and meta[META_DIGEST] != meta_digest(meta):
        raise TableError(f"{path}: its slfm metadata does not match its recorded digest (edited?)")
    return table.to_pandas(), meta


def read_table_meta(path: Path) -> dict:
    """The slfm metadata of a table, read from its schema only (no rows)."""
    try:
        raw = (pq.read_schema(path).metadata or {}).get(META_KEY)
        meta = json.loads(raw) if raw is not None else None
    except (OSError, pa.ArrowInvalid, ValueError) as exc:
        raise TableError(f"cannot read result table {path}: {exc}") from None
    if not isinstance(meta, dict):
        raise TableError(f"{path} is not an slfm result table (no slfm metadata)")
    return meta


def table_digest(path: Path) -> str:
    """The digest of a table's rows: the one recorded when it was written, else computed (older tables)."""
    recorded = read_table_meta(path).get(ROWS_DIGEST)
    if isinstance(recorded, str):
        return recorded
    try:
        return rows_digest(pq.read_table(path))
    except (OSError, pa.ArrowInvalid) as exc:
        raise TableError(f"cannot read result table {path}: {exc}") from None


def table_kind(path: Path) -> str | None:
    try:
        raw = (pq.read_schema(path).metadata or {}).get(META_KEY)
    except (OSError, pa.ArrowInvalid):
        return None
    return json.loads(raw).get("kind") if raw else None
