"""Route-control section of the report (tables written by `slfm control`)."""

from __future__ import annotations

import re
import textwrap
from pathlib import Path

import numpy as np
import pandas as pd

from ..core import rng
from ..core.methods import label as method_label
from ..core.tables import save_figure
from .common import BACKEND_LABELS, GROUP, N_BOOTSTRAP

# The paper's selector results on D3IL Avoiding: joint route-and-task success over this many target routes.
PAPER_BREADTH = {10: 1.0, 15: 0.933, 24: 0.917}
PAPER_BREADTH_OF = {"avoiding": PAPER_BREADTH}  # per task: the paper has selector results on Avoiding only
REACHED = 0.5  # a target counts as reached when its held-out success rate is at least this
# One route-control form: the search, the schedule's shape, the source noise and the fit streams; with what the
# selector sets (the interface and its noise space), one route-control run's kind.
FORM = ["search", "slots", "every", "source_noise", "fit_episodes"]
INTERFACE = ["interface", "noise_space", "atoms"]
RUN_KIND = [*FORM, *INTERFACE]


def with_interface(rows: pd.DataFrame) -> pd.DataFrame:
    """Rows of tables made before the noise interface: a search set the handle, free sampling set nothing."""
    if "interface" in rows.columns:
        return rows
    return rows.assign(interface=np.where(rows.search == "none", "none", "handle"), noise_space="", atoms=0)


def fit_streams_text(n_fit: int) -> str:
    return f"{n_fit} fit stream" + ("" if n_fit == 1 else "s")


def interface_text(interface: str, noise_space: str, atoms: int) -> str:
    """'handle', 'noise (codebook, M = 4)', 'both (continuous)', '—' (free sampling only)."""
    if interface in ("none", "") or interface is None:
        return "—"
    if interface == "handle":
        return "handle"
    return f"{interface} ({noise_space}" + (f", M = {int(atoms)}" if noise_space == "codebook" else "") + ")"


def setting_text(slots: int, every: int, noise: str, n_fit: int) -> str:
    """A form less its search, in words: '4 x 5, held out (16 fit streams)', '24 x 1, fixed start (1 fit
    stream), source noise zero'. Searches of one setting are compared at equal candidate budget."""
    where = "fixed start (1 fit stream)" if int(n_fit) == 1 else f"held out ({fit_streams_text(int(n_fit))})"
    return f"{slots} x {every}, {where}" + ("" if noise == "stream" else f", source noise {noise}")


def form_text(search: str, slots: int, every: int, noise: str, n_fit: int) -> str:
    """A route-control form in words: 'exhaustive 4 x 5, held out (16 fit streams)'."""
    return f"{search} {setting_text(slots, every, noise, n_fit)}"


def _stream_matrix(g: pd.DataFrame, column: str) -> np.ndarray:
    """(targets, test streams) outcomes of one run's rows (the per-stream lists of `slfm control`)."""
    return np.array([np.asarray(v, dtype=float) for v in g.sort_values("target")[column]])


def _has_stream_outcomes(run_rows: pd.DataFrame) -> bool:
    return "test_hits" in run_rows and not run_rows.test_hits.isna().any() and not run_rows.free_hits.isna().any()


def controllability_gap(run_rows: pd.DataFrame, purpose: str) -> tuple[float, tuple[float, float]] | None:
    """Mean over seeds and targets of P(target | its schedule) - P(target | free sampling) on the held-out
    streams, with the 95% interval of `controllability_gap_replicates`. None for tables made before the
    per-stream outcomes were stored."""
    if not _has_stream_outcomes(run_rows):
        return None
    diffs = [_stream_matrix(g, "test_hits") - _stream_matrix(g, "free_hits") for _, g in run_rows.groupby("seed")]
    lo, hi = np.percentile(controllability_gap_replicates(run_rows, purpose), [2.5, 97.5])
    return float(np.mean([d.mean() for d in diffs])), (float(lo), float(hi))


