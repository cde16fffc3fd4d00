"""The report of a task without sections of its own (a plugin task, D4RL Kitchen): per method and recipe its
free-deployment success, outcome entropy and metrics, and per decision rule what the same-prefix
interventions changed, from the task's tables as the generic protocols write them."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from ..core.methods import label as method_label
from .common import interval

RECIPE = ["recipe"]


def outcome_entropy(outcomes: pd.Series, success: pd.Series, n_labels: int | None) -> float:
    """Shannon entropy of the outcome frequencies of successful episodes, divided by ln of the number of possible
    outcomes (of the distinct ones seen, where the task's set is not finite); 0 with fewer than two."""
    kept = outcomes[success.to_numpy(bool)]
    n = n_labels if n_labels is not None else kept.nunique()
    if len(kept) == 0 or n < 2:
        return 0.0
    p = kept.value_counts(normalize=True).to_numpy()
    return float(-(p * np.log(p)).sum() / math.log(n))


def episodes_section(task, episodes: pd.DataFrame) -> str:
    labels = None if task.outcome_labels is None else len(task.outcome_labels)
    metrics = [m for m in task.metrics if m in episodes.columns and episodes[m].dtype.kind in "fbiu"]
    lines = [f"## {task.label or task.name}: free deployment", "",
             f"Per method and training recipe, mean ± s.d. over seeds of each seed's success, {task.outcome_name} "
             f"entropy (successful episodes, normalised by ln of the {'possible' if labels else 'observed'} "
             f"{task.outcome_name}s) and the task's metrics.", "",
             "| Method | Recipe | Seeds | Episodes | Success | Outcome entropy | " + " | ".join(metrics)
             + (" |" if metrics else "|"), "|" + "---|" * (6 + len(metrics))]
    for (recipe, method), g in episodes.groupby([*RECIPE, "method"], sort=True):
        per_seed = g.groupby("seed")
        success = per_seed.success.mean()
        entropy = per_seed.apply(lambda s: outcome_entropy(s[task.outcome_name], s.success, labels))
        cells = [_spread(success), _spread(entropy)] + [_spread(per_seed[m].mean()) for m in metrics]
        lines.append(f"| {method_label(method)} | `{recipe}` | {len(success)} | {len(g)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def interventions_section(task, pairs: pd.DataFrame) -> str:
    prefix = task.pair_outcome_prefix or task.outcome_name
    df = pairs.assign(changed=(pairs[f"{prefix}_a"] != pairs[f"{prefix}_b"]).astype(float),
                      both_success=(pairs.success_a & pairs.success_b).astype(float))
    lines = [f"## {task.label or task.name}: same-prefix interventions", "",
             f"Per decision rule, method and intervention: the share of pairs whose {task.outcome_name} differs and "
             "whose branches both succeed (two-level bootstrap 95% interval: seeds, then matched states).", "",
             "| Rule | Method | Recipe | Intervention | Seeds | States | Pairs | Outcome changed | Both success |",
             "|---|---|---|---|---|---|---|---|---|"]
    for (rule, method, recipe, kind), g in df.groupby(["decision_rule", "method", *RECIPE, "intervention"],
                                                      sort=True):
        cells = []
        for metric in ("changed", "both_success"):
            lo, hi = interval(g[metric].to_numpy(float), g.seed.to_numpy(), g.state_id.to_numpy(),
                              f"generic/{task.name}/{rule}/{method}/{recipe}/{kind}/{metric}")
            cells.append(f"{g[metric].mean():.3f} ({lo:.3f}–{hi:.3f})")
        n_states = g.drop_duplicates(["seed", "state_id"]).shape[0]
        lines.append(f"| `{rule}` | {method_label(method)} | `{recipe}` | {kind} | {g.seed.nunique()} | {n_states} | "
                     f"{len(g)} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines)


def _spread(values: pd.Series) -> str:
    v = values.to_numpy(float)
    return f"{v.mean():.3f}" + (f" ± {v.std(ddof=1):.3f}" if len(v) > 1 else "")


def task_sections(task, tables: dict[str, pd.DataFrame], out: Path) -> tuple[list[str], dict]:
    """The sections of a task without report code of its own, and nothing derived for the scorecard."""
    sections = []
    if f"{task.name}_episodes" in tables:
        sections.append(episodes_section(task, tables[f"{task.name}_episodes"]))
    if f"{task.name}_interventions" in tables:
        sections.append(interventions_section(task, tables[f"{task.name}_interventions"]))
    return sections, {}
