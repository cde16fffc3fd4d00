"""Sensitivity of SL-FM to one setting at a time (the paper's dense Avoiding sweeps): per varied key, free
success, route entropy and the causal contrast (SL-FM handle minus FM noise resampling, route changed, before
level 1 and before level 2) against the value, the base preset's value included.

A setting is a preset label that changes exactly one key of its base preset ("cpu + model.sigma_min=0.1", as
`slfm sweep --vary` makes them); FM is trained with the base preset only, so every value of a key is
contrasted with the same FM rows, and a contrast whose decision states are not comparable is left out.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from ..core.methods import label as method_label
from .common import save_figure, two_level_bootstrap

DEPTHS = ("depth>=-0.15", "depth>=0.03")  # before level 1, before level 2
ROLLOUTS = 480  # the cost column's deployment size (the paper's 480-rollout evaluation)


def single_change(preset: str) -> tuple[str, str, str] | None:
    """'cpu + model.sigma_min=0.1' -> ('cpu', 'model.sigma_min', '0.1'); None for a base or multi-change label."""
    base, sep, change = preset.partition(" + ")
    if not sep or "," in change or "=" not in change:
        return None
    key, _, value = change.partition("=")
    return base, key, value


def base_value(base: str, key: str) -> str:
    """The value the base preset gives `key`, as preset labels print values."""
    from tasks.avoiding_task import AvoidingTask

    from ..core.config import build

    section, name = key.split(".", 1)
    return str(getattr(getattr(build("avoiding", "slfm", 0, AvoidingTask().defaults(), base), section), name))


def _order(value: str) -> tuple:
    try:
        return (0, float(value), value)
    except ValueError:
        return (1, 0.0, value)


def one_change_points(presets) -> dict[tuple[str, str], list[tuple[str, str]]]:
    """{(base, key): [(value, preset label), ...]} of the one-change presets among `presets` ("cpu +
    loss.alpha=0"), with the base preset's own (value, label) added where the base is among them; keys sorted,
    values in numeric order."""
    presets = set(presets)
    out: dict[tuple[str, str], list[tuple[str, str]]] = {}
    for preset in presets:
        change = single_change(preset)
        if change is not None:
            out.setdefault(change[:2], []).append((change[2], preset))
    for (base, key), values in out.items():
        if base in presets:
            values.append((base_value(base, key), base))
        values.sort(key=lambda v: _order(v[0]))
    return dict(sorted(out.items()))


def _seed_mean(values: np.ndarray) -> tuple[float, float, float]:
    """Mean over seeds with a 95% t-interval (the mean itself twice with one seed)."""
    from scipy.stats import t

    m = float(values.mean())
    if len(values) < 2:
        return m, m, m
    half = t.ppf(0.975, len(values) - 1) * values.std(ddof=1) / math.sqrt(len(values))
    return m, m - half, m + half


def _contrast(pairs: pd.DataFrame, preset: str, base: str, rule: str, where: str):
    """(diff, lo, hi) of SL-FM handle − FM noise resampling, route changed, at `rule` and window 5; None when a
    side is missing or their decision states are not comparable."""
    from .protocol import comparability

    at = pairs[(pairs.decision_rule == rule) & (pairs.window == 5)]
    mine = at[(at.method == "slfm") & (at.preset == preset) & (at.intervention == "change_handle")]
    fm = at[(at.method == "fm") & (at.preset == base) & (at.intervention == "noise_resample")]
    if mine.empty or fm.empty or comparability(mine, fm) is not None:
        return None
    reps = [two_level_bootstrap(g.route_changed.to_numpy(float), g.seed.to_numpy(), g.state_id.to_numpy(),
                                f"{where}/{side}") for side, g in (("handle", mine), ("fm", fm))]
    lo, hi = np.percentile(reps[0] - reps[1], [2.5, 97.5])
    return float(mine.route_changed.mean() - fm.route_changed.mean()), float(lo), float(hi)


def sensitivity_points(episodes: pd.DataFrame, pairs: pd.DataFrame | None) -> pd.DataFrame:
    """One row per (backend, base, key, value) of SL-FM: seeds, success and entropy (mean, 95% interval over
    seeds) and the contrast before each level (difference, 95% bootstrap interval)."""
    from .avoiding import per_seed
    from .protocol import prepare

    mine = episodes[episodes.method == "slfm"]
    stats = per_seed(mine)
    if stats.empty:
        return pd.DataFrame()
    if "deploy_s_per_episode" in mine.columns:  # each seed's deployment wall time, scaled to 480 rollouts
        cost = (mine.groupby(["backend", "preset", "seed"]).deploy_s_per_episode.mean() * ROLLOUTS).rename("cost")
        stats = stats.join(cost, on=["backend", "preset", "seed"])
    else:
        stats["cost"] = np.nan
    prepared = prepare(pairs) if pairs is not None else None
    rows = []
    for (base, key), values in one_change_points(stats.preset.unique()).items():
        if not (stats.preset == base).any():  # a key's points are shown beside their base only
            continue
        for value, preset in values:
            for backend, g in stats[stats.preset == preset].groupby("backend"):
                row = {"backend": backend, "base": base, "key": key, "value": value, "preset": preset,
                       "seeds": g.seed.nunique()}
                for metric in ("success", "entropy"):
                    row[metric], row[f"{metric}_lo"], row[f"{metric}_hi"] = _seed_mean(g[metric].to_numpy(float))
                known = g.cost.dropna().to_numpy(float)
                row["cost"] = float(known.mean()) if len(known) else np.nan
                for rule in DEPTHS:
                    c = None if prepared is None else _contrast(prepared[prepared.backend == backend], preset, base,
                                                                rule, f"sensitivity/{backend}/{preset}/{rule}")
                    row[rule], row[f"{rule}_lo"], row[f"{rule}_hi"] = c if c else (np.nan,) * 3
                rows.append(row)
    return pd.DataFrame(rows)


def _cell(row, metric: str) -> str:
    if math.isnan(row[metric]):
        return "—"
    sign = "+" if metric.startswith("depth") else ""
    if not sign and row["seeds"] < 2:
        return f"{row[metric]:.3f} (one seed)"
    return f"{row[metric]:{sign}.3f} [{row[f'{metric}_lo']:{sign}.3f}, {row[f'{metric}_hi']:{sign}.3f}]"


def sensitivity_section(episodes: pd.DataFrame, pairs: pd.DataFrame | None, out: Path) -> str:
    points = sensitivity_points(episodes, pairs)
    if points.empty:
        return ""
    figure = out / "sensitivity.png"
    sensitivity_figure(points, figure)
    lines = [f"## Sensitivity of {method_label('slfm')} to one setting at a time", "",
             "Per varied key (every other value at its base preset), free-deployment success and route entropy "
             "(mean over seeds, 95% t-interval) and the causal contrast: SL-FM handle − FM noise resampling "
             "(FM of the base preset), route changed before level 1 and before level 2 (two-level bootstrap 95% "
             "interval; — where a side is missing or its decision states are not comparable). The paper: moderate "
             "floors help, K = 4-10 viable, very large K less reliable, unstable lift scales and excessive Euler "
             "steps hurt. Deploy s / 480: the free deployment's wall time as each table recorded it (its machine "
             "and load; mean over seeds), scaled to 480 rollouts — the cost side of `model.n_steps`.", "",
             "| Backend | Key | Value | Seeds | Success | Route entropy | Handle − FM noise, before L1 "
             "| Handle − FM noise, before L2 | Deploy s / 480 |", "|---|---|---|---|---|---|---|---|---|"]
    for _, row in points.iterrows():
        mark = " (base)" if row.preset == row.base else ""
        cost = "—" if math.isnan(row.cost) else f"{row.cost:.0f}"
        lines.append(f"| {row.backend} | `{row.key}` | {row.value}{mark} | {row.seeds} | {_cell(row, 'success')} | "
                     f"{_cell(row, 'entropy')} | {_cell(row, DEPTHS[0])} | {_cell(row, DEPTHS[1])} | {cost} |")
    lines += ["", f"![sensitivity]({figure.name})"]
    return "\n".join(lines)


def sensitivity_figure(points: pd.DataFrame, target: Path) -> None:
    """Columns = varied keys; rows = success, route entropy, the contrast at both depths (value on a category
    axis in numeric order, the base value marked)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(dict.fromkeys(points.key))
    fig, axes = plt.subplots(4, len(keys), figsize=(3.2 * len(keys), 9.5), squeeze=False)
    for c, key in enumerate(keys):
        g = points[points.key == key]
        for backend, b in g.groupby("backend"):
            x = np.arange(len(b))
            for r, (metric, ylabel) in enumerate((("success", "success"), ("entropy", "route entropy"))):
                axes[r, c].errorbar(x, b[metric], yerr=[b[metric] - b[f"{metric}_lo"], b[f"{metric}_hi"] - b[metric]],
                                    marker="o", capsize=3, label=backend)
                axes[r, c].set_ylabel(ylabel if c == 0 else "")
            for rule, colour in zip(DEPTHS, ("tab:blue", "tab:orange"), strict=True):
                axes[2, c].errorbar(x, b[rule], yerr=[b[rule] - b[f"{rule}_lo"], b[f"{rule}_hi"] - b[rule]],
                                    marker="o", capsize=3, color=colour, label=rule.replace("depth", "y"))
            axes[3, c].plot(x, b.cost, marker="o")
            for ax in axes[:, c]:
                ax.set_xticks(x, [f"{v}*" if p == base else v for v, p, base in zip(b.value, b.preset, b.base,
                                                                                   strict=True)])
        axes[0, c].set_title(key, fontsize=9)
        axes[2, c].axhline(0, color="0.6", lw=0.8)
        axes[3, c].set_xlabel("value (* base)")
    axes[2, 0].set_ylabel("handle − FM noise\n(route changed)")
    axes[3, 0].set_ylabel(f"deploy s / {ROLLOUTS} rollouts")
    axes[2, 0].legend(fontsize=7)
    save_figure(fig, target)
