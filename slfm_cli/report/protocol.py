"""Same-prefix protocol sections of the report: per-rule tables, handle-vs-noise contrasts, depth figure.

Uncertainty is a two-level bootstrap: training seeds are resampled, then matched states within
each drawn seed (a state's pairs stay together), so the interval covers both the variation
between trained policies and between decision states. Per-seed means are listed beside it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..core.methods import label as method_label
from ..core.tables import save_figure
from .common import BACKEND_LABELS, GROUP, base_preset, interval, two_level_bootstrap

METRICS = ("future_sep_m", "route_changed", "both_success", "both_success_route_change")
KIND_ORDER = ["noise_resample", "change_z", "change_handle", "same_handle_new_noise", "same_noise", "same_handle"]
METHOD_ORDER = ["fm", "cpd", "z-field", "mm-fm", "modal-coupling", "slfm-nolift", "slfm"]  # the paper's order
# The paper's same-prefix intervention table: future sep. (m), route changed, both success,
# both-success route change.
PAPER_INTERVENTION = {
    ("fm", "noise_resample"): (0.190, 0.767, 0.428, 0.286),
    ("z-field", "change_z"): (0.273, 0.930, 0.455, 0.421),
    ("slfm", "same_handle"): (0.000, 0.000, 0.787, 0.000),
    ("slfm", "change_handle"): (0.287, 0.911, 0.639, 0.578),
}
CHANGED = {"slfm": "change_handle", "fm": "noise_resample", "z-field": "change_z"}
NO_PRIOR_KINDS = ("noise_resample", "same_noise")  # a method without a handle prior: no entropy test
# A rule's definition beyond its label: rows that differ in it never share a row or a contrast.
DEFINITION = ["entropy_threshold", "min_prefix_calls"]
# Two sides of a contrast must have decided at comparable states: medians of the decision step within
# this many env steps (one policy call executes a few), open shares of each route digit within this.
DECISION_STEP_TOLERANCE = 5
OPEN_SHARE_TOLERANCE = 0.10


def prepare(pairs: pd.DataFrame) -> pd.DataFrame:
    df = pairs.copy()
    for column, default in (("decision_rule", "band"), ("decision_depth", np.nan), ("window", 5),
                            ("entropy_threshold", 0.5), ("min_prefix_calls", 0)):
        if column not in df.columns:  # tables made before decision rules (and their definitions) were named
            df[column] = default
    df["entropy_threshold"] = df.entropy_threshold.where(~df.intervention.isin(NO_PRIOR_KINDS), 0.0).astype(float)
    df["min_prefix_calls"] = df.min_prefix_calls.astype(int)
    df["route_changed"] = (df.route_a != df.route_b).astype(float)
    df["both_success"] = (df.success_a & df.success_b).astype(float)
    df["both_success_route_change"] = df.both_success * df.route_changed
    df["one_fails_route_change"] = df.route_changed * (df.success_a != df.success_b)
    df["both_fail_route_change"] = df.route_changed * (~df.success_a & ~df.success_b)
    df["cluster"] = df.seed.astype(str) + "/" + df.state_id.astype(str)
    return df


def _rule_order(df: pd.DataFrame) -> list[str]:
    rules = df.drop_duplicates("decision_rule")[["decision_rule", "decision_depth"]]
    rules = rules.assign(band=rules.decision_rule == "band").sort_values(["band", "decision_depth"],
                                                                          ascending=[False, True])
    return rules.decision_rule.tolist()


def _rank(item):
    method, kind = item
    return (METHOD_ORDER.index(method) if method in METHOD_ORDER else 99, method,
            KIND_ORDER.index(kind) if kind in KIND_ORDER else 9)


def digit_in_question(depth: float) -> int | None:
    """The route level (0-based) a depth rule decides before: the first level whose band starts beyond y = depth
    (L1 for y < -0.13, L2 for y < 0.05, L3 beyond); None for the band rule (NaN depth)."""
    from tasks.avoiding import BAND_HALF_WIDTH, L1_Y, L2_Y

    if depth is None or np.isnan(depth):
        return None
    for level, y in enumerate((L1_Y, L2_Y)):
        if depth < y - BAND_HALF_WIDTH:
            return level
    return 2


def open_at(g: pd.DataFrame, level: int) -> pd.DataFrame:
    """The pairs of the decision states whose route digit at `level` was still open at the decision."""
    return g[g.route_at_decision.str[level] == "-"]


def decision_label(depth: float) -> str:
    """'decision at y >= -0.15': a depth rule in words, naming the depth rather than the level it precedes."""
    return f"decision at y >= {depth:g}"


def _open_shares(g: pd.DataFrame) -> np.ndarray | None:
    """Share of decision states whose L1, L2, L3 digit was still open; None when not recorded."""
    states = g.drop_duplicates("cluster")
    if "route_at_decision" not in states.columns or states.route_at_decision.isna().all():
        return None
    return np.array([(states.route_at_decision.str[i] == "-").mean() for i in range(3)])


def _open_digits(g: pd.DataFrame) -> str:
    shares = _open_shares(g)
    return "—" if shares is None else "/".join(f"{v:.2f}" for v in shares)


def _definition(g: pd.DataFrame) -> str:
    """'H>=0.5 ln K' (with ', call>=N' when a minimum prefix is set): the rule's definition of these rows."""
    parts = []
    for (threshold, min_calls), _ in g.groupby(DEFINITION, sort=True):
        parts.append(f"H>={threshold:g} ln K" + (f", call>={min_calls}" if min_calls else ""))
    return "; ".join(parts)