def controllability_gap_replicates(run_rows: pd.DataFrame, purpose: str, n_boot: int = N_BOOTSTRAP) -> np.ndarray:
    """Bootstrap replicates of the controllability gap, hierarchical: seeds drawn with replacement, then targets
    within a drawn seed, then test streams within a drawn target (a stream's chosen and free rollouts paired)."""
    seeds = sorted(run_rows.seed.unique())
    diffs = [_stream_matrix(g, "test_hits") - _stream_matrix(g, "free_hits") for _, g in run_rows.groupby("seed")]
    pick_seed = np.minimum((rng.uniform(0, np.arange(n_boot), 0, f"report/gap/{purpose}/seeds", len(seeds))
                            * len(seeds)).astype(np.int64), len(seeds) - 1)
    per_seed_reps = []
    for j, d in enumerate(diffs):
        n_t, n_e = d.shape
        t = np.minimum((rng.uniform(0, np.arange(n_boot), j, f"report/gap/{purpose}/targets", n_t) * n_t)
                       .astype(np.int64), n_t - 1)
        e = np.minimum((rng.uniform(0, np.arange(n_boot), j, f"report/gap/{purpose}/streams", n_t * n_e) * n_e)
                       .astype(np.int64), n_e - 1).reshape(n_boot, n_t, n_e)
        per_seed_reps.append(d[t[:, :, None], e].mean(axis=(1, 2)))
    return np.stack(per_seed_reps, axis=1)[np.arange(n_boot)[:, None], pick_seed].mean(1)


