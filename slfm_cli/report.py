"""`slfm report`: every aggregate is computed here, from stored per-sample/per-episode tables."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from .tables import META_KEY, TableError, atomic_path, read_table, save_figure

METHOD_ORDER = ["slfm", "slfm-nolift", "fm", "cpd", "mm-fm", "modal-coupling", "z-field"]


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
                from .report_pusht import label_rows

                df = label_rows(df, meta, path)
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

    from .config import preset_of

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


def _ordered(methods) -> list[str]:
    return sorted(methods, key=lambda m: (METHOD_ORDER.index(m) if m in METHOD_ORDER else 99, m))


def _mean_spread(values: pd.Series, digits: int = 3) -> str:
    v = values.dropna().to_numpy()
    if len(v) == 0:
        return "n/a"
    if len(v) == 1:
        return f"{v[0]:.{digits}f}"
    return f"{v.mean():.{digits}f} ± {v.std(ddof=1):.{digits}f}"


def crossing_section(samples: pd.DataFrame, paths: pd.DataFrame | None, out: Path) -> str:
    from protocols.crossing_eval import crossing_metrics

    rows = []
    for (method, seed), g in samples.groupby(["method", "seed"]):
        rows.append({"method": method, "seed": seed, **crossing_metrics(g)})
    per_seed = pd.DataFrame(rows)
    lines = ["## Crossing-flow diagnostic", "",
             "Handle identity: share of forced-handle samples ending in the mode that handle is trained toward "
             "(the diagnostic's coupling; for global-source methods, the mode at its action cluster). "
             "Composite rate: share of free samples whose start branch (nearest source centre) is coupled "
             "to a mode other than the one they end in (geometric, relative to the diagnostic's sources; for "
             "global-source methods, whose sources sit elsewhere, it only says their paths do not follow the "
             "diagnostic's branches). Energy: energy distance between free samples and "
             "target samples; the reference is the same distance between two independent target sets. "
             "Mean ± s.d. over seeds. The paper reports no numbers for this diagnostic.", "",
             "| Method | Seeds | Handle identity | Composite rate | Energy distance | Reference energy |",
             "|---|---|---|---|---|---|"]
    for method in _ordered(per_seed.method.unique()):
        g = per_seed[per_seed.method == method]
        lines.append(f"| {method} | {len(g)} | {_mean_spread(g.identity)} | {_mean_spread(g.composite)} | "
                     f"{_mean_spread(g.energy, 4)} | {_mean_spread(g.energy_ref, 4)} |")
    if paths is not None and len(paths):
        figure = out / "crossing_paths.png"
        crossing_figure(paths, figure)
        lines += ["", f"![crossing paths]({figure.name})"]
    return "\n".join(lines)


def crossing_figure(paths: pd.DataFrame, target: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tasks import crossing

    methods = _ordered(paths.method.unique())
    ncols = min(4, len(methods))
    nrows = -(-len(methods) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.2 * ncols, 4.2 * nrows), squeeze=False)
    for ax in axes.flat[len(methods):]:
        ax.set_visible(False)
    colours = plt.get_cmap("tab10")
    for ax, method in zip(axes.flat, methods, strict=False):
        g = paths[(paths.method == method) & (paths.seed == paths[paths.method == method].seed.min())]
        kind = "forced" if (g.kind == "forced").any() else "free"
        g = g[(g.kind == kind) & (g.state == g.state.max())]
        for (handle, _sample), p in g.groupby(["handle", "sample"]):
            p = p.sort_values("step")
            ax.plot(p.x, p.y, color=colours(max(int(handle), 0)) if kind == "forced" else "0.4",
                    lw=0.7, alpha=0.6)
        ax.scatter(crossing.SOURCES[:, 0], crossing.SOURCES[:, 1], marker="s", c="k", s=30, label="sources")
        ax.scatter(crossing.TARGETS[:, 0], crossing.TARGETS[:, 1], marker="*", c="k", s=60, label="targets")
        ax.set_title(f"{method} ({kind} paths, colour = handle)" if kind == "forced" else f"{method} (free)")
        ax.set_xlim(-1.8, 1.8)
        ax.set_ylim(-1.8, 1.8)
        ax.set_aspect("equal")
    save_figure(fig, target)


def build_report(dirs: list[Path], out: Path) -> str:
    tables = collect(dirs)
    sections = ["# slfm report"]
    if "crossing_samples" in tables:
        sections.append(crossing_section(tables["crossing_samples"], tables.get("crossing_paths"), out))
    if "avoiding_episodes" in tables:
        from .report_avoiding import avoiding_section
        from .report_mi import mi_section

        sections.append(avoiding_section(tables["avoiding_episodes"], tables.get("avoiding_steps"), out))
        sections.append(mi_section(tables["avoiding_episodes"], out))
    if "avoiding_interventions" in tables:
        from .report_protocol import intervention_section

        sections.append(intervention_section(tables["avoiding_interventions"], out))
    if "avoiding_sources" in tables:
        from .report_avoiding import GROUP
        from .report_sources import sources_section

        sections.append(sources_section(tables["avoiding_sources"], tables.get("avoiding_interventions"), GROUP,
                                        "D3IL Avoiding", out))
    if "pusht_episodes" in tables:
        from .report_pusht import pusht_section

        sections.append(pusht_section(tables["pusht_episodes"]))
    if "pusht_interventions" in tables:
        from .report_pusht import pusht_intervention_section

        sections.append(pusht_intervention_section(tables["pusht_interventions"], out))
    if "pusht_sources" in tables:
        from .report_sources import sources_section

        sections.append(sources_section(tables["pusht_sources"], None, ["recipe"], "PushT"))
    if "avoiding_control" in tables:
        from .report_control import control_section

        sections.append(control_section(tables["avoiding_control"], out))
    text = "\n\n".join(s for s in sections if s).strip() + "\n"
    target = out / "report.md"
    tmp = atomic_path(target)
    try:
        tmp.write_text(text)
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)
    return text
