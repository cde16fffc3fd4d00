"""The report's input: every slfm table under the given folders, checked and labelled by kind."""

from __future__ import annotations

import errno
import functools
import hashlib
import json
import os
import re
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from ..core.config import changed_keys, preset_of, with_defaults
from ..core.provenance import PINNED
from ..core.tables import ANY, BOOL, FLOAT, FLOAT_NA, INT, META_KEY, TableError, TableSchema, read_table
from .control import with_interface

# What a task's tables are called: `TASK_SUFFIX-METHOD-sSEED*.parquet`; a file so named is ours, so losing its
# metadata or kind is refused, not skipped. A simulated task writes the first five, a sampling task its own.
SIMULATED_TABLES = ("episodes", "steps", "interventions", "control", "sources")
REPLAY_KINDS = ("replay_steps", "replay_episodes")


@functools.cache
def slfm_kinds() -> tuple[str, ...]:
    """Every table kind of every registered task (names from the registry's metadata: no task is imported)."""
    from tasks.registry import task_names

    suffixes = (*SIMULATED_TABLES, "samples", "paths")
    return (*(f"{t}_{x}" for t in task_names() for x in suffixes), *REPLAY_KINDS)


@functools.cache
def _slfm_name() -> re.Pattern:
    return re.compile(rf"({'|'.join(slfm_kinds())})-.+-s\d+(-.*)?\.parquet")


@functools.cache  # cleared by every collect_inputs: the registry is read once per report, not once per table
def table_schema(kind: str) -> TableSchema | None:
    """The schema the writer of a kind declares (protocols/deploy, intervene, control, sources; a sampling task's
    own), None for a kind the report reads no columns of."""
    if kind in REPLAY_KINDS or kind == "train_log":
        return None
    from tasks.registry import get_task, task_names

    task_name, _, suffix = kind.rpartition("_")
    if task_name not in task_names():
        return None
    task = get_task(task_name)
    if not task.simulated:
        return task.sample_schemas.get(suffix)
    if suffix == "episodes":
        from protocols.deploy import episodes_schema

        return episodes_schema(task)
    if suffix == "steps":
        from protocols.deploy import steps_schema

        return steps_schema(task)
    if suffix == "interventions":
        from protocols.intervene import interventions_schema

        return interventions_schema(task)
    if suffix == "control":
        from protocols.control import CONTROL_SCHEMA

        return CONTROL_SCHEMA
    if suffix == "sources":
        from protocols.sources import SOURCES_SCHEMA

        return SOURCES_SCHEMA
    return None


# The columns `collect` labels rows with: a report row never mixes their values.
LABELS = ("backend", "l3_radius", "preset", "execute_steps", "window", "recipe")
# A per-step table belongs to the deployment that wrote the episodes table of its tag.
STEPS_OF = {"avoiding_steps": "avoiding_episodes", "pusht_steps": "pusht_episodes"}
# What `deploy` stamps identically on the episodes and steps tables of one deployment.
RUN_IDENTITY = ("deployment", "checkpoint", "config", "eval_seed", "backend", "l3_radius", "first_seed", "timing")


@dataclass
class _Table:
    path: Path
    kind: str
    df: pd.DataFrame
    meta: dict
    keys: pd.DataFrame  # ROW_KEYS (plus labels) of every row; eval_seed from the metadata where no column


@dataclass
class Inputs:
    """What `collect_inputs` read: the tables by kind, and what the report must say about its files."""

    tables: dict[str, pd.DataFrame]
    flagged: list[tuple[Path, int, int]]  # (table, episodes with far actions, unstable episodes)
    unread: list[tuple[Path, str]]  # Parquet files (or subfolders holding some) that were not read, and why
    paths: list[Path]  # the tables read


def collect(dirs: list[Path]) -> dict[str, pd.DataFrame]:
    """All slfm tables under `dirs`, concatenated by kind (`collect_inputs`)."""
    return collect_inputs(dirs).tables