def control_section(rows: pd.DataFrame, out: Path, task) -> str:
    rows = with_interface(rows)
    paper = PAPER_BREADTH_OF.get(task.name)
    breadth_text = ("Breadth: the first N targets in order of their free-sampling frequency (most frequent first), "
                    "beside the paper's selector (100% over 10 routes, 93.3% over 15, 91.7% over 24). "
                    if paper else "")
    lines = [f"## Route control through the handle ({task.label or task.name})", "",
             f"A selector chooses the handle every `every` policy calls for `slots` slots from the start; the "
             f"schedule of each target {task.outcome_name} is chosen on the fit episodes' streams and evaluated on "
             f"held-out test streams. *Reached*: targets whose held-out {task.outcome_name}-and-task success is at "
             f"least {REACHED}; *Test success*: mean over targets of the held-out success rate; *Free*: the same "
             f"rate for free sampling. {breadth_text}"
             "*Reached (in-sample)*: targets whose success on the fit streams the schedule was chosen on is at "
             "least the same bar (the paper's fixed-start form scores where it chooses); *Fit streams*: how many "
             "streams the schedule was chosen on (one: the fixed-start form). *Source noise*: "
             "`stream`, the draws a schedule does not set at its calls come from the streams as free sampling "
             "does; `zero`, they take fixed values (a forced handle's mean; with the noise interface the handle "
             "drawn at the uniform 0.5), and so do the calls after the last slot, so a rollout is the same on every "
             "stream that starts alike; `zero in the slots`, the same at the slots' calls only, the calls after "
             "the last slot sampling freely (tables made before `slfm control` fixed those too). *Interface*: "
             "what the selector sets, the handle, the initial source noise (a codebook of M atoms drawn once per "
             "run, or continuous vectors) or both.", ""]
    # Avoiding's rows name a backend, an obstacle radius and a preset; another task's a backend and a recipe
    group = GROUP if all(c in rows.columns for c in GROUP) else [c for c in ("backend", "recipe") if c in rows]
    for values, block in rows.groupby(group, sort=False):
        values = values if isinstance(values, tuple) else (values,)
        if group == GROUP:
            backend, radius, preset = values
            heading = f"{BACKEND_LABELS.get(backend, backend)} backend, L3 radius {radius:g}, preset `{preset}`"
        else:
            heading = ", ".join(f"{k} `{v}`" for k, v in zip(group, values, strict=True))
            backend, radius, preset = values[0], "", values[-1]
        lines += [f"### {heading}", "",
                  "| Method | Interface | Search | Slots x calls | Source noise | Fit streams | Seeds | Targets "
                  "| Reached (held-out) | Reached (in-sample) | Test success | Fit success | Free "
                  + ("| Breadth 10 / 15 / 24 (paper 1.000 / 0.933 / 0.917) |" if paper else "|"),
                  "|" + "---|" * (14 if paper else 13)]
        for (method, search, slots, every, noise, n_fit, iface, space, atoms), g in block.groupby(
                ["method", *RUN_KIND]):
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
            lines.append(f"| {method_label(method)} | {interface_text(iface, space, atoms)} | {search} | "
                         f"{slots} x {every} | {noise} | "
                         f"{int(n_fit) if searched else '—'} | {len(p)} | "
                         f"{int(p.targets.max())} | {reached_cell if searched else '—'} | "
                         f"{in_sample_cell if searched else '—'} | {fmt(p.test.mean())} | {fmt(p.fit.mean())} "
                         f"| {fmt(p.free.mean())} |" + (f" {breadth if searched else '—'} |" if paper else ""))
        lines.append("")
        name = f"{backend}-r{radius:g}-{preset}" if group == GROUP else f"{task.name}-{'-'.join(map(str, values))}"
        lines += interface_part(block, out, re.sub(r"[^A-Za-z0-9.]+", "_", name))
    shown = _figure_run(rows) if task.name in PAPER_BREADTH_OF else None  # the figure draws Avoiding's course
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
    first, steered through its handle (the figure colours the path by the active handle), its lowest
    seed, the most targets with a path."""
    if "path" not in rows:
        return None
    with_paths = rows[rows.path.notna()]
    if with_paths.empty:
        return None
    run_keys = [*GROUP, "method", "seed", *RUN_KIND]
    keys = with_paths.groupby(run_keys, sort=False).size().reset_index(name="n")
    keys["not_slfm"] = keys.method != "slfm"
    keys["not_handle"] = keys.interface != "handle"
    best = keys.sort_values(["not_slfm", "not_handle", "seed", "n"], ascending=[True, True, True, False],
                            kind="stable").iloc[0]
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


def _budget_curve(g: pd.DataFrame) -> pd.DataFrame | None:
    """Mean over seeds and targets of the best-of-N fit and test success at each candidate budget N."""
    if "budget_candidates" not in g or g.budget_candidates.isna().any():
        return None
    rows = [{"seed": r.seed, "n": int(n), "fit": float(f), "test": float(t)} for r in g.itertuples()
            for n, f, t in zip(r.budget_candidates, r.budget_fit_success, r.budget_test_success, strict=True)]
    curve = pd.DataFrame(rows).groupby(["seed", "n"]).mean().groupby("n").mean()
    return curve.reset_index()


def interface_runs(block: pd.DataFrame) -> list[tuple[tuple, pd.DataFrame]]:
    """((method, interface, noise space, atoms, search, slots, every, source noise, fit streams), rows) of every
    searched route-control run kind of one setting, for the comparison across interfaces."""
    searched = block[block.search != "none"]
    keys = ["method", *INTERFACE, *FORM]
    return list(searched.groupby(keys, sort=True))


def interface_part(block: pd.DataFrame, out: Path, name: str) -> list[str]:
    """The interfaces at equal budget: per method, interface and form the targets reached, the controllability
    gap with its interval and the best-of-N success at the full budget; a figure of both, and of the best-of-N
    curves, where any run but the handle's exists."""
    runs = interface_runs(block)
    if all(k[1] == "handle" for k, _ in runs):
        return []
    lines = ["#### What the selector sets, at equal budget", "",
             "Each route-control run kind by what its selector sets. *Gap*: the controllability gap, the mean over "
             "targets of P(target | its schedule) - P(target | free sampling) on the held-out streams, 95% interval "
             "of a bootstrap over seeds, targets and test streams (paired). *Budget*: candidate schedules the "
             "search evaluated per target; `control_budget_*.png` draws the best-of-N curve (the schedule the "
             "search would choose from its first N candidates, scored on the test streams).", "",
             "| Method | Interface | Form | Seeds | Reached (held-out) | Reached (in-sample) | Gap [95%] | "
             "Test success | Budget |", "|---|---|---|---|---|---|---|---|---|"]
    summary = []
    for key, g in runs:
        method, iface, space, atoms, search, slots, every, noise, n_fit = key
        per_seed = g.groupby("seed")
        reached = per_seed.test_success.apply(lambda v: float((v >= REACHED).sum()))
        in_sample = per_seed.fit_success.apply(lambda v: float((v >= REACHED).sum()))
        gap = controllability_gap(g, f"{name}/{'/'.join(map(str, key))}")
        curve = _budget_curve(g)
        budget = "—" if curve is None else str(int(curve.n.max()))
        gap_text = "—" if gap is None else f"{gap[0]:+.3f} [{gap[1][0]:+.3f}, {gap[1][1]:+.3f}]"
        form = form_text(search, slots, every, noise, n_fit)
        lines.append(f"| {method_label(method)} | {interface_text(iface, space, atoms)} | {form} | {len(reached)} | "
                     f"{reached.mean():.1f} | {in_sample.mean():.1f} | {gap_text} | "
                     f"{g.test_success.mean():.3f} | {budget} |")
        summary.append({"method": method, "interface": interface_text(iface, space, atoms), "form": form,
                        "search": search, "setting": setting_text(slots, every, noise, n_fit),
                        "reached": reached.to_numpy(), "gap": gap, "curve": curve})
    lines.append("")
    figure, budget_figure = out / f"control_interfaces_{name}.png", out / f"control_budget_{name}.png"
    interfaces_figure(summary, figure)
    lines += [f"`{figure.name}`: targets reached on held-out streams (dots: seeds) and the controllability gap "
              "(bars: 95% interval) per method and interface, one panel per form.", ""]
    if any(s["curve"] is not None for s in summary):
        budget_figure_draw(summary, budget_figure)
        lines += [f"`{budget_figure.name}`: best-of-N held-out success (mean over targets and seeds) against the "
                  "number of candidate schedules evaluated, one panel per schedule shape and fit form with every "
                  "search of it (named in the legend), so interfaces are compared at equal search cost.", ""]
    return lines


