"""Source-separation section of the report: how far a handle change moves the source, against a noise redraw."""

from __future__ import annotations

import pandas as pd

from .report_avoiding import BACKEND_LABELS, LABELS
from .report_protocol import METHOD_ORDER, prepare

COLUMNS = ("sigma", "mean_gap", "handle_shift_rms", "noise_shift_rms", "ratio", "lift_gap")


def _cell(per_seed: pd.Series, digits: int = 3) -> str:
    if len(per_seed) == 1:
        return f"{per_seed.iloc[0]:.{digits}f}"
    return f"{per_seed.mean():.{digits}f} ± {per_seed.std(ddof=1):.{digits}f}"


def _chunk_ratios(pairs: pd.DataFrame | None, method: str, keys: dict) -> str:
    """The protocol's first-chunk gap, handle change over own-noise redraw, per decision rule."""
    if pairs is None or "first_chunk_gap" not in pairs.columns:
        return "—"
    sel = pairs[(pairs.method == method) & pairs[list(keys)].eq(pd.Series(keys)).all(axis=1)]
    cells = []
    for rule, g in sel.groupby("decision_rule", sort=True):
        handle = g[g.intervention == "change_handle"].first_chunk_gap.dropna()
        noise = g[g.intervention == "same_handle_new_noise"].first_chunk_gap.dropna()
        if len(handle) and len(noise) and noise.mean() > 0:
            cells.append(f"{rule}: {handle.mean() / noise.mean():.2f}")
    return "; ".join(cells) or "—"


def sources_section(sources: pd.DataFrame, pairs: pd.DataFrame | None, group: list[str], title: str) -> str:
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
             "units before the field maps either. *Lift shift*: lambda |tau_b - tau_a|, the part of the handle's "
             "move that only the field's lifted input sees. *Chunk gap ratio*: the same comparison after the "
             "field, from the same-prefix protocol's first action chunks (handle change / own-noise redraw) of "
             "the same method and setting, where the report has them; the two tables come from the same recipe, "
             "from the same trained instances only where their checkpoints agree. Mean ± s.d. over seeds.", "",
             "| Method | Setting | Seeds | States | Source scale sigma | Mean gap | Handle shift | Noise shift "
             "| Handle / noise | Lift shift | Chunk gap ratio (protocol) |", "|" + "---|" * 11]
    order = {m: i for i, m in enumerate(reversed(METHOD_ORDER))}
    for keys, block in df.groupby(group, sort=True):
        keys = dict(zip(group, keys if isinstance(keys, tuple) else (keys,), strict=True))
        for method, g in sorted(block.groupby("method"), key=lambda x: (order.get(x[0], 99), x[0])):
            per_seed = g.groupby("seed")[list(COLUMNS)].mean()
            setting = " / ".join(f"{BACKEND_LABELS.get(v, v)}" if k == "backend" else f"{v:g}" if
                                 isinstance(v, float) else f"`{v}`" for k, v in keys.items())
            lines.append(f"| {LABELS.get(method, method)} | {setting} | {len(per_seed)} | "
                         f"{g.groupby('seed').state.nunique().min()} | "
                         + " | ".join(_cell(per_seed[c]) for c in COLUMNS)
                         + f" | {_chunk_ratios(pairs, method, keys)} |")
    return "\n".join(lines) + "\n"
