"""Avoiding sections of the report: the free-deployment table and the rollout map."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..core.methods import label as method_label
from ..core.tables import save_figure
from .common import BACKEND_LABELS, GROUP, training_length_figure

# The paper's "D3IL Avoiding results" table: (success, route entropy).
PAPER_AVOIDING = {
    "mm-fm": (0.225, 0.619), "modal-coupling": (0.335, 0.521), "cpd": (0.692, 0.944),
    "bet": (0.747, 0.844), "ibc": (0.760, 0.850), "fm": (0.798, 0.933),
    "slfm-nolift": (0.733, 0.907), "slfm": (0.825, 0.921),
    "z-field": (0.708, None),  # the paper's benchmark-comparison table gives its Avoiding success only
}
REFERENCE_LABELS = {"bet": "BeT", "ibc": "IBC"}  # published rows of methods not run here


def _fmt(values: np.ndarray) -> str:
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{values.mean():.3f} ± {values.std(ddof=1):.3f}"




def per_seed(episodes: pd.DataFrame) -> pd.DataFrame:
    from tasks.avoiding import D3IL_EVAL_MAX_STEPS, route_entropy

    rows = []
    for (*group, method, seed), g in episodes.groupby([*GROUP, "method", "seed"]):
        ok = g.success.to_numpy(bool)
        in_horizon = ok & (g.steps.to_numpy() <= D3IL_EVAL_MAX_STEPS)
        rows.append({**dict(zip(GROUP, group, strict=True)), "method": method, "seed": seed, "episodes": len(g),
                     "success": ok.mean(), "success_149": in_horizon.mean(), "collision": g.collision.mean(),
                     "entropy": route_entropy(g.route.tolist(), ok), "routes": g[ok].route.nunique()})
    return pd.DataFrame(rows)


def avoiding_section(episodes: pd.DataFrame, steps: pd.DataFrame | None, out: Path) -> str:
    from tasks.avoiding import D3IL_EVAL_MAX_STEPS

    stats = per_seed(episodes)
    lines = ["## D3IL Avoiding results", "",
             "Success and route entropy (successful rollouts only, normalised by ln 24), mean ± s.d. over "
             "training seeds; each seed's value is over all its episodes. Paper values beside ours. "
             f"'Success ≤ {D3IL_EVAL_MAX_STEPS}' counts only episodes that also end within D3IL's own evaluation "
             f"horizon (its loop fails episodes longer than {D3IL_EVAL_MAX_STEPS} steps). One table per backend, "
             "obstacle geometry and preset; `cpu` differs from `paper` (the appendix) by 3 instead of 6 residual "
             "layers in encoder and field, 1 instead of 6 in the source head, learned scales (floor "
             "sigma_min = 0.5) instead of sigma_iso = 1.0, the one-handle loss estimator, batch 512 and 1000 "
             "epochs.", ""]
    for (backend, radius, preset), block in stats.groupby(GROUP, sort=False):
        order = [m for m in PAPER_AVOIDING if m in set(block.method)] + sorted(
            set(block.method) - set(PAPER_AVOIDING))
        lines += [f"### {BACKEND_LABELS.get(backend, backend)} backend, level-3 radius {radius:g}, preset "
                  f"`{preset}`", "",
                  f"| Method | Seeds x episodes | Success | Success ≤ {D3IL_EVAL_MAX_STEPS} | Entropy | Routes seen "
                  "| Collision | Paper success | Paper entropy |", "|---|---|---|---|---|---|---|---|---|"]
        for method in order:
            g = block[block.method == method]
            paper = PAPER_AVOIDING.get(method)
            ps = f"{paper[0]:.3f}" if paper else "—"
            pe = f"{paper[1]:.3f}" if paper and paper[1] is not None else "—"
            lines.append(f"| {method_label(method)} | {len(g)} x {int(g.episodes.median())} | "
                         f"{_fmt(g.success.to_numpy())} | {_fmt(g.success_149.to_numpy())} | "
                         f"{_fmt(g.entropy.to_numpy())} | {int(g.routes.max())} | {_fmt(g.collision.to_numpy())} "
                         f"| {ps} | {pe} |")
        for ref in ("bet", "ibc"):
            s, e = PAPER_AVOIDING[ref]
            lines.append(f"| {REFERENCE_LABELS[ref]} (published, not run here) | — | — | — | — | — | — | {s:.3f} "
                         f"| {e:.3f} |")
        lines.append("")
    if steps is not None and len(steps):
        figure = out / "avoiding_rollouts.png"
        first = steps.groupby(GROUP, sort=False).ngroup() == 0  # the first backend/preset's rollouts
        rollout_figure(episodes, steps[first], figure)
        lines += [f"![avoiding rollouts]({figure.name})"]
    return "\n".join(lines)


def rollout_figure(episodes: pd.DataFrame, steps: pd.DataFrame, target: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    from tasks.avoiding import SUCCESS_Y
    from tasks.avoiding_scene import obstacle_table

    methods = [m for m in PAPER_AVOIDING if m in set(steps.method)] + sorted(
        set(steps.method) - set(PAPER_AVOIDING))
    fig, axes = plt.subplots(1, len(methods), figsize=(3.6 * len(methods), 3.6), squeeze=False)
    routes = sorted(set(episodes.route))
    cmap = plt.get_cmap("tab20", max(len(routes), 1))
    colour = {r: cmap(i) for i, r in enumerate(routes)}
    backend, radius, preset = steps.iloc[0][GROUP]
    episodes = episodes[(episodes.backend == backend) & (episodes.l3_radius == radius) & (episodes.preset == preset)]
    for ax, method in zip(axes[0], methods, strict=False):
        seed = steps[steps.method == method].seed.min()
        ep = episodes[(episodes.method == method) & (episodes.seed == seed)].set_index("episode")
        st = steps[(steps.method == method) & (steps.seed == seed)]
        for e, p in st.groupby("episode"):
            row = ep.loc[e]
            ax.plot(p.y, p.x, lw=0.6, alpha=0.7, color=colour[row.route] if row.success else "0.6",
                    ls="-" if row.success else ":")
        for _name, x, y, r, _h in obstacle_table(radius):
            ax.add_patch(Circle((y, x), r, color="k"))
        ax.axvline(SUCCESS_Y, color="g", lw=0.8)
        start = st.sort_values("step").iloc[0]
        ax.plot(start.y, start.x, "k^")
        ax.set_title(f"{method_label(method)} (seed {seed}, {backend})", fontsize=9)
        ax.set_xlabel("y (m)")
        ax.set_ylabel("x (m)")
        ax.set_xlim(-0.32, 0.42)
        ax.set_ylim(0.18, 0.82)
        ax.set_aspect("equal")
    save_figure(fig, target)


def training_length_section(episodes: pd.DataFrame, out: Path) -> str:
    """Success and route entropy against training epochs, for every method and preset deployed at two or more
    lengths: is a method's row measured at convergence? Empty when no method has two lengths."""
    if "epochs" not in episodes.columns:
        return ""
    stats = per_seed(episodes)
    recipe = episodes[[*GROUP, "method", "seed", "recipe_preset", "epochs", "machine"]].drop_duplicates(
        [*GROUP, "method", "seed"])
    stats = stats.merge(recipe, on=[*GROUP, "method", "seed"])
    key = ["backend", "l3_radius", "recipe_preset", "method"]
    curves = [(k, g) for k, g in stats.groupby(key, sort=True) if g.epochs.nunique() >= 2]
    if not curves:
        return ""
    lines = ["## D3IL Avoiding: success against training length", "",
             "One method and preset deployed after different numbers of training epochs (the learning rate is "
             "constant, so a longer run continues a shorter one exactly). Mean ± s.d. over the seeds at each "
             "length, each seed's value beside with the CPU kind it was trained on (another kind trains other "
             "weights, so one seed on two kinds is two runs). Paper: its Avoiding table (its appendix trains the "
             "representative SL-FM run 2000 epochs; `cpu` trains 1000).", "",
             "| Method | Backend | Preset | Epochs | Seeds | Success | Per seed | Entropy | Trained on "
             "| Paper success |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for (backend, _, preset, method), g in curves:
        paper = PAPER_AVOIDING.get(method)
        for epochs, e in g.groupby("epochs"):
            values = ", ".join(f"{v:.3f} (s{int(s)})" for s, v in zip(e.seed, e.success, strict=True))
            lines.append(f"| {method_label(method)} | {BACKEND_LABELS.get(backend, backend)} | {preset} | {epochs} | "
                         f"{len(e)} | {_fmt(e.success.to_numpy())} | {values} | {_fmt(e.entropy.to_numpy())} | "
                         f"{'; '.join(sorted(e.machine.unique()))} | {'—' if paper is None else f'{paper[0]:.3f}'} |")
    figure = out / "avoiding_training_length.png"
    training_length_figure([(f"{method_label(method)} ({preset}, {backend})", g,
                             PAPER_AVOIDING.get(method, (None, None))) for (backend, _, preset, method), g in curves],
                           [("success", "success"), ("entropy", "route entropy (normalised)")], figure)
    lines += ["", "Success and route entropy against epochs: one line per training seed and CPU kind (a line joins "
              "only the lengths of one run); dashed: the paper's number.", "",
              f"![Avoiding success against training length]({figure.name})"]
    return "\n".join(lines)
