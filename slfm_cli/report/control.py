"""Route-control section of the report (tables written by `slfm control`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..core.methods import label as method_label
from .common import BACKEND_LABELS, GROUP, save_figure

# The paper's selector results on D3IL Avoiding: joint route-and-task success over this many target routes.
PAPER_BREADTH = {10: 1.0, 15: 0.933, 24: 0.917}
REACHED = 0.5  # a target counts as reached when its held-out success rate is at least this
# One route-control form: the search, the schedule's shape, the source noise and the fit streams.
FORM = ["search", "slots", "every", "source_noise", "fit_episodes"]


def fit_streams_text(n_fit: int) -> str:
    return f"{n_fit} fit stream" + ("" if n_fit == 1 else "s")


def control_section(rows: pd.DataFrame, out: Path) -> str:
    lines = ["## Route control through the handle (D3IL Avoiding)", "",
             "A selector chooses the handle every `every` policy calls for `slots` slots from the start; the "
             "schedule of each target route is chosen on the fit episodes' streams and evaluated on held-out "
             f"test streams. *Reached*: targets whose held-out route-and-task success is at least {REACHED}; "
             "*Test success*: mean over targets of the held-out success rate; *Free*: the same rate for free "
             "sampling. Breadth: the first N targets in order of their free-sampling frequency (most frequent "
             "first), beside the paper's selector (100% over 10 routes, 93.3% over 15, 91.7% over 24). "
             "*Reached (in-sample)*: targets whose success on the fit streams the schedule was chosen on is at "
             "least the same bar (the paper's fixed-start form scores where it chooses); *Fit streams*: how many "
             "streams the schedule was chosen on (one: the fixed-start form). *Source noise*: "
             "`stream`, the scheduled calls draw their source noise as free sampling does; `zero`, they take the "
             "forced handle's mean, so a fully scheduled rollout is the same on every stream.", ""]
    for (backend, radius, preset), block in rows.groupby(GROUP, sort=False):
        lines += [f"### {BACKEND_LABELS.get(backend, backend)} backend, L3 radius {radius:g}, preset `{preset}`", "",
                  "| Method | Search | Slots x calls | Source noise | Fit streams | Seeds | Targets "
                  "| Reached (held-out) | Reached (in-sample) | Test success | Fit success | Free "
                  "| Breadth 10 / 15 / 24 (paper 1.000 / 0.933 / 0.917) |", "|" + "---|" * 13]
        for (method, search, slots, every, noise, n_fit), g in block.groupby(["method", *FORM]):
            per_seed = []
            for _, s in g.groupby("seed"):
                order = s.sort_values("free_success", ascending=False, kind="stable")
                reached = order.test_success >= REACHED
                in_sample = np.nan if s.fit_success.isna().any() else (s.fit_success >= REACHED).sum()
                per_seed.append({"reached": reached.sum(), "in_sample": in_sample,
                                 "targets": len(s), "test": s.test_success.mean(),
                                 "fit": s.fit_success.mean(), "free": s.free_success.mean(),
                                 **{n: reached.iloc[:n].mean() if len(s) >= n else np.nan for n in PAPER_BREADTH}})
            p = pd.DataFrame(per_seed)
            breadth = " / ".join("—" if p[n].isna().all() else f"{p[n].mean():.3f}" for n in PAPER_BREADTH)
            reached_cell, in_sample_cell = (", ".join("—" if np.isnan(r) else f"{int(r)}/{int(t)}"
                                                      for r, t in zip(p[c].astype(float), p.targets, strict=True))
                                            for c in ("reached", "in_sample"))
            fmt = lambda v: "—" if np.isnan(v) else f"{v:.3f}"  # noqa: E731
            searched = search != "none"
            lines.append(f"| {method_label(method)} | {search} | {slots} x {every} | {noise} | "
                         f"{int(n_fit) if searched else '—'} | {len(p)} | "
                         f"{int(p.targets.max())} | {reached_cell if searched else '—'} | "
                         f"{in_sample_cell if searched else '—'} | {fmt(p.test.mean())} | {fmt(p.fit.mean())} "
                         f"| {fmt(p.free.mean())} | {breadth if searched else '—'} |")
        lines.append("")
    shown = _figure_run(rows)
    if shown is not None:
        route_figure(shown, out / "control_routes.png")
        first = shown.iloc[0]
        lines += [f"`control_routes.png`: for {method_label(first.method)} seed {first.seed} "
                  f"(preset `{first.preset}`, {first.search} search, source noise {first.source_noise}, "
                  f"{fit_streams_text(int(first.fit_episodes))}), one "
                  "held-out rollout per target that reached it "
                  f"({int(shown.path.notna().sum())} of {len(shown)} targets), the TCP path coloured by the "
                  "handle active on each step; circles mark the selector's decisions, grey panels the targets "
                  "no held-out stream reached.", ""]
    return "\n".join(lines)


def _figure_run(rows: pd.DataFrame) -> pd.DataFrame | None:
    """The run (setting, method, seed, search, schedule shape) whose paths the figure shows: SL-FM
    first, its lowest seed, the most targets with a path."""
    if "path" not in rows:
        return None
    with_paths = rows[rows.path.notna()]
    if with_paths.empty:
        return None
    run_keys = [*GROUP, "method", "seed", *FORM]
    keys = with_paths.groupby(run_keys, sort=False).size().reset_index(name="n")
    keys["not_slfm"] = keys.method != "slfm"
    best = keys.sort_values(["not_slfm", "seed", "n"], ascending=[True, True, False], kind="stable").iloc[0]
    return rows[rows[run_keys].eq(best[run_keys]).all(axis=1)]


def route_figure(run: pd.DataFrame, target: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Circle

    from tasks.avoiding import SUCCESS_Y
    from tasks.avoiding_scene import obstacle_table

    run = run.sort_values("target")
    n_cols = 6
    n_rows = -(-len(run) // n_cols)
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(2.4 * n_cols, 2.2 * n_rows), squeeze=False)
    colours = plt.get_cmap("tab10")
    for ax in axes.flat[len(run):]:
        ax.set_visible(False)
    for ax, row in zip(axes.flat, run.itertuples(), strict=False):
        for _name, x, y, r, _h in obstacle_table(row.l3_radius):
            ax.add_patch(Circle((y, x), r, color="k"))
        ax.axvline(SUCCESS_Y, color="g", lw=0.6)
        if row.path is None or (isinstance(row.path, float) and np.isnan(row.path)):
            ax.set_facecolor("0.9")
            ax.set_title(f"{row.target}: not reached", fontsize=8)
        else:
            xy = np.asarray(row.path, dtype=np.float64).reshape(-1, 2)
            pts = xy[:, ::-1]  # (y, x): the robot moves along y, as in the rollout figure
            handle = np.asarray(row.path_handle)
            segments = np.stack([pts[:-1], pts[1:]], axis=1)
            ax.add_collection(LineCollection(segments, colors=[colours(int(h) % 10) for h in handle], lw=1.4))
            decided = np.asarray(row.path_decisions, dtype=np.int64)
            ax.scatter(pts[decided, 0], pts[decided, 1], s=14, facecolors="none", edgecolors="k", lw=0.7,
                       zorder=3)
            ax.set_title(f"{row.target}: {row.schedule} (test {row.test_success:.2f})", fontsize=8)
        ax.set_xlim(-0.32, 0.42)
        ax.set_ylim(0.18, 0.82)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
    handles = sorted({int(h) for p in run.path_handle.dropna() for h in p})
    fig.legend([plt.Line2D([], [], color=colours(h % 10)) for h in handles], [f"handle {h}" for h in handles],
               loc="lower center", ncol=max(len(handles), 1), fontsize=8, frameon=False)
    save_figure(fig, target, rect=(0, 0.04, 1, 1))  # room for the legend under the panels