def median_decision_step(g: pd.DataFrame) -> float:
    """The median decision step over the matched states of a set of pairs (each state counted once)."""
    return g.drop_duplicates("cluster").decision_step.median()


def decision_states(g: pd.DataFrame) -> str:
    """'median step 20, open 0.06/1.00/1.00': the summary of the states a set of pairs decided at."""
    return f"step {median_decision_step(g):g}, open {_open_digits(g)}"


def comparability(a: pd.DataFrame, b: pd.DataFrame) -> str | None:
    """Why the pairs a and b decided at incomparable states (None when they are comparable): other rule
    definitions, or decision-state summaries further apart than the stated tolerances."""
    if _definition(a) != _definition(b):
        return f"rule definitions differ ({_definition(a)} vs {_definition(b)})"
    step_a, step_b = median_decision_step(a), median_decision_step(b)
    if abs(step_a - step_b) > DECISION_STEP_TOLERANCE:
        return f"median decision steps {step_a:g} vs {step_b:g} differ by more than {DECISION_STEP_TOLERANCE}"
    open_a, open_b = _open_shares(a), _open_shares(b)
    if open_a is not None and open_b is not None:
        far = [f"L{i + 1} {open_a[i]:.2f} vs {open_b[i]:.2f}" for i in range(3)
               if abs(open_a[i] - open_b[i]) > OPEN_SHARE_TOLERANCE + 1e-12]
        if far:
            return f"open shares differ by more than {OPEN_SHARE_TOLERANCE:g} ({', '.join(far)})"
    return None


