"""Source-separation section of the report: how far a handle change moves the source, against a noise redraw."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from ..core.methods import label as method_label
from ..core.tables import save_figure
from .common import BACKEND_LABELS, base_preset, interval, mean_spread
from .protocol import METHOD_ORDER, prepare

COLUMNS = ("pi_entropy", "sigma", "mean_gap", "handle_shift_rms", "noise_shift_rms", "ratio", "lift_gap")


def _keys(group: list[str], values) -> dict:
    """A groupby key as {column: value} (pandas gives a scalar for one column, a tuple for more)."""
    return dict(zip(group, values if isinstance(values, tuple) else (values,), strict=True))


def _matching(df: pd.DataFrame, keys: dict) -> pd.Series:
    return df[list(keys)].eq(pd.Series(keys)).all(axis=1)


def _chunk_ratios(pairs: pd.DataFrame | None, method: str, keys: dict) -> str:
    """The protocol's first-chunk gap, handle change over own-noise redraw, per decision rule."""
    if pairs is None or "first_chunk_gap" not in pairs.columns:
        return "—"
    sel = pairs[(pairs.method == method) & _matching(pairs, keys)]
    cells = []
    for rule, g in sel.groupby("decision_rule", sort=True):
        handle = g[g.intervention == "change_handle"].first_chunk_gap.dropna()
        noise = g[g.intervention == "same_handle_new_noise"].first_chunk_gap.dropna()
        if len(handle) and len(noise) and noise.mean() > 0:
            cells.append(f"{rule}: {handle.mean() / noise.mean():.2f}")
    return "; ".join(cells) or "—"


def sources_section(sources: pd.DataFrame, pairs: pd.DataFrame | None, group: list[str], title: str,
                    out: Path | None = None) -> str:
    """One row per (method, setting): per-seed means over states and handle pairs, mean ± s.d. over seeds.

    `group` names the columns a row never mixes (e.g. backend, radius, preset); the protocol's
    chunk-gap ratio beside each row comes from the intervention rows of the same method and group.
    """
    df = sources.assign(sigma=(sources.sigma_a + sources.sigma_b) / 2,
                        ratio=sources.handle_shift_rms / sources.noise_shift_rms)
    pairs = prepare(pairs) if pairs is not None else None
    lines = [f"## Source separation of the handles ({title})", "",
             "On training states spread evenly over the dataset, for every pair of handles: forcing the other "
             "handle with the same noise moves the source's action part by sqrt(|mu_b - mu_a|^2 + d_a (sigma_b - "
             "sigma_a)^2) (root mean square over the noise), redrawing the noise with the handle held moves it by "
             "sigma sqrt(2 d_a); *Handle / noise* is their ratio (mean over states and pairs), in normalised action "
             "units before the field maps either. *H(pi) / ln K*: the normalised entropy of the handle weights (0: one "
             "handle takes all; 1: uniform). *Lift shift*: lambda |tau_b - tau_a|, the part of the handle's "
             "move that only the field's lifted input sees. *Chunk gap ratio*: the same comparison after the "
             "field, from the same-prefix protocol's first action chunks (handle change / own-noise redraw) of "
             "the same method and setting, where the report has them; the two tables come from the same recipe, "
             "from the same trained instances only where their checkpoints agree. Mean ± s.d. over seeds.", "",
             "| Method | Setting | Seeds | States | H(pi) / ln K | Source scale sigma | Mean gap | Handle shift "
             "| Noise shift | Handle / noise | Lift shift | Chunk gap ratio (protocol) |", "|" + "---|" * 12]
    order = {m: i for i, m in enumerate(reversed(METHOD_ORDER))}
    for values, block in df.groupby(group, sort=True):
        keys = _keys(group, values)
        for method, g in sorted(block.groupby("method"), key=lambda x: (order.get(x[0], 99), x[0])):
            per_seed = g.groupby("seed")[list(COLUMNS)].mean()
            setting = " / ".join(f"{BACKEND_LABELS.get(v, v)}" if k == "backend" else f"{v:g}" if
                                 isinstance(v, float) else f"`{v}`" for k, v in keys.items())
            lines.append(f"| {method_label(method)} | {setting} | {len(per_seed)} | "
                         f"{g.groupby('seed').state.nunique().min()} | "
                         + " | ".join(mean_spread(per_seed[c]) for c in COLUMNS)
                         + f" | {_chunk_ratios(pairs, method, keys)} |")
    lines.append("")
    if out is not None and pairs is not None:
        points = _figure_points(df, pairs, group)
        handle = points[points.arm == "handle"]
        if not handle.empty and handle.groupby("rule").setting.nunique().max() >= 2:
            figure = out / "source_separation.png"
            separation_figure(points, figure)
            lines += ["Route changed after the decision against the source separation, one point per SL-FM setting "
                      "(window 5, depth rules; 95% two-level bootstrap intervals): forcing another handle and "
                      "redrawing the noise with the handle held; FM's noise resampling of the base preset as a "
                      "line.", "", f"![route change against source separation]({figure.name})", ""]
    return "\n".join(lines)