def _flags(df: pd.DataFrame) -> tuple[int, int]:
    """(episodes with far actions, unstable episodes) of a table: 0 for tables made before those columns."""
    far = int((pd.to_numeric(df["far_actions"], errors="coerce") > 0).sum()) if "far_actions" in df else 0
    unstable = int((df["unstable"] == True).sum()) if "unstable" in df else 0  # noqa: E712 (a column, not a bool)
    return far, unstable


def collect_inputs(dirs: list[Path]) -> Inputs:
    """All slfm tables under `dirs`, concatenated by kind.

    Training logs and readable Parquet files that are neither named nor stamped as slfm tables are
    skipped; a `*.parquet` entry that cannot be read (truncated, a dangling link, a folder, corrupt
    metadata), a table whose columns lack the report's dtypes, a row two tables (or one table twice)
    hold, a per-step table of another deployment than its episodes, and tables of one report row
    trained with different settings are each a TableError naming the file(s), so a report never
    silently covers fewer or more runs than the folders hold. A folder named twice is read once, and so is a
    table named beside its folder. Single tables may be named among the folders (a report over chosen seeds).
    """
    table_schema.cache_clear()
    paths = _table_paths(dirs)
    _check_table_count(len(paths))
    found: dict[str, list[_Table]] = {}
    flagged: list[tuple[Path, int, int]] = []
    unread: list[tuple[Path, str]] = []
    folders = [d for d in dirs if d.is_dir()]
    for path in paths:
        kind = _kind_or_fail(path)
        if kind is None:
            unread.append((path, "not an slfm table"))
        if kind is None or kind == "train_log":
            continue
        try:
            df, meta = read_table(path, check_rows=True)
        except TableError as exc:
            raise TableError(f"report: {_first_line(exc)}") from None
        except pa.ArrowException as exc:
            raise TableError(f"report: cannot read {path}: {_first_line(exc)}") from None
        _check_columns(path, kind, df)
        if any(_flags(df)):
            flagged.append((path, *_flags(df)))
        task_name = kind.rpartition("_")[0]
        if task_name == "avoiding":
            df = _label_avoiding_rows(df, meta, path)
        elif kind not in REPLAY_KINDS and task_name not in ("", "crossing", "train"):
            df = _label_recipe_rows(df, meta, path, task_name)  # PushT, and every plugin task
        is_control = kind.endswith("_control")
        if is_control and "source_noise" not in df.columns:
            df = df.assign(source_noise="stream")  # made before the option: the streams' source noise
        if is_control:
            df = with_interface(_label_tail(df))
        if is_control and "open_loop_fit_success" not in df.columns:
            # a PPO table made before its selector was scored on the fit streams holds the elites' fit
            # score there: the selector's in-sample score is not measured
            df = df.assign(fit_success=df.fit_success.where(~df.search.str.startswith("ppo")))
        df = _provenance_labels(df, meta)
        found.setdefault(kind, []).append(_Table(path, kind, df, meta, _row_keys(kind, df, meta)))
    if not found:
        raise TableError(f"report: no slfm result tables under {', '.join(map(str, dirs))}")
    for kind, tables in found.items():
        _check_same_columns(kind, tables, ("handles",))
        _check_unique(kind, tables)
        _check_one_setting_per_row(kind, tables)
        if kind in STEPS_OF:
            _check_same_deployment(tables, found.get(STEPS_OF[kind], []))
    below: dict[Path, int] = {}
    named = {_table_key(d) for d in dirs if d.is_file()}
    for path in _in_subfolders(folders, {d.resolve() for d in folders}):
        if _table_key(path) in named:
            continue
        below[path.parent] = below.get(path.parent, 0) + 1
    unread += [(folder, f"a subfolder holding {n} Parquet file{'s' * (n > 1)}; name it to report it")
               for folder, n in below.items()]
    return Inputs({k: pd.concat([t.df for t in v], ignore_index=True) for k, v in found.items()}, flagged,
                  unread, [t.path for v in found.values() for t in v])


MAX_TABLES = 2000  # Parquet files one report reads (each costs tens of ms to check and label)


def _table_key(path: Path) -> Path:
    """A table's identity: its resolved folder and its own name, so a folder or a table named again is one
    table, while a link to a table under a second name stays a second table (its rows refused as counted
    twice)."""
    return path.parent.resolve() / path.name


