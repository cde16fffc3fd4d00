"""The crossing diagnostic's section of the report and its path figure."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from ..core.tables import save_figure
from .common import mean_spread, ordered


def crossing_section(samples: pd.DataFrame, paths: pd.DataFrame | None, out: Path) -> str:
    from tasks.crossing import crossing_metrics

    rows = []
    for (method, seed), g in samples.groupby(["method", "seed"]):
        rows.append({"method": method, "seed": seed, **crossing_metrics(g)})
    per_seed = pd.DataFrame(rows)
    lines = ["## Crossing-flow diagnostic", "",
             "Handle identity: share of forced-handle samples ending in the mode that handle is trained toward "
             "(the diagnostic's coupling; for global-source methods, the mode at its action cluster). "
             "Composite rate: share of free samples whose start branch (nearest source centre) is coupled "
             "to a mode other than the one they end in (geometric, relative to the diagnostic's sources; for "
             "global-source methods, whose sources sit elsewhere, it only says their paths do not follow the "
             "diagnostic's branches). Energy: energy distance between free samples and "
             "target samples; the reference is the same distance between two independent target sets. "
             "Mean ± s.d. over seeds. The paper reports no numbers for this diagnostic.", "",
             "| Method | Seeds | Handle identity | Composite rate | Energy distance | Reference energy |",
             "|---|---|---|---|---|---|"]
    for method in ordered(per_seed.method.unique()):
        g = per_seed[per_seed.method == method]
        lines.append(f"| {method} | {len(g)} | {mean_spread(g.identity)} | {mean_spread(g.composite)} | "
                     f"{mean_spread(g.energy, 4)} | {mean_spread(g.energy_ref, 4)} |")
    if paths is not None and len(paths):
        figure = out / "crossing_paths.png"
        crossing_figure(paths, figure)
        lines += ["", f"![crossing paths]({figure.name})"]
    return "\n".join(lines)


def crossing_figure(paths: pd.DataFrame, target: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tasks import crossing

    methods = ordered(paths.method.unique())
    ncols = min(4, len(methods))
    nrows = -(-len(methods) // ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.2 * ncols, 4.2 * nrows), squeeze=False)
    for ax in axes.flat[len(methods):]:
        ax.set_visible(False)
    colours = plt.get_cmap("tab10")
    for ax, method in zip(axes.flat, methods, strict=False):
        g = paths[(paths.method == method) & (paths.seed == paths[paths.method == method].seed.min())]
        kind = "forced" if (g.kind == "forced").any() else "free"
        g = g[(g.kind == kind) & (g.state == g.state.max())]
        for (handle, _sample), p in g.groupby(["handle", "sample"]):
            p = p.sort_values("step")
            ax.plot(p.x, p.y, color=colours(max(int(handle), 0)) if kind == "forced" else "0.4",
                    lw=0.7, alpha=0.6)
        ax.scatter(crossing.SOURCES[:, 0], crossing.SOURCES[:, 1], marker="s", c="k", s=30, label="sources")
        ax.scatter(crossing.TARGETS[:, 0], crossing.TARGETS[:, 1], marker="*", c="k", s=60, label="targets")
        ax.set_title(f"{method} ({kind} paths, colour = handle)" if kind == "forced" else f"{method} (free)")
        ax.set_xlim(-1.8, 1.8)
        ax.set_ylim(-1.8, 1.8)
        ax.set_aspect("equal")
    save_figure(fig, target)