def intervention_section(pairs: pd.DataFrame, out: Path | None = None) -> str:
    df = prepare(pairs)
    lines = ["## Same-prefix source intervention (D3IL Avoiding)", "",
             "Pairs of branches from one replayed prefix that differ only inside the intervention window, per "
             "decision rule (`band`: first call in the pre-obstacle band; `depth>=y`: first call whose observed "
             "y reaches y). Mean over pairs with a two-level bootstrap 95% interval (training seeds, then matched "
             "states within a seed); paper values in brackets. *Episodes*: matched episodes; *States*: distinct "
             "physical decision states (distinct observation histories); *Open L1/L2/L3*: share of states whose "
             "route digit was still open at the decision. *Route-change split*: share of pairs whose routes "
             "differ with both succeeding / exactly one failing / both failing. `same_handle_new_noise` holds "
             "the handle and redraws only the source noise inside the window. *Chunk gap*: distance between the two "
             "action chunks the policy produced at the decision call (commanded displacements, flattened), over the "
             "seeds whose tables record it (named when not all do).", ""]
    header = ["| Method | Intervention | Rule definition | Seeds | Episodes | States | Decision step (median) "
              "| Open L1/L2/L3 | Pairs | Future sep. (m) | Route changed | Both success | Both-succ. route chg. "
              "| Route-change split | Route changed per seed | Chunk gap (mm) |", "|" + "---|" * 16]
    for (backend, radius, preset, window), block in df.groupby([*GROUP, "window"], sort=False):
        for rule in _rule_order(block):
            g_rule = block[block.decision_rule == rule]
            where = f"{backend}/{preset}/{rule}" + ("" if window == 5 else f"/w{window}")
            lines += [f"### {BACKEND_LABELS.get(backend, backend)} backend, L3 radius {radius:g}, preset `{preset}`, "
                      f"window {window}, decision rule `{rule}`", "", *header]
            for (method, kind, *_), g in sorted(g_rule.groupby(["method", "intervention", *DEFINITION]),
                                                key=lambda x: (_rank(x[0][:2]), x[0][2:])):
                lines.append(_row(method, kind, g, where))
            lines.append("")
            lines += _contrasts(g_rule, where)
    lines += settings_section(df)
    # the figures show the main run: the setting (backend, geometry, preset, window) with the most pairs
    main = df.groupby([*GROUP, "window"], sort=False).size().idxmax()
    df = df[df[[*GROUP, "window"]].eq(pd.Series(main, index=[*GROUP, "window"])).all(axis=1)]
    if out is not None and df.decision_rule.str.startswith("depth").any():
        figure = out / "intervention_depth.png"
        depth_figure(df[df.decision_rule.str.startswith("depth")], figure)
        lines += [f"![route change against decision depth]({figure.name})", ""]
    if out is not None and "path" in df.columns and df.path.notna().any():
        figure = out / "intervention_branches.png"
        branch_figure(df, figure)
        lines += ["Branches from one matched state per decision rule (the first with stored paths; first seed of "
                  "each method): the TCP after every step from the decision on, coloured by forced handle (FM: "
                  "noise branch); black dot = the TCP one step after the decision; grey = obstacles.", "",
                  f"![branches per decision rule]({figure.name})", ""]
    return "\n".join(lines)


def settings_section(df: pd.DataFrame) -> list[str]:
    """Issue 10's diagnosis: per depth, how the handle's effect moves with the SL-FM setting and window.

    Shown when SL-FM's depth-rule rows span more than one (preset, window). Each SL-FM setting is
    compared with FM trained with its base preset and intervened with the same window."""
    depth = df[df.decision_rule.str.startswith("depth")]
    slfm = depth[depth.method == "slfm"]
    lines = []
    for (backend, radius), block in slfm.groupby(["backend", "l3_radius"], sort=False):
        settings = block.drop_duplicates(["preset", "window"])[["preset", "window"]]
        if len(settings) < 2:
            continue
        fm = depth[(depth.method == "fm") & (depth.backend == backend) & (depth.l3_radius == radius)]
        lines += [f"### Handle vs noise across settings ({BACKEND_LABELS.get(backend, backend)} backend, L3 radius "
                  f"{radius:g})", "",
                  "Route changed after the decision, per SL-FM setting and window: forcing another handle, redrawing "
                  "the source noise with the handle held, and FM's noise resampling (FM trained with the setting's "
                  "base preset, same window), with the two contrasts (difference of means, two-level bootstrap 95% "
                  "interval). *Chunk gap*: mean distance between the two branches' first action chunks (mm): "
                  "handle / own noise / FM noise.", "",
                  "| Depth | SL-FM setting | Window | Seeds (SL-FM / FM) | Handle | Own noise | FM noise "
                  "| Handle − FM noise | Handle − own noise | Chunk gap (mm) |", "|" + "---|" * 10]
        for rule in _rule_order(block):
            if block[block.decision_rule == rule].drop_duplicates(["preset", "window"]).shape[0] < 2:
                continue  # a depth only one setting was run at compares nothing
            for setting in settings.sort_values(["preset", "window"]).itertuples():
                mine = block[(block.decision_rule == rule) & (block.preset == setting.preset)
                             & (block.window == setting.window)]
                base = fm[(fm.decision_rule == rule) & (fm.preset == base_preset(setting.preset))
                          & (fm.window == setting.window)]
                if mine.empty:
                    continue
                lines.append(_setting_row(rule, setting.preset, setting.window, mine, base,
                                          f"settings/{backend}/{setting.preset}/w{setting.window}/{rule}"))
        lines.append("")
    return lines


