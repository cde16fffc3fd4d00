"""Route-control section of the report (tables written by `slfm control`)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from .report_avoiding import BACKEND_LABELS, GROUP, LABELS

# The paper's selector results on D3IL Avoiding: joint route-and-task success over this many target routes.
PAPER_BREADTH = {10: 1.0, 15: 0.933, 24: 0.917}
REACHED = 0.5  # a target counts as reached when its held-out success rate is at least this


def control_section(rows: pd.DataFrame) -> str:
    lines = ["## Route control through the handle (D3IL Avoiding)", "",
             "A selector chooses the handle every `every` policy calls for `slots` slots from the start; the "
             "schedule of each target route is chosen on the fit episodes' streams and evaluated on held-out "
             f"test streams. *Reached*: targets whose held-out route-and-task success is at least {REACHED}; "
             "*Test success*: mean over targets of the held-out success rate; *Free*: the same rate for free "
             "sampling. Breadth: the first N targets in order of their free-sampling frequency (most frequent "
             "first), beside the paper's selector (100% over 10 routes, 93.3% over 15, 91.7% over 24).", ""]
    for (backend, radius, preset), block in rows.groupby(GROUP, sort=False):
        lines += [f"### {BACKEND_LABELS.get(backend, backend)} backend, L3 radius {radius:g}, preset `{preset}`", "",
                  "| Method | Search | Seeds | Targets | Reached (held-out) | Test success | Fit success | Free "
                  "| Breadth 10 / 15 / 24 (paper 1.000 / 0.933 / 0.917) |", "|---|---|---|---|---|---|---|---|---|"]
        for (method, search), g in block.groupby(["method", "search"]):
            per_seed = []
            for _, s in g.groupby("seed"):
                order = s.sort_values("free_success", ascending=False, kind="stable")
                reached = order.test_success >= REACHED
                per_seed.append({"reached": reached.sum(), "targets": len(s), "test": s.test_success.mean(),
                                 "fit": s.fit_success.mean(), "free": s.free_success.mean(),
                                 **{n: reached.iloc[:n].mean() if len(s) >= n else np.nan for n in PAPER_BREADTH}})
            p = pd.DataFrame(per_seed)
            breadth = " / ".join("—" if p[n].isna().all() else f"{p[n].mean():.3f}" for n in PAPER_BREADTH)
            reached_cell = ", ".join(f"{int(r)}/{int(t)}" for r, t in zip(p.reached, p.targets, strict=True))
            fmt = lambda v: "—" if np.isnan(v) else f"{v:.3f}"  # noqa: E731
            lines.append(f"| {LABELS.get(method, method)} | {search} | {len(p)} | {int(p.targets.max())} | "
                         f"{reached_cell if search != 'none' else '—'} | {fmt(p.test.mean())} | {fmt(p.fit.mean())} "
                         f"| {fmt(p.free.mean())} | {breadth if search != 'none' else '—'} |")
        lines.append("")
    return "\n".join(lines)
