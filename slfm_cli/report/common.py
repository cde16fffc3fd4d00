"""What the report's sections share: method order, row grouping, summaries, the two-level
bootstrap and the atomic figure writer (method labels are the registry's, `core.methods.label`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..core import rng
from ..core.methods import method_names
from ..core.tables import save_figure

GROUP = ["backend", "l3_radius", "preset"]  # a report row never mixes these
BACKEND_LABELS = {"d3il": "D3IL Panda", "pointmass": "point-mass surrogate"}

N_BOOTSTRAP = 2000


def ordered(methods) -> list[str]:
    """Methods in the registry's order (slfm's own first); names not registered here last, by name."""
    order = {m: i for i, m in enumerate(method_names())}
    return sorted(methods, key=lambda m: (order.get(m, len(order)), m))



def mean_spread(values: pd.Series, digits: int = 3) -> str:
    v = values.dropna().to_numpy()
    if len(v) == 0:
        return "n/a"
    if len(v) == 1:
        return f"{v[0]:.{digits}f}"
    return f"{v.mean():.{digits}f} ± {v.std(ddof=1):.{digits}f}"



def two_level_bootstrap(values: np.ndarray, seeds: np.ndarray, states: np.ndarray, purpose: str,
                        n_boot: int = N_BOOTSTRAP) -> np.ndarray:
    """Bootstrap replicates of the mean: seeds drawn with replacement, then states within each drawn seed."""
    seed_ids = np.unique(seeds)
    per_seed = []
    for s in seed_ids:
        sel = seeds == s
        ids, inverse = np.unique(states[sel], return_inverse=True)
        per_seed.append((np.bincount(inverse, weights=values[sel], minlength=len(ids)),
                         np.bincount(inverse, minlength=len(ids)).astype(float)))
    pick_seed = np.minimum((rng.uniform(0, np.arange(n_boot), 0, f"report/bootstrap2/{purpose}/seeds", len(seed_ids))
                            * len(seed_ids)).astype(np.int64), len(seed_ids) - 1)
    sums, counts = np.zeros(n_boot), np.zeros(n_boot)
    for slot in range(len(seed_ids)):
        u = rng.uniform(0, np.arange(n_boot), slot + 1, f"report/bootstrap2/{purpose}/states",
                        max(len(c) for _, c in per_seed))
        for j, (s_sums, s_counts) in enumerate(per_seed):
            chosen = pick_seed[:, slot] == j
            if not chosen.any():
                continue
            pick = np.minimum((u[chosen, : len(s_counts)] * len(s_counts)).astype(np.int64), len(s_counts) - 1)
            sums[chosen] += s_sums[pick].sum(1)
            counts[chosen] += s_counts[pick].sum(1)
    return sums / counts


def interval(values: np.ndarray, seeds: np.ndarray, states: np.ndarray, purpose: str) -> tuple[float, float]:
    lo, hi = np.percentile(two_level_bootstrap(values, seeds, states, purpose), [2.5, 97.5])
    return float(lo), float(hi)



def base_preset(preset: str) -> str:
    """'cpu + model.sigma_iso=1.0' -> 'cpu': the preset an FM baseline of that setting is trained with."""
    return preset.split(" + ")[0]


def training_length_figure(curves: list[tuple[str, pd.DataFrame, tuple]], panels: list[tuple[str, str]],
                           target: Path) -> None:
    """Metrics against training epochs: one panel per (column, axis label), one colour per curve (label,
    per-seed rows with `epochs`, `seed`, `machine` and the columns, the paper's value per panel or None), one
    line per seed *and* CPU kind: a seed retrained on another kind is another run, so its lengths are not
    joined to the first run's (and a mean line would join means over different seed sets)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    fig, axes = plt.subplots(1, len(panels), figsize=(5 * len(panels), 4), squeeze=False)
    axes = axes[0]
    colours = plt.get_cmap("tab10")
    markers = "osd^v<>"
    kinds = sorted({m for _, g, _ in curves for m in g.machine})
    for i, (label, g, paper) in enumerate(curves):
        colour = colours(i % 10)
        for j, ((machine, _), run) in enumerate(g.sort_values("epochs").groupby(["machine", "seed"])):
            marker = markers[kinds.index(machine) % len(markers)]
            for ax, (column, _) in zip(axes, panels, strict=True):
                ax.plot(run.epochs, run[column], color=colour, marker=marker, ms=4, lw=1.0,
                        label=label if j == 0 else None)
        for ax, value in zip(axes, paper, strict=True):
            if value is not None:
                ax.axhline(value, color=colour, ls="--", lw=0.8)
    epochs = sorted({int(e) for _, g, _ in curves for e in g.epochs})
    for ax, (_, name) in zip(axes, panels, strict=True):
        ax.set_xscale("log")
        ax.set_xticks(epochs, [str(e) for e in epochs])  # the trained lengths, not log-scale minor labels
        ax.minorticks_off()
        ax.set_xlabel("training epochs")
        ax.set_ylabel(name)
        ax.set_ylim(0, 1)
    handles, _ = axes[0].get_legend_handles_labels()
    if len(kinds) > 1:  # the marker of each CPU kind, as legend entries (a title line of them ran off the figure)
        handles += [Line2D([], [], color="0.4", marker=markers[k % len(markers)], ls="none", ms=4, label=kind)
                    for k, kind in enumerate(kinds)]
    axes[0].legend(handles=handles, fontsize=6, loc="lower right")
    save_figure(fig, target)