def _table_paths(dirs: list[Path]) -> list[Path]:
    """The Parquet files of the named folders and the named tables, each once (`_table_key`)."""
    paths: dict[Path, Path] = {}
    for d in dirs:
        if not d.exists():
            raise TableError(f"report: folder not found: {d}")
        for path in [d] if d.is_file() else sorted(d.glob("*.parquet")):
            paths.setdefault(_table_key(path), path)
    return list(paths.values())


def _check_table_count(n: int) -> None:
    if n > MAX_TABLES:
        raise TableError(f"report: the folders hold {n} Parquet files, over the limit of {MAX_TABLES} per report; "
                         "report fewer folders at a time (e.g. one per method or setting)")


def _in_subfolders(dirs: list[Path], read: set[Path]) -> list[Path]:
    """The Parquet files below the folders, in subfolders none of which was named itself (hidden ones, slfm's
    pending writes and intervention parts, left out)."""
    out = []
    for d in dict.fromkeys(d.resolve() for d in dirs):
        for path in sorted(d.rglob("*.parquet")):
            parts = path.relative_to(d).parts[:-1]
            if parts and not any(p.startswith(".") for p in parts) and path.parent.resolve() not in read:
                out.append(path)
    return out


def _check_same_columns(kind: str, tables: list[_Table], columns: tuple[str, ...]) -> None:
    """Columns that some tables of a kind hold must be in all of them: pooled, the others' rows would read as
    missing values (the handle/route MI reads `handles` of every row)."""
    for column in columns:
        lacking = [t.path for t in tables if column not in t.df.columns]
        if lacking and len(lacking) < len(tables):
            raise TableError(f"report: {lacking[0]} lacks the '{column}' column that other {kind} tables hold; "
                             "redeploy it (or report it apart)")


def _check_columns(path: Path, kind: str, df: pd.DataFrame) -> None:
    declared = table_schema(kind)
    if declared is None:
        return
    schema = declared.columns
    missing = [c for c in schema if c not in df.columns]
    if missing:
        raise TableError(f"report: {path} is a {kind} table without the column(s) {', '.join(missing)}")
    if len(df) == 0:
        raise TableError(f"report: {path} is a {kind} table with no rows")
    for column, dtype in schema.items():
        if dtype == ANY:
            continue
        values = df[column]
        if not _has_dtype(values, dtype):
            raise TableError(f"report: {path} is a {kind} table whose column {column} is {values.dtype}, "
                             f"not {dtype.split()[0]}")
        if dtype != FLOAT_NA and values.isna().any():
            raise TableError(f"report: {path} is a {kind} table with missing values in column {column} "
                             f"(row {int(values.isna().to_numpy().argmax())})")


def _has_dtype(values: pd.Series, dtype: str) -> bool:
    types = pd.api.types
    if dtype == BOOL:
        return types.is_bool_dtype(values.dtype)
    if dtype == INT:
        return types.is_integer_dtype(values.dtype) and not types.is_bool_dtype(values.dtype)
    if dtype in (FLOAT, FLOAT_NA):
        return types.is_float_dtype(values.dtype)
    if isinstance(values.dtype, pd.StringDtype):
        return True
    return values.dtype == object and types.infer_dtype(values, skipna=True) in ("string", "empty")


def _row_keys(kind: str, df: pd.DataFrame, meta: dict) -> pd.DataFrame:
    declared = table_schema(kind)
    columns = [c for c in LABELS if c in df.columns] + list(declared.row_key if declared is not None else ())
    # a table made before a key column existed: one value for all its rows (eval_seed from its metadata)
    return pd.DataFrame({c: df[c].to_numpy() if c in df.columns else [meta.get(c) if c == "eval_seed" else None]
                         * len(df) for c in columns})


def _describe(row: pd.Series) -> str:
    return ", ".join(f"{k}={v}" for k, v in row.items() if not pd.isna(v))