def _setting_row(rule: str, preset: str, window: int, mine: pd.DataFrame, base: pd.DataFrame, where: str) -> str:
    arms = {"handle": mine[mine.intervention == "change_handle"],
            "own": mine[mine.intervention == "same_handle_new_noise"],
            "fm": base[base.intervention == "noise_resample"]}
    reps = {k: two_level_bootstrap(g.route_changed.to_numpy(float), g.seed.to_numpy(), g.state_id.to_numpy(),
                                   f"{where}/{k}") for k, g in arms.items() if not g.empty}
    cells = []
    for k in arms:
        if k not in reps:
            cells.append("—")
            continue
        lo, hi = np.percentile(reps[k], [2.5, 97.5])
        cells.append(f"{arms[k].route_changed.mean():.3f} ({lo:.3f}–{hi:.3f})")
    for k in ("fm", "own"):
        why = None if "handle" not in reps or k not in reps else comparability(arms["handle"], arms[k])
        cells.append("—" if "handle" not in reps or k not in reps else f"not comparable: {why}" if why else
                     _contrast_cell(arms["handle"].route_changed.mean(), reps["handle"],
                                    arms[k].route_changed.mean(), reps[k]))
    gaps = " / ".join("—" if g.empty or "first_chunk_gap" not in g or g.first_chunk_gap.isna().all()
                      else f"{1e3 * g.first_chunk_gap.mean():.2f}" for g in arms.values())
    return (f"| {rule} | `{preset}` | {window} | {mine.seed.nunique()} / {base.seed.nunique()} | "
            + " | ".join(cells) + f" | {gaps} |")