PANELS_PER_ROW = 4
TITLE_WIDTH = 44  # characters a panel title line holds at fontsize 8 without running into its neighbour


def _panel_grid(n_panels: int, rows_per_panel: int = 1) -> tuple[int, int]:
    """(figure rows, columns) of `n_panels` panels, at most PANELS_PER_ROW side by side."""
    columns = min(n_panels, PANELS_PER_ROW)
    return rows_per_panel * -(-n_panels // columns), columns


def interfaces_figure(summary: list[dict], target: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    forms = sorted({s["form"] for s in summary})
    n_rows, n_cols = _panel_grid(len(forms), rows_per_panel=2)
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(3.6 * n_cols, 3.0 * n_rows), squeeze=False)
    for i_form, form in enumerate(forms):
        row, col = 2 * (i_form // n_cols), i_form % n_cols
        mine = [s for s in summary if s["form"] == form]
        labels = [f"{method_label(s['method'])}\n{s['interface']}" for s in mine]
        x = np.arange(len(mine))
        top, bottom = axes[row, col], axes[row + 1, col]
        for i, s in enumerate(mine):
            top.scatter(np.full(len(s["reached"]), i), s["reached"], s=14, color="tab:blue")
            top.hlines(s["reached"].mean(), i - 0.3, i + 0.3, color="k")
            if s["gap"] is not None:
                point, (lo, hi) = s["gap"]
                bottom.errorbar(i, point, yerr=[[point - lo], [hi - point]], fmt="o", color="tab:orange", capsize=3)
        for ax in (top, bottom):
            ax.set_xticks(x, labels, fontsize=6, rotation=30, ha="right")
        top.set_title(textwrap.fill(form, TITLE_WIDTH), fontsize=8)
        top.set_ylabel("targets reached (held out)" if col == 0 else "")
        bottom.axhline(0, color="0.6", lw=0.6)
        bottom.set_ylabel("controllability gap" if col == 0 else "")
    for i_empty in range(len(forms), (n_rows // 2) * n_cols):
        for ax in axes[2 * (i_empty // n_cols):2 * (i_empty // n_cols) + 2, i_empty % n_cols]:
            ax.set_visible(False)
    save_figure(fig, target)


def budget_panels(summary: list[dict]) -> dict[str, list[dict]]:
    """The best-of-N figure's panels: per setting (schedule shape, source noise, fit streams) the run kinds with
    a budget curve, whatever their search, so an exhaustive and a CEM run of one setting share a panel."""
    panels: dict[str, list[dict]] = {}
    for s in summary:
        if s["curve"] is not None:
            panels.setdefault(s["setting"], []).append(s)
    return dict(sorted(panels.items()))


def budget_figure_draw(summary: list[dict], target: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = budget_panels(summary)
    n_rows, n_cols = _panel_grid(len(panels))
    fig, axes = plt.subplots(n_rows, n_cols, figsize=(3.8 * n_cols, 3.2 * n_rows), squeeze=False)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    for ax, (setting, curves) in zip(axes.flat[:len(panels)], panels.items(), strict=True):
        for s in curves:
            ax.plot(s["curve"].n, s["curve"].test, marker="o", ms=3,
                    label=f"{method_label(s['method'])}, {s['interface']}, {s['search']}")
        ax.set_xscale("log", base=2)
        ax.set_xlabel("candidate schedules evaluated (N)")
        ax.set_ylabel("best-of-N held-out success")
        ax.set_title(textwrap.fill(setting, TITLE_WIDTH), fontsize=8)
        ax.legend(fontsize=6)
    save_figure(fig, target)