def _check_unique(kind: str, tables: list[_Table]) -> None:
    """No row key twice, within one table or across two."""
    declared = table_schema(kind)
    if declared is None or not declared.row_key:
        return
    for t in tables:
        twice = t.keys.duplicated()
        if twice.any():
            raise TableError(f"report: {t.path} holds the {kind} row ({_describe(t.keys[twice].iloc[0])}) more "
                             "than once")
    by_columns: dict[tuple, list[int]] = {}
    for i, t in enumerate(tables):
        by_columns.setdefault(tuple(t.keys.columns), []).append(i)
    for members in by_columns.values():
        if len(members) < 2:
            continue
        keys = pd.concat([tables[i].keys.assign(_table=i) for i in members], ignore_index=True)
        columns = list(tables[members[0]].keys.columns)
        twice = keys.duplicated(columns, keep=False)
        if not twice.any():
            continue
        twice = keys[twice]
        first = twice.iloc[0]
        a, b = (tables[i].path for i in twice.groupby(columns, sort=False, dropna=False)._table.unique().iloc[0][:2])
        raise TableError(f"report: {a} and {b} hold the same {kind} row ({_describe(first[columns])}): one run "
                         "counted twice (a copied or linked table?); remove one")


def _training_setting(config) -> dict:
    """A stored config without what does not change the trained policy (seed aside, device and threads),
    keys added since it was written at their defaults."""
    setting = json.loads(json.dumps(config or {}))
    if isinstance(setting, dict):
        setting = with_defaults(setting)
        setting.pop("seed", None)
        if isinstance(setting.get("train"), dict):
            for key in ("device", "threads"):
                setting["train"].pop(key, None)
    return setting


def _check_one_setting_per_row(kind: str, tables: list[_Table]) -> None:
    """Tables whose rows share a report row (same labels and method) were trained with one setting."""
    first: dict[tuple, tuple[_Table, dict]] = {}
    for t in tables:
        setting = _training_setting(t.meta.get("config"))
        labels = [c for c in (*LABELS, "method") if c in t.df.columns]
        for row in t.df[labels].drop_duplicates().itertuples(index=False):
            group = tuple(zip(labels, map(str, row), strict=True))
            other = first.setdefault(group, (t, setting))
            if other[1] != setting:
                changed = changed_keys(other[1], setting)
                raise TableError(f"report: {other[0].path} and {t.path} are {kind} tables of one report row "
                                 f"({', '.join(f'{k}={v}' for k, v in group)}) trained with different settings "
                                 f"({', '.join(changed[:4])}{', ...' if len(changed) > 4 else ''}); report them "
                                 "apart")


def _episode_sets(t: _Table, run: list[str]) -> dict[tuple, set]:
    """The episodes of each run (labels, method, seed, eval seed) a table holds."""
    keys = t.keys[[*run, "episode"]].drop_duplicates()
    return {tuple(map(str, k)): set(episodes) for k, episodes in keys.groupby(run, sort=False, dropna=False).episode}


def _check_same_deployment(steps_tables: list[_Table], episode_tables: list[_Table]) -> None:
    """Every per-step table pairs with the episodes table its deployment wrote beside it."""
    cache: dict[tuple, dict[tuple, set]] = {}
    for s in steps_tables:
        if "episode" not in s.keys.columns:
            continue
        run = [c for c in s.keys.columns if c in LABELS] + ["method", "seed", "eval_seed"]
        theirs = []
        for i, e in enumerate(episode_tables):
            if set(run) <= set(e.keys.columns):
                if (i, *run) not in cache:
                    cache[(i, *run)] = _episode_sets(e, run)
                theirs.append((e, cache[(i, *run)]))
        for key, episodes in _episode_sets(s, run).items():
            reason = "no episodes table of its run is among the folders"
            for e, sets in theirs:
                if key not in sets:
                    continue
                differs = [k for k in RUN_IDENTITY if s.meta.get(k) != e.meta.get(k)]
                if differs:
                    reason = f"{e.path} comes from another deployment (its {', '.join(differs)} differ)"
                elif not episodes <= sets[key]:
                    reason = f"{e.path} comes from another deployment (the episode sets differ)"
                else:
                    break
            else:
                raise TableError(f"report: {s.path} holds the per-step rows of ({_describe(pd.Series(key, run))}) "
                                 f"but {reason}; redeploy, or remove the stale table")