def branch_figure(df: pd.DataFrame, target: Path) -> None:
    """Rows = methods, columns = decision rules: every branch of one matched state."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tasks.avoiding import SUCCESS_Y
    from tasks.avoiding_scene import obstacle_table

    paths = df[df.path.notna()]
    methods = [m for m in METHOD_ORDER if m in paths.method.unique()]
    methods += sorted(set(paths.method) - set(METHOD_ORDER))  # methods the paper does not have, after its own
    rules = [r for r in _rule_order(paths)]
    fig, axes = plt.subplots(len(methods), len(rules), figsize=(2.6 * len(rules), 3.0 * len(methods)),
                             squeeze=False)
    colours = plt.get_cmap("tab10")
    radius = float(paths.l3_radius.iloc[0]) if "l3_radius" in paths.columns else 0.025
    for r, method in enumerate(methods):
        for c, rule in enumerate(rules):
            ax = axes[r, c]
            g = paths[(paths.method == method) & (paths.decision_rule == rule)]
            for _, x, y, rad, _ in obstacle_table(radius):
                ax.add_patch(plt.Circle((x, y), rad, color="0.8"))
            ax.axhline(SUCCESS_Y, color="0.7", lw=0.8, ls="--")
            if not g.empty:
                g = g[g.seed == g.seed.min()]
                g = g[g.state_id == g.state_id.min()]
                for row in g.itertuples():
                    p = np.asarray(row.path, dtype=float).reshape(-1, 2)
                    if len(p):
                        ax.plot(p[:, 0], p[:, 1], color=colours(int(row.handle_a) % 10), lw=1.0,
                                label=f"{row.handle_a}: {row.route_a}")
                ax.scatter([g.path.iloc[0][0]], [g.path.iloc[0][1]], color="k", s=10, zorder=3)
                ax.legend(fontsize=5, loc="lower right")
            ax.set_xlim(0.25, 0.75)
            ax.set_ylim(-0.32, 0.42)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{method_label(method)}, {rule}", fontsize=7)
    save_figure(fig, target)


def _row(method: str, kind: str, g: pd.DataFrame, where: str) -> str:
    paper = PAPER_INTERVENTION.get((method, kind)) if where.endswith("/band") else None
    seeds, states = g.seed.to_numpy(), g.state_id.to_numpy()
    cells = []
    for j, metric in enumerate(METRICS):
        v = g[metric].to_numpy(float)
        lo, hi = interval(v, seeds, states, f"{where}/{method}/{kind}/{metric}")
        ref = f" [{paper[j]:.3f}]" if paper else ""
        cells.append(f"{v.mean():.3f} ({lo:.3f}–{hi:.3f}){ref}")
    split = " / ".join(f"{g[c].mean():.3f}" for c in ("both_success_route_change", "one_fails_route_change",
                                                       "both_fail_route_change"))
    per_seed = ", ".join(f"{v:.3f}" for v in g.groupby("seed").route_changed.mean())
    n_states = g.decision_state.nunique() if "decision_state" in g.columns and g.decision_state.notna().all() \
        else g.cluster.nunique()
    decision = median_decision_step(g)
    gap = "—"
    if "first_chunk_gap" in g.columns and g.first_chunk_gap.notna().any():
        have = g[g.first_chunk_gap.notna()]
        gap = f"{1e3 * have.first_chunk_gap.mean():.2f}" + (
            "" if len(have) == len(g) else f" (seed {', '.join(map(str, sorted(have.seed.unique())))})")
    return (f"| {method_label(method)} | {kind} | {_definition(g)} | {g.seed.nunique()} | "
            f"{g.cluster.nunique()} | {n_states} | {decision:g} | {_open_digits(g)} | {len(g)} | "
            + " | ".join(cells) + f" | {split} | {per_seed} | {gap} |")


def _contrast_cell(mean_a: float, reps_a: np.ndarray, mean_b: float, reps_b: np.ndarray) -> str:
    """'diff (lo–hi, verdict)': the difference of two means with the 95% interval of their bootstrap
    replicates' difference (the two replicate sets come from independent streams of resampling draws)."""
    lo, hi = np.percentile(reps_a - reps_b, [2.5, 97.5])
    verdict = "handle more" if lo > 0 else ("noise more" if hi < 0 else "no difference")
    return f"{mean_a - mean_b:+.3f} ({lo:+.3f}–{hi:+.3f}, {verdict})"


