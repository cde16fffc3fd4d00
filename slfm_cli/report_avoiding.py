"""Avoiding sections of the report: the free-deployment table and the rollout map."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from .tables import save_figure

# The paper's "D3IL Avoiding results" table: (success, route entropy).
PAPER_AVOIDING = {
    "mm-fm": (0.225, 0.619), "modal-coupling": (0.335, 0.521), "cpd": (0.692, 0.944),
    "bet": (0.747, 0.844), "ibc": (0.760, 0.850), "fm": (0.798, 0.933),
    "slfm-nolift": (0.733, 0.907), "slfm": (0.825, 0.921),
    "z-field": (0.708, None),  # the paper's benchmark-comparison table gives its Avoiding success only
}
LABELS = {"slfm": "SL-FM", "slfm-nolift": "SL-FM w/o lift", "fm": "FM", "cpd": "CPD", "mm-fm": "MM-FM",
          "modal-coupling": "Modal coupling", "z-field": "z-cond. field", "bet": "BeT", "ibc": "IBC"}


def _fmt(values: np.ndarray) -> str:
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{values.mean():.3f} ± {values.std(ddof=1):.3f}"


GROUP = ["backend", "l3_radius", "preset"]  # a report row never mixes these
BACKEND_LABELS = {"d3il": "D3IL Panda", "pointmass": "point-mass surrogate"}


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
            lines.append(f"| {LABELS.get(method, method)} | {len(g)} x {int(g.episodes.median())} | "
                         f"{_fmt(g.success.to_numpy())} | {_fmt(g.success_149.to_numpy())} | "
                         f"{_fmt(g.entropy.to_numpy())} | {int(g.routes.max())} | {_fmt(g.collision.to_numpy())} "
                         f"| {ps} | {pe} |")
        for ref in ("bet", "ibc"):
            s, e = PAPER_AVOIDING[ref]
            lines.append(f"| {LABELS[ref]} (published, not run here) | — | — | — | — | — | — | {s:.3f} | {e:.3f} |")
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

    from tasks.avoiding import SUCCESS_Y, obstacle_table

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
        ax.set_title(f"{LABELS.get(method, method)} (seed {seed}, {backend})", fontsize=9)
        ax.set_xlabel("y (m)")
        ax.set_ylabel("x (m)")
        ax.set_xlim(-0.32, 0.42)
        ax.set_ylim(0.18, 0.82)
        ax.set_aspect("equal")
    save_figure(fig, target)


# The paper's same-prefix intervention table: future sep. (m), route changed, both success,
# both-success route change.
PAPER_INTERVENTION = {
    ("fm", "noise_resample"): (0.190, 0.767, 0.428, 0.286),
    ("z-field", "change_z"): (0.273, 0.930, 0.455, 0.421),
    ("slfm", "same_handle"): (0.000, 0.000, 0.787, 0.000),
    ("slfm", "change_handle"): (0.287, 0.911, 0.639, 0.578),
}
INTERVENTION_METRICS = ("future_sep_m", "route_changed", "both_success", "both_success_route_change")
N_BOOTSTRAP = 2000


def bootstrap_ci(values: np.ndarray, clusters: np.ndarray, purpose: str) -> tuple[float, float]:
    """95% percentile interval of the mean, resampling whole matched states (clusters)."""
    from . import rng

    ids, inverse = np.unique(clusters, return_inverse=True)
    sums = np.bincount(inverse, weights=values, minlength=len(ids))
    counts = np.bincount(inverse, minlength=len(ids)).astype(float)
    u = rng.uniform(0, np.arange(N_BOOTSTRAP), 0, f"report/bootstrap/{purpose}", len(ids))
    pick = np.minimum((u * len(ids)).astype(np.int64), len(ids) - 1)
    means = sums[pick].sum(1) / counts[pick].sum(1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(lo), float(hi)


def intervention_section(pairs: pd.DataFrame) -> str:
    df = pairs.copy()
    df["route_changed"] = (df.route_a != df.route_b).astype(float)
    df["both_success"] = (df.success_a & df.success_b).astype(float)
    df["both_success_route_change"] = df.both_success * df.route_changed
    df["cluster"] = df.backend + "/" + df.preset + "/" + df.seed.astype(str) + "/" + df.state_id.astype(str)
    order = ["noise_resample", "change_z", "change_handle", "same_noise", "same_handle"]
    lines = ["## Same-prefix source intervention (D3IL Avoiding)", "",
             "Pairs of branches from one replayed prefix that differ only inside the intervention window. "
             "Mean over pairs with a bootstrap 95% interval (resampling matched states); paper values in "
             "brackets.", "",
             "| Method | Intervention | Seeds | States | Decision step (median) | Pairs | Future sep. (m) "
             "| Route changed | Both success | Both-succ. route chg. |", "|---|---|---|---|---|---|---|---|---|---|"]
    methods = ["fm", "cpd", "z-field", "mm-fm", "modal-coupling", "slfm-nolift", "slfm"]  # the paper's order

    def rank(item):
        method, kind = item[0]
        return (methods.index(method) if method in methods else 99, method,
                order.index(kind) if kind in order else 9)

    blocks = list(df.groupby(GROUP, sort=False))
    for (backend, radius, preset), block in blocks:
        if len(blocks) > 1 or backend != "d3il":
            lines += [f"| **{BACKEND_LABELS.get(backend, backend)} backend, L3 radius {radius:g}, preset "
                      f"`{preset}`** | | | | | | | | | |"]
        lines += _intervention_rows(block, rank)
    return "\n".join(lines)


def _intervention_rows(df: pd.DataFrame, rank) -> list[str]:
    lines = []
    for (method, kind), g in sorted(df.groupby(["method", "intervention"]), key=rank):
        paper = PAPER_INTERVENTION.get((method, kind))
        cells = []
        for j, metric in enumerate(INTERVENTION_METRICS):
            v = g[metric].to_numpy(float)
            lo, hi = bootstrap_ci(v, g.cluster.to_numpy(), f"{method}/{kind}/{metric}")
            ref = f" [{paper[j]:.3f}]" if paper else ""
            cells.append(f"{v.mean():.3f} ({lo:.3f}–{hi:.3f}){ref}")
        decision = g.drop_duplicates("cluster").decision_step.median()
        lines.append(f"| {LABELS.get(method, method)} | {kind} | {g.seed.nunique()} | {g.cluster.nunique()} | "
                     f"{decision:g} | {len(g)} | " + " | ".join(cells) + " |")
    return lines