def _first_line(exc: Exception) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _loops(path: Path) -> bool:
    try:
        os.stat(path)
    except OSError as exc:
        return exc.errno == errno.ELOOP
    return False


def _kind_or_fail(path: Path) -> str | None:
    """The slfm kind of the Parquet file at path, None for a readable Parquet file that is not ours.

    A file named as one of ours (`KIND-METHOD-sSEED*.parquet`) must carry slfm metadata of that kind:
    one rewritten without it, or stamped as another kind, would otherwise vanish from the report.
    """
    if not path.is_file():
        what = ("a symlink loop" if _loops(path) else "a dangling link" if path.is_symlink() and not path.exists()
                else "a folder" if path.is_dir() else "not a regular file")
        raise TableError(f"report: cannot read {path}: {what}")
    try:
        raw = (pq.read_schema(path).metadata or {}).get(META_KEY)
    except (OSError, pa.ArrowException) as exc:
        raise TableError(f"report: cannot read {path}: {_first_line(exc)}") from None
    named = _slfm_name().fullmatch(path.name)
    if raw is None:
        if named:
            raise TableError(f"report: {path} is named as an slfm {named.group(1)} table but carries no slfm "
                             "metadata (rewritten outside slfm?); redeploy it or rename it")
        return None
    try:
        meta = json.loads(raw)
        kind = meta["kind"]
    except (ValueError, KeyError, TypeError):
        raise TableError(f"report: {path} has corrupt slfm metadata") from None
    if not isinstance(kind, str):
        raise TableError(f"report: {path} has corrupt slfm metadata (kind {kind!r})")
    if named and kind != named.group(1):
        raise TableError(f"report: {path} is named as an slfm {named.group(1)} table but its metadata says "
                         f"{kind!r}")
    return kind


def _preset(config: dict, task_defaults: dict, ignore: tuple[str, ...] = ()) -> str:
    """preset_of, with a 'custom' config told apart by a digest of the values preset_of compares,
    so two different custom configs never share a report row."""
    preset = preset_of(config, task_defaults, ignore)
    if preset != "custom" or not config:
        return preset
    skipped = ("device", "threads", *ignore)
    values = {s: {k: v for k, v in (config.get(s) or {}).items() if k not in skipped}
              for s in ("model", "loss", "train")}
    return f"custom {hashlib.sha256(json.dumps(values, sort_keys=True).encode()).hexdigest()[:8]}"


ZERO_IN_SLOTS = "zero in the slots"  # the form's label for `zero` with the calls after the slots sampled freely


def _label_tail(df: pd.DataFrame) -> pd.DataFrame:
    """A control table's source noise as a form: `zero` only where the calls after the last slot took fixed
    draws as well (`tail_noise`; a table made before that column sampled them freely)."""
    tail = df.tail_noise if "tail_noise" in df.columns else pd.Series("stream", index=df.index)
    return df.assign(tail_noise=tail, source_noise=df.source_noise.where(
        (df.source_noise != "zero") | (tail == "zero"), ZERO_IN_SLOTS))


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
        defaults = AvoidingTask().defaults()
        preset = _preset(config, defaults)
        # a deployment's training length beside its preset (the training-length curve)
        recipe = _recipe_parts(config, defaults) if "episode" in df.columns else None
    except (TypeError, ValueError, AttributeError, KeyError):
        raise TableError(f"report: {path} has corrupt slfm metadata (its config)") from None
    df = df.copy()
    if "backend" not in df.columns:
        df["backend"] = meta.get("backend", "pointmass")
    if "l3_radius" not in df.columns:
        df["l3_radius"] = meta.get("l3_radius", 0.025)
    df["preset"] = preset
    df["execute_steps"] = execute_steps
    if recipe is not None:
        df["recipe_preset"], df["epochs"] = recipe
    timing = meta.get("timing")
    if "episode" in df.columns and isinstance(timing, dict) and isinstance(timing.get("total_s"), (int, float)):
        # a deployment's wall time, shared out over its episodes (the sensitivity table's cost per 480 rollouts)
        df["deploy_s_per_episode"] = float(timing["total_s"]) / max(len(df), 1)
    protocol = meta.get("intervene")
    if isinstance(protocol, dict):  # the protocol's window: tables of different windows never share a row
        df["window"] = int(protocol.get("window", 5))
        # the rule's definition, for tables made before their rows recorded it (0.5 was then every rule's default)
        for column, default in (("entropy_threshold", 0.5), ("min_prefix_calls", 0)):
            if column not in df.columns:
                df[column] = protocol.get(column, default)
    return df