def _contrasts(g: pd.DataFrame, where: str) -> list[str]:
    """How much more the handle changes routes than resampling noise does (difference of means, 95% interval),
    beside both sides' decision states; a contrast between incomparable decision states gets no verdict."""
    def reps(sel, method, kind, metric):
        values = sel[metric].to_numpy(float)
        return values.mean(), two_level_bootstrap(values, sel.seed.to_numpy(), sel.state_id.to_numpy(),
                                                  f"{where}/{method}/{kind}/{metric}")

    rows = []
    contrasts = (("fm", "noise_resample", "SL-FM handle − FM noise resampling"),
                 ("slfm", "same_handle_new_noise", "SL-FM handle − SL-FM within-handle noise"))
    mine_all = g[(g.method == "slfm") & (g.intervention == "change_handle")]
    depth = g.decision_depth.iloc[0] if len(g) else np.nan
    level = digit_in_question(float(depth))
    for other_method, other_kind, label in contrasts:
        other_all = g[(g.method == other_method) & (g.intervention == other_kind)]
        if mine_all.empty or other_all.empty:
            continue
        subsets = [("all states", mine_all, other_all)]
        if level is not None and "route_at_decision" in g and not g.route_at_decision.isna().any():
            subsets.append((f"L{level + 1} digit open", open_at(mine_all, level), open_at(other_all, level)))
        for subset, mine, other in subsets:
            n = " / ".join(str(x.cluster.nunique()) for x in (mine, other))
            name = f"{label} ({subset}: {n} states)" if level is not None else label
            if mine.empty or other.empty:
                rows.append(f"| {name} | — | no open state on a side | — |")
                continue
            states = f"{decision_states(mine)} / {decision_states(other)}"
            why = comparability(mine, other)
            if why is not None:
                rows.append(f"| {name} | {states} | not comparable: {why} | not comparable |")
                continue
            cells = []
            for metric in ("route_changed", "both_success_route_change"):
                key = f"{subset}/slfm" if subset != "all states" else "slfm"
                a = reps(mine, key, "change_handle", metric)
                b = reps(other, f"{subset}/{other_method}" if subset != "all states" else other_method, other_kind,
                         metric)
                cells.append(_contrast_cell(a[0], a[1], b[0], b[1]))
            rows.append(f"| {name} | {states} | {cells[0]} | {cells[1]} |")
    if not rows:
        return []
    open_text = ("" if level is None else f" A depth rule's contrasts are also read on the decision states whose "
                 f"L{level + 1} digit (the level the rule decides before) was still open.")
    return [f"Contrasts are drawn only between decision states of the same rule definition whose median decision "
            f"steps lie within {DECISION_STEP_TOLERANCE} steps and whose open shares lie within "
            f"{OPEN_SHARE_TOLERANCE:g} at every level; otherwise the row says why they are not comparable.{open_text}",
            "", "| Contrast | Decision states (handle / other side) | Route changed | Both-succ. route chg. |",
            "|---|---|---|---|", *rows, ""]


INTERVENTION_TEXT = {"change_handle": "change handle", "same_handle_new_noise": "same handle, new noise",
                     "noise_resample": "resample noise", "change_z": "change z"}


def depth_curves(df: pd.DataFrame) -> list[tuple[str, str, str]]:
    """(method, intervention, legend label) of every intervention the depth tables hold apart from the
    exact controls (which are 0 by construction), in the report's method order: every method, `dp` and plugins
    included, is drawn beside FM's noise resampling."""
    present = df.loc[~df.intervention.isin(["same_handle", "same_noise"]), ["method", "intervention"]]
    pairs = sorted(set(present.itertuples(index=False, name=None)), key=_rank)
    return [(method, kind, f"{method_label(method)}: {INTERVENTION_TEXT.get(kind, kind.replace('_', ' '))}")
            for method, kind in pairs]


def depth_figure(df: pd.DataFrame, target: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = depth_curves(df)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, metric, title in zip(axes, ("route_changed", "both_success_route_change"),
                                 ("route changed", "both-success route change"), strict=True):
        for method, kind, label in curves:
            by_definition = list(df[(df.method == method) & (df.intervention == kind)].groupby(DEFINITION))
            for _, g in by_definition:  # one curve per rule definition: other definitions decide elsewhere
                xs, ys, los, his = [], [], [], []
                for depth, d in g.groupby("decision_depth"):
                    v = d[metric].to_numpy(float)
                    lo, hi = interval(v, d.seed.to_numpy(), d.state_id.to_numpy(),
                                      f"fig/{method}/{kind}/{metric}/{depth}")
                    xs.append(depth), ys.append(v.mean()), los.append(v.mean() - lo), his.append(hi - v.mean())
                ax.errorbar(xs, ys, yerr=[los, his], marker="o", capsize=3,
                            label=label if len(by_definition) == 1 else f"{label} ({_definition(g)})")
        ax.set_xlabel("decision depth: observed y (m)")
        ax.set_title(title)
        ax.set_ylim(0, 1)
    axes[0].legend(fontsize=8)
    save_figure(fig, target)
