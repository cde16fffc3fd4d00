"""Where pooled rows came from: the report row keys whose tables were made with other versions of the
pinned packages or on other kinds of machine (other CPUs pick other kernels: other trained weights)."""

from __future__ import annotations

import pandas as pd

from ..core.methods import label as method_label
from .common import GROUP
from .control import RUN_KIND

# The key of a report row per table suffix (beside GROUP, the recipe and the method): the rows it pools over seeds.
ROW_KEYS = {"episodes": [], "interventions": ["window"], "control": RUN_KIND, "sources": [], "samples": []}


def _where(machine: str, trained_on: str) -> str:
    """'AMD EPYC (AVX2)', or 'deployed on X, trained on Y' where the checkpoint records another training machine."""
    if trained_on in ("unrecorded", machine):
        return machine
    return f"deployed on {machine}, trained on {trained_on}"


def mixed_rows(tables: dict[str, pd.DataFrame]) -> list[dict]:
    """One entry per report row whose seeds' tables differ in `made_with`, `machine` or `trained_on`."""
    found = []
    suffixes = list(ROW_KEYS)
    for kind, df in sorted(tables.items(), key=lambda item: _kind_order(item[0], suffixes)):
        extra = ROW_KEYS.get(kind.rpartition("_")[2])
        if extra is None or "made_with" not in df.columns:
            continue
        if "trained_on" not in df.columns:
            df = df.assign(trained_on="unrecorded")
        df = df.assign(where=[_where(m, t) for m, t in zip(df.machine, df.trained_on, strict=True)])
        group = GROUP if all(c in df.columns for c in GROUP) else []  # a setting where the rows name one
        keys = [k for k in (*group, "recipe", *extra, "method") if k in df.columns]
        for values, g in df.groupby(keys, sort=True, dropna=False):
            per_seed = g.drop_duplicates(["seed", "made_with", "where"])
            if per_seed.made_with.nunique() < 2 and per_seed["where"].nunique() < 2:
                continue
            found.append({"kind": kind, "row": dict(zip(keys, values if isinstance(values, tuple) else (values,),
                                                        strict=True)),
                          "made": per_seed.groupby(["made_with", "where"]).seed.apply(sorted).to_dict()})
    return found


def _kind_order(kind: str, suffixes: list[str]) -> tuple:
    """Tasks in the registry's order (D3IL Avoiding, the paper's main task, first), then the table suffixes'."""
    from tasks.registry import task_names

    names = ["avoiding", *[t for t in task_names() if t != "avoiding"]]
    task, _, suffix = kind.rpartition("_")
    return (names.index(task) if task in names else len(names), task,
            suffixes.index(suffix) if suffix in suffixes else len(suffixes))


def provenance_section(tables: dict[str, pd.DataFrame]) -> str:
    rows = mixed_rows(tables)
    if not rows:
        return ""
    lines = ["## Provenance of pooled rows", "",
             "Rows of the tables above whose seeds come from tables made with other versions of the pinned "
             "packages (torch, mujoco, dm-control, gym-pusht, pymunk) or on another kind of CPU (other kernels can "
             "give other weights; where a checkpoint records another training machine than the one that deployed "
             "it, both are named). Their numbers pool instances of one recipe made apart.", "",
             "| Table | Row | Seeds: versions, machine |", "|---|---|---|"]
    for r in rows:
        row = dict(r["row"])
        method = row.pop("method")
        where = ", ".join(f"{k} {v}" for k, v in row.items())
        made = "; ".join(f"{', '.join(map(str, seeds))}: {versions}, {machine}"
                         for (versions, machine), seeds in r["made"].items())
        lines.append(f"| {r['kind']} | {method_label(method)} ({where}) | {made} |")
    return "\n".join(lines)