def _provenance_labels(df: pd.DataFrame, meta: dict) -> pd.DataFrame:
    """The pinned packages' versions and the machine a table was made with, so the report can name the rows
    that pool tables made apart."""
    versions = meta.get("versions") if isinstance(meta.get("versions"), dict) else {}
    made_with = ", ".join(f"{name} {versions[name]}" for name in PINNED if name in versions) or "unrecorded"
    where, training = machine_label(meta.get("machine")), trained_on(meta)
    # the CPU kind a comparison of trained policies reads: the training machine where recorded (tables made before
    # checkpoints recorded it were deployed where they were trained, as every sweep job does); a machine known
    # only from the checkpoint's last save is that kind too, so it does not split one kind in two
    kind = where if training == "unrecorded" else trained_on(meta, qualified=False)
    return df.assign(made_with=made_with, machine=where, trained_on=training, cpu_kind=kind)


def machine_label(machine) -> str:
    """'AMD EPYC (AVX2)': a machine as the stamp records it."""
    if not isinstance(machine, dict) or not machine:
        return "unrecorded machine"
    return f"{machine.get('cpu', '?')} ({machine.get('torch_cpu_capability', '?')})"


def trained_on(meta: dict, qualified: bool = True) -> str:
    """The machines that trained the checkpoint a table was made from, in epoch order ('unrecorded' for tables made
    before checkpoints recorded them). `qualified` marks a machine known only as that of the checkpoint's last
    save; unqualified, the label is the CPU kind a comparison groups by."""
    found = meta.get("training_machines")
    if not isinstance(found, list) or not found:
        return "unrecorded"
    labels = []
    for entry in found:
        label = machine_label(entry.get("machine") if isinstance(entry, dict) else None)
        if qualified and isinstance(entry, dict) and not entry.get("recorded", True):
            label += " (its last save)"
        if label not in labels:
            labels.append(label)
    return " + ".join(labels)


def _recipe_parts(config: dict, task_defaults: dict) -> tuple[str, int]:
    """The preset whose values the stored config carries apart from the epoch count (named changes
    beside it, or 'custom'; see preset_of), and the epochs it trained for."""
    return _preset(config, task_defaults, ignore=("epochs",)), int(config.get("train", {}).get("epochs", 0))


def _label_recipe_rows(df: pd.DataFrame, meta: dict, path: Path, task_name: str) -> pd.DataFrame:
    """The training recipe (preset and epochs, from the table's stored config) of every row of a task's table."""
    config = meta.get("config") or {}
    if not isinstance(config, dict) or not all(isinstance(config.get(s, {}), dict)
                                               for s in ("model", "loss", "train")):
        raise TableError(f"report: {path} has corrupt slfm metadata (config is not a dict of sections)")
    from tasks.registry import get_task

    try:
        preset, epochs = _recipe_parts(config, get_task(task_name).defaults())
        data = config.get("data", {})
        execute = int(data.get("execute_steps", 1))
        source, variant = str(data.get("source", "real")), str(data.get("variant", "default"))
    except (TypeError, ValueError, AttributeError, KeyError):
        raise TableError(f"report: {path} has corrupt slfm metadata (its config)") from None
    # the demonstrations it learned from: a claim on a benchmark's data reads only rows trained on it
    return df.assign(recipe=f"{preset}, {epochs} epochs", recipe_preset=preset, epochs=epochs, execute_steps=execute,
                     data_source=source, data_variant=variant)


