"""Per-step mutual information between the active handle and the route, from free deployments.

For every env step t up to MAX_STEP and every episode still running at t, the handle active at
t is the one drawn at the policy call that produced t's action (call t // execute_steps, from the
`handles` column). Against it: each route digit of the episode's final route (a level never
reached is its own value, `-`) and success. Estimator: plug-in mutual information with the
Miller-Madow correction of each entropy, I = H(X) + H(Y) - H(X, Y) with H = H_plugin + (m - 1) / 2N
(m occupied cells), in nats. Computed per training seed (handle k of one seed is not handle k of
another) and averaged over seeds; the 95% interval resamples episodes within each seed, and the
null band is the 95th percentile of the same average with the handles permuted across episodes.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from ..core import rng
from ..core.tables import atomic_path, save_figure

MAX_STEP = 75
N_BOOT = 100
N_PERM = 100
TARGETS = ("digit0", "digit1", "digit2", "success")


def _entropy_mm(counts: np.ndarray, n: int) -> float:
    p = counts[counts > 0] / n
    return float(-(p * np.log(p)).sum() + (len(p) - 1) / (2 * n))


def mutual_information(x: np.ndarray, y: np.ndarray) -> float:
    """Miller-Madow-corrected plug-in MI (nats) of two integer-coded samples."""
    n = len(x)
    if n < 2:
        return float("nan")
    nx, ny = int(x.max()) + 1, int(y.max()) + 1
    joint = np.bincount(x * ny + y, minlength=nx * ny)
    return (_entropy_mm(np.bincount(x, minlength=nx), n) + _entropy_mm(np.bincount(y, minlength=ny), n)
            - _entropy_mm(joint, n))


def _codes(values: pd.Series) -> np.ndarray:
    return pd.factorize(values, sort=True)[0].astype(np.int64)


def seed_curves(g: pd.DataFrame, execute_steps: int, purpose: str) -> dict[str, np.ndarray]:
    """Per target, a (MAX_STEP + 1, 1 + N_BOOT + N_PERM) array for one seed: by step, the estimate, its
    bootstrap replicates and its permutation replicates (NaN where fewer than 10 episodes run)."""
    routes = g.route.astype(str)
    targets = {"digit0": _codes(routes.str[0]), "digit1": _codes(routes.str[1]), "digit2": _codes(routes.str[2]),
               "success": g.success.to_numpy(bool).astype(np.int64)}
    steps = g.steps.to_numpy()
    handles = list(g.handles)
    out = {t: np.full((MAX_STEP + 1, 1 + N_BOOT + N_PERM), np.nan) for t in TARGETS}
    for step in range(MAX_STEP + 1):
        call = step // execute_steps
        alive = np.flatnonzero((steps > step) & np.array([len(h) > call for h in handles]))
        if len(alive) < 10:
            continue
        h = np.array([handles[i][call] for i in alive], dtype=np.int64)
        u_boot = rng.uniform(0, np.arange(N_BOOT), step, f"{purpose}/boot", len(alive))
        u_perm = rng.uniform(0, np.arange(N_PERM), step, f"{purpose}/perm", len(alive))
        boot = np.minimum((u_boot * len(alive)).astype(np.int64), len(alive) - 1)
        perm = np.argsort(u_perm, axis=1)
        for name in TARGETS:
            y = targets[name][alive]
            row = out[name][step]
            row[0] = mutual_information(h, y)
            for b in range(N_BOOT):
                row[1 + b] = mutual_information(h[boot[b]], y[boot[b]])
            for b in range(N_PERM):
                row[1 + N_BOOT + b] = mutual_information(h[perm[b]], y)
    return out


def mi_table(episodes: pd.DataFrame) -> pd.DataFrame:
    """One row per (backend, preset, method, step, target): MI averaged over seeds, 95% interval, null band;
    no rows for tables that do not record the handles per call."""
    rows = []
    if "execute_steps" not in episodes.columns or "handles" not in episodes.columns:
        return pd.DataFrame(rows)
    keys = ["backend", "l3_radius", "preset", "method"]
    for key, block in episodes.groupby(keys):
        if block.handles.map(lambda h: int(np.max(h, initial=0))).max() == 0:
            continue  # a method without handles
        per_seed = []
        for seed, g in block.groupby("seed"):
            per_seed.append(seed_curves(g, int(g.execute_steps.iloc[0]), f"report/mi/{'/'.join(map(str, key))}/{seed}"))
        for name in TARGETS:
            stack = np.stack([c[name] for c in per_seed])  # seeds x steps x replicates
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # steps no seed's episodes reach stay NaN
                mean = np.nanmean(stack, axis=0) if np.isfinite(stack).any() else stack[0]
            for step in range(MAX_STEP + 1):
                r = mean[step]
                if not np.isfinite(r[0]):
                    continue
                lo, hi = np.nanpercentile(r[1:1 + N_BOOT], [2.5, 97.5])
                rows.append({**dict(zip(keys, key, strict=True)), "seeds": len(per_seed), "step": step,
                             "target": name, "mi_nats": r[0], "ci_lo": lo, "ci_hi": hi,
                             "null_95": np.nanpercentile(r[1 + N_BOOT:], 95)})
    return pd.DataFrame(rows)


def mi_section(table: pd.DataFrame, out: Path) -> str:
    """The MI table's section (its numbers in a CSV beside it) and figure; empty without handle rows."""
    if table.empty:
        return ""
    csv = out / "handle_route_mi.csv"
    tmp = atomic_path(csv)
    try:
        table.to_csv(tmp, index=False, float_format="%.5f")
        tmp.replace(csv)
    finally:
        tmp.unlink(missing_ok=True)
    figure = out / "handle_route_mi.png"
    mi_figure(table, figure)
    lines = ["## Handle / route mutual information per step (free deployment)", "",
             "Miller-Madow-corrected plug-in MI (nats) between the handle active at each env step and each route "
             "digit of the episode's route, and success; mean over training seeds, bootstrap 95% interval over "
             "episodes, permutation-null 95th percentile. Numbers in "
             f"`{csv.name}`. Peak per target (step, MI, null):", "",
             "| Method | Backend / preset | Seeds | digit0 | digit1 | digit2 | success |",
             "|---|---|---|---|---|---|---|"]
    for (method, backend, preset), g in table.groupby(["method", "backend", "preset"]):
        cells = []
        for name in TARGETS:
            t = g[g.target == name]
            best = t.loc[t.mi_nats.idxmax()]
            cells.append(f"step {int(best.step)}: {best.mi_nats:.3f} ({best.null_95:.3f})")
        lines.append(f"| {method} | {backend} / {preset} | {int(g.seeds.max())} | " + " | ".join(cells) + " |")
    lines += ["", f"![handle-route mutual information]({figure.name})"]
    return "\n".join(lines)


def mi_figure(table: pd.DataFrame, target: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = list(table.groupby(["method", "backend", "preset"]))
    fig, axes = plt.subplots(1, len(groups), figsize=(5 * len(groups), 3.6), squeeze=False)
    for ax, ((method, backend, preset), g) in zip(axes[0], groups, strict=True):
        for name in TARGETS:
            t = g[g.target == name].sort_values("step")
            line = ax.plot(t.step, t.mi_nats, label=name)[0]
            ax.fill_between(t.step, t.ci_lo, t.ci_hi, color=line.get_color(), alpha=0.2)
            ax.plot(t.step, t.null_95, color=line.get_color(), ls=":", lw=0.8)
        ax.set_title(f"{method} ({backend}, {preset}): handle vs route", fontsize=9)
        ax.set_xlabel("env step")
        ax.set_ylabel("MI (nats); dotted: permutation null 95%")
    axes[0][0].legend(fontsize=8)
    save_figure(fig, target)
