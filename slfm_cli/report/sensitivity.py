"""Sensitivity of SL-FM to one setting at a time (the paper's dense Avoiding sweeps): per varied key, free
success, route entropy and the causal contrast (SL-FM handle minus FM noise resampling, route changed, at
the decision depths y >= -0.15 and y >= 0.03) against the value, the base preset's value included.

Success and route entropy carry intervals that stay in [0, 1]: a two-level bootstrap over seeds and then
episodes within a seed (the entropy recomputed on every resample). The figure marks each point's seed count
where it has fewer seeds than its base. Deployment wall time is not a property of a setting (it is of the
machine and its load), so the section does not show it; BENCHMARKS.md measures the sampler-step cost on one
machine.

A setting is a preset label that changes exactly one key of its base preset ("cpu + model.sigma_min=0.1", as
`slfm sweep --vary` makes them); FM is trained with the base preset only, so every value of a key is
contrasted with the same FM rows, and a contrast whose decision states are not comparable is left out.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

from ..core import rng
from ..core.methods import label as method_label
from ..core.tables import save_figure
from .common import N_BOOTSTRAP, two_level_bootstrap

DEPTHS = ("depth>=-0.15", "depth>=0.03")  # decision depths before the level-1 and level-2 bands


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


def _bootstrap_rates(g: pd.DataFrame, where: str, n_boot: int = N_BOOTSTRAP) -> dict[str, tuple[float, float, float]]:
    """{'success', 'entropy': (mean over seeds, lo, hi)}: 95% intervals of a two-level bootstrap (seeds drawn with
    replacement, then episodes within each drawn seed), the route entropy recomputed on each resample, so both
    intervals stay in [0, 1]."""
    from tasks.avoiding import N_ROUTES, route_entropy

    seeds = sorted(g.seed.unique())
    per_seed = {s: g[g.seed == s] for s in seeds}
    means = {"success": float(np.mean([per_seed[s].success.mean() for s in seeds])),
             "entropy": float(np.mean([route_entropy(per_seed[s].route.tolist(), per_seed[s].success.tolist())
                                       for s in seeds]))}
    pick = np.minimum((rng.uniform(0, np.arange(n_boot), 0, f"report/sensitivity/{where}/seeds", len(seeds))
                       * len(seeds)).astype(np.int64), len(seeds) - 1)
    success, entropy = np.zeros(n_boot), np.zeros(n_boot)
    for slot in range(len(seeds)):
        for j, s in enumerate(seeds):
            chosen = np.flatnonzero(pick[:, slot] == j)
            if not len(chosen):
                continue
            rows = per_seed[s]
            codes = pd.factorize(rows.route)[0]
            ok = rows.success.to_numpy(bool)
            n = len(rows)
            u = rng.uniform(0, chosen, slot + 1, f"report/sensitivity/{where}/episodes", n)
            idx = np.minimum((u * n).astype(np.int64), n - 1)
            hit = ok[idx]
            success[chosen] += hit.mean(1)
            counts = np.zeros((len(chosen), codes.max() + 1))
            np.add.at(counts, (np.repeat(np.arange(len(chosen)), n)[hit.reshape(-1)], codes[idx][hit]), 1.0)
            total = counts.sum(1, keepdims=True)
            share = np.divide(counts, total, out=np.zeros_like(counts), where=total > 0)
            with np.errstate(divide="ignore", invalid="ignore"):
                h = -np.nansum(np.where(share > 0, share * np.log(share), 0.0), axis=1) / math.log(N_ROUTES)
            entropy[chosen] += h
    out = {}
    for name, reps in (("success", success), ("entropy", entropy)):
        lo, hi = np.percentile(reps / len(seeds), [2.5, 97.5])
        out[name] = (means[name], float(lo), float(hi))
    return out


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
    from .protocol import prepare

    mine = episodes[episodes.method == "slfm"]
    if mine.empty:
        return pd.DataFrame()
    prepared = prepare(pairs) if pairs is not None else None
    rows = []
    for (base, key), values in one_change_points(mine.preset.unique()).items():
        if not (mine.preset == base).any():  # a key's points are shown beside their base only
            continue
        for value, preset in values:
            for backend, g in mine[mine.preset == preset].groupby("backend"):
                row = {"backend": backend, "base": base, "key": key, "value": value, "preset": preset,
                       "seeds": g.seed.nunique()}
                for metric, (mean, lo, hi) in _bootstrap_rates(g, f"{backend}/{preset}").items():
                    row[metric], row[f"{metric}_lo"], row[f"{metric}_hi"] = mean, lo, hi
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
    one = "" if sign or row["seeds"] >= 2 else " (one seed)"
    return f"{row[metric]:{sign}.3f} [{row[f'{metric}_lo']:{sign}.3f}, {row[f'{metric}_hi']:{sign}.3f}]{one}"


def sensitivity_section(episodes: pd.DataFrame, pairs: pd.DataFrame | None, out: Path) -> str:
    points = sensitivity_points(episodes, pairs)
    if points.empty:
        return ""
    figure = out / "sensitivity.png"
    sensitivity_figure(points, figure)
    lines = [f"## Sensitivity of {method_label('slfm')} to one setting at a time", "",
             "Per varied key (every other value at its base preset), free-deployment success and route entropy "
             "(mean over seeds, 95% two-level bootstrap interval over seeds and episodes, which stays in [0, 1]) "
             "and the causal contrast: SL-FM handle − FM noise resampling (FM of the base preset), route changed at "
             "the decision depths y >= -0.15 and y >= 0.03 (two-level bootstrap 95% interval; — where a side is "
             "missing or its decision states are not comparable). The paper: moderate floors help, K = 4-10 "
             "viable, very large K less reliable, unstable lift scales and excessive Euler steps hurt. The cost of "
             "`model.n_steps` is measured on one machine in BENCHMARKS.md, not here: a deployment's wall time is "
             "its machine's and load's.", "",
             "| Backend | Key | Value | Seeds | Success | Route entropy | Handle − FM noise, decision at y >= -0.15 "
             "| Handle − FM noise, decision at y >= 0.03 |", "|---|---|---|---|---|---|---|---|"]
    for _, row in points.iterrows():
        mark = " (base)" if row.preset == row.base else ""
        lines.append(f"| {row.backend} | `{row.key}` | {row.value}{mark} | {row.seeds} | {_cell(row, 'success')} | "
                     f"{_cell(row, 'entropy')} | {_cell(row, DEPTHS[0])} | {_cell(row, DEPTHS[1])} |")
    lines += ["", f"![sensitivity]({figure.name})"]
    return "\n".join(lines)


def sensitivity_figure(points: pd.DataFrame, target: Path) -> None:
    """Columns = varied keys; rows = success, route entropy, the contrast at both depths (value on a category
    axis in numeric order, the base value marked); a point with fewer seeds than its base is hollow and labelled
    with its seed count."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(dict.fromkeys(points.key))
    fig, axes = plt.subplots(3, len(keys), figsize=(3.2 * len(keys), 7.4), squeeze=False)
    for c, key in enumerate(keys):
        g = points[points.key == key]
        for _backend, b in g.groupby("backend"):
            x = np.arange(len(b))
            base_seeds = int(b[b.preset == b.base].seeds.max()) if (b.preset == b.base).any() else int(b.seeds.max())
            fewer = b.seeds.to_numpy() < base_seeds
            series = [(0, "success", None), (1, "entropy", None)] + [(2, rule, colour) for rule, colour in
                                                                     zip(DEPTHS, ("tab:blue", "tab:orange"),
                                                                         strict=True)]
            for r, metric, colour in series:
                ax = axes[r, c]
                y, lo, hi = (b[m].to_numpy(float) for m in (metric, f"{metric}_lo", f"{metric}_hi"))
                # a plug-in entropy only loses entropy under resampling, so a point can sit at its interval's top
                yerr = [np.clip(y - lo, 0, None), np.clip(hi - y, 0, None)]
                line = ax.errorbar(x, y, yerr=yerr, capsize=3, color=colour, fmt="-",
                                   label=metric.replace("depth>=", "y >= ") if r == 2 else None)
                tint = line[0].get_color()
                ax.scatter(x[~fewer], y[~fewer], color=tint, zorder=3, s=18)
                ax.scatter(x[fewer], y[fewer], facecolors="white", edgecolors=tint, zorder=3, s=18)
                for i in np.flatnonzero(fewer & ~np.isnan(y)):
                    ax.annotate(f"n={int(b.seeds.iloc[i])}", (x[i], y[i]), textcoords="offset points",
                                xytext=(4, 4), fontsize=6)
            for ax in axes[:, c]:
                ax.set_xticks(x, [f"{v}*" if p == base else v for v, p, base in zip(b.value, b.preset, b.base,
                                                                                   strict=True)])
        axes[0, c].set_title(key, fontsize=9)
        axes[0, c].set_ylim(-0.02, 1.02)
        axes[1, c].set_ylim(-0.02, 1.02)
        axes[2, c].axhline(0, color="0.6", lw=0.8)
        axes[2, c].set_xlabel("value (* base; hollow: fewer seeds than the base)")
    axes[0, 0].set_ylabel("success")
    axes[1, 0].set_ylabel("route entropy")
    axes[2, 0].set_ylabel("handle − FM noise\n(route changed)")
    axes[2, 0].legend(fontsize=7)
    save_figure(fig, target)