def _figure_points(sources: pd.DataFrame, pairs: pd.DataFrame, group: list[str]) -> pd.DataFrame:
    """Per SL-FM setting with both tables and depth rule: the source ratio and the protocol's rates."""
    depth = pairs[pairs.decision_rule.str.startswith("depth") & (pairs.window == 5)]
    ratios = sources[sources.method == "slfm"].groupby([*group, "seed"]).ratio.mean().groupby(group).mean()
    rows = []
    for values, ratio in ratios.items():
        keys = _keys(group, values)
        mine = depth[(depth.method == "slfm") & _matching(depth, keys)]
        base = {**keys, "preset": base_preset(str(keys.get("preset", "")))}
        fm = depth[(depth.method == "fm") & _matching(depth, base)]
        for rule, g in mine.groupby("decision_rule"):
            for arm, rows_of in (("handle", g[g.intervention == "change_handle"]),
                                 ("own noise", g[g.intervention == "same_handle_new_noise"]),
                                 ("FM noise", fm[(fm.decision_rule == rule) & (fm.intervention == "noise_resample")])):
                if rows_of.empty:
                    continue
                v = rows_of.route_changed.to_numpy(float)
                lo, hi = interval(v, rows_of.seed.to_numpy(), rows_of.state_id.to_numpy(),
                                  f"sources/{keys}/{rule}/{arm}")
                rows.append({"setting": str(keys.get("preset", keys)), "rule": rule, "arm": arm, "ratio": ratio,
                             "mean": v.mean(), "lo": lo, "hi": hi})
    return pd.DataFrame(rows, columns=["setting", "rule", "arm", "ratio", "mean", "lo", "hi"])


def separation_figure(points: pd.DataFrame, target: Path) -> None:
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    counts = points[points.arm == "handle"].groupby("rule").setting.nunique()
    rules = sorted(counts[counts >= 2].index)  # a depth only one setting was run at shows no relation
    fig, axes = plt.subplots(1, len(rules), figsize=(5 * len(rules), 3.8), squeeze=False)
    style = {"handle": ("tab:blue", "o"), "own noise": ("tab:orange", "s"), "FM noise": ("tab:green", "^")}
    for ax, rule in zip(axes[0], rules, strict=True):
        g = points[points.rule == rule]
        for arm, (colour, marker) in style.items():
            d = g[g.arm == arm].sort_values("ratio")
            if d.empty:
                continue
            if arm == "FM noise":  # one FM per base preset: its rate as a level, not a curve
                for i, (base, b) in enumerate(d.groupby(d.setting.map(base_preset), sort=True)):
                    ax.axhline(b["mean"].iloc[0], color=colour, lw=1, ls="--", label=arm if i == 0 else None)
                    ax.annotate(f"FM ({base})", (1, b["mean"].iloc[0]), xycoords=("axes fraction", "data"),
                                fontsize=6, ha="right", va="bottom", color=colour)
                continue
            ax.errorbar(d.ratio, d["mean"], yerr=[d["mean"] - d.lo, d.hi - d["mean"]], color=colour, marker=marker,
                        ls="none", capsize=3, label=arm)
        for setting, d in g[g.arm == "handle"].groupby("setting"):
            ax.annotate(setting.replace("cpu + ", ""), (d.ratio.iloc[0], d["mean"].iloc[0]), fontsize=6,
                        xytext=(3, 4), textcoords="offset points")
        ax.set_xscale("log")
        ticks = [t for t in (0.1, 0.2, 0.5, 1, 2, 5, 10) if g.ratio.min() / 1.5 <= t <= g.ratio.max() * 1.5]
        ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xlabel("source shift: handle / noise redraw")
        ax.set_ylabel("route changed")
        ax.set_title(rule)
        ax.set_ylim(0, 1)
    axes[0][0].legend(fontsize=8)
    save_figure(fig, target)
