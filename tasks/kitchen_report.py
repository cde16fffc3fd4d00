"""Kitchen's report pieces, from a deployment's per-episode table (tasks/kitchen_task.py writes its columns):
the 500-step completion summary (the paper's Kitchen table) and the source-handle / subtask correlation
heat map (the paper's Kitchen figure B).

Handle / subtask correlation. A policy call is attributed to the subtask its episode completes next: call c
of an episode runs at env step c * execute_steps (every call happens when the previous chunk's
execute_steps actions are used up), and it works toward the first subtask whose completion step is later
than that. Calls after the episode's last completion work toward none and are left out. Over the
attributed calls of all episodes, entry (k, j) is the Pearson correlation (the phi coefficient) of the two
indicators "the call drew handle k" and "the call works toward subtask j": positive where a handle is
drawn more while a subtask is under way than otherwise. NaN where either indicator is constant (a handle
never drawn, a subtask never completed).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from tasks.kitchen import NOT_DONE, SUBTASKS, subtask_column

SEED_OFFSET_STRIDE = 8  # the paper's eight environments per evaluation seed offset


def call_subtasks(episodes: pd.DataFrame, execute_steps: int) -> pd.DataFrame:
    """One row per policy call (episode, call, step, handle, subtask), subtask the one the call works toward
    ('none' after the episode's last completion)."""
    if execute_steps < 1:
        raise ValueError("execute_steps must be >= 1")
    missing = [c for c in ("episode", "handles", *map(subtask_column, SUBTASKS)) if c not in episodes]
    if missing:
        raise ValueError(f"not a Kitchen episode table: no column {', '.join(missing)}")
    rows = []
    for _, ep in episodes.iterrows():
        handles = np.asarray(ep["handles"], dtype=np.int64)
        steps = np.arange(len(handles)) * execute_steps
        done = np.array([ep[subtask_column(t)] for t in SUBTASKS], dtype=np.int64)
        # completion steps in order (ties: SUBTASKS order), and the subtask each call's step precedes
        order = sorted((int(s), i) for i, s in enumerate(done) if s != NOT_DONE)
        ends = np.array([s for s, _ in order], dtype=np.int64)
        nxt = np.searchsorted(ends, steps, side="right")
        names = np.array([SUBTASKS[i] for _, i in order] + ["none"])
        rows.append(pd.DataFrame({"episode": ep["episode"], "call": np.arange(len(handles)), "step": steps,
                                  "handle": handles, "subtask": names[nxt]}))
    if not rows:
        return pd.DataFrame(columns=["episode", "call", "step", "handle", "subtask"])
    return pd.concat(rows, ignore_index=True)


def handle_subtask_correlation(episodes: pd.DataFrame, execute_steps: int, n_handles: int) -> pd.DataFrame:
    """(n_handles x 7) phi coefficients between drawing handle k and working toward subtask j (see the module
    docstring); index `z0`.., columns SUBTASKS."""
    calls = call_subtasks(episodes, execute_steps)
    calls = calls[calls.subtask != "none"]
    if len(calls) and (calls.handle.min() < 0 or calls.handle.max() >= n_handles):
        raise ValueError(f"handles outside [0, {n_handles}) in the episode table (a policy without handles "
                         "records none)")
    handle = np.equal.outer(calls.handle.to_numpy(), np.arange(n_handles)).astype(np.float64)
    subtask = np.equal.outer(calls.subtask.to_numpy(), np.array(SUBTASKS)).astype(np.float64)
    out = np.full((n_handles, len(SUBTASKS)), np.nan)
    if len(calls) >= 2:
        h, s = handle - handle.mean(0), subtask - subtask.mean(0)
        norm = np.outer(np.sqrt((h * h).sum(0)), np.sqrt((s * s).sum(0)))
        with np.errstate(invalid="ignore", divide="ignore"):
            out = np.where(norm > 0, (h.T @ s) / norm, np.nan)
    return pd.DataFrame(out, index=[f"z{k}" for k in range(n_handles)], columns=list(SUBTASKS))


def handle_subtask_figure(correlation: pd.DataFrame, target: Path, title: str = "") -> Path:
    """The heat map of a handle_subtask_correlation (handles as rows, subtasks as columns), as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from slfm_cli.core.tables import save_figure

    values = correlation.to_numpy(dtype=np.float64)
    finite = values[np.isfinite(values)]
    limit = max(float(np.abs(finite).max()) if len(finite) else 0.0, 0.05)
    fig, ax = plt.subplots(figsize=(1.0 + 0.9 * values.shape[1], 1.0 + 0.45 * values.shape[0]))
    image = ax.imshow(np.ma.masked_invalid(values), cmap="RdBu_r", vmin=-limit, vmax=limit, aspect="auto")
    ax.set_xticks(range(values.shape[1]), [c.replace(" ", "\n") for c in correlation.columns], fontsize=8)
    ax.set_yticks(range(values.shape[0]), correlation.index, fontsize=8)
    for (k, j), v in np.ndenumerate(values):
        ax.text(j, k, "n/a" if not np.isfinite(v) else f"{v:+.2f}", ha="center", va="center", fontsize=7,
                color="0.4" if not np.isfinite(v) else ("white" if abs(v) > 0.6 * limit else "black"))
    ax.set_xlabel("subtask under way")
    ax.set_ylabel("source handle")
    ax.set_title(title or "source-handle / subtask correlation (phi)", fontsize=9)
    fig.colorbar(image, ax=ax, fraction=0.04)
    target = Path(target)
    save_figure(fig, target)  # written whole, then renamed: never a half-written figure
    return target


def kitchen_summary(episodes: pd.DataFrame) -> pd.DataFrame:
    """Per method and training seed: the 7-subtask completion (mean, and its standard deviation over the
    evaluation seed offsets, reset seeds grouped by SEED_OFFSET_STRIDE), the four-target score and success
    (all four targets), over 500-step rollouts."""
    df = episodes.assign(seed_offset=episodes.reset_seed // SEED_OFFSET_STRIDE * SEED_OFFSET_STRIDE)
    rows = []
    for (method, seed), group in df.groupby(["method", "seed"], sort=True):
        per_offset = group.groupby("seed_offset").completed.mean()
        rows.append({"method": method, "seed": seed, "episodes": len(group), "seed_offsets": len(per_offset),
                     "completed": group.completed.mean(),
                     "completed_sd": per_offset.std(ddof=1) if len(per_offset) > 1 else np.nan,
                     "four_target": group.four_target.mean(), "success": group.success.mean()})
    return pd.DataFrame(rows)
