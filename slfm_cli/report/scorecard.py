"""The reproduction scorecard: every claim of the paper the harness measures, the paper's number beside
ours, and a verdict computed from the numbers.

The claims are data (`claims.toml` beside this file, one entry each); a claim names a measure, and
the measure reads the stored tables at every setting the claim can be measured at (D3IL Avoiding at
the presets `paper` and `cpu`, the point mass only where D3IL has no rows; PushT per base recipe).
Verdicts:
- a value claim: *reproduced* when our whole 95% interval lies within the claim's equivalence margin of
  the paper's number (DEFAULT_MARGIN, or the claim's `margin`), *consistent (underpowered)* when the
  interval holds the paper's number but reaches beyond the margin (with the seeds that would decide it
  at the observed spread), else *higher* or *lower*; with one seed and a per-seed statistic there is no
  interval and the verdict says so;
- a direction claim (the paper says A exceeds B): *reproduced* when the interval of our difference
  lies above 0, *direction reversed* when it lies below, *inconclusive* when it covers 0;
- a qualitative claim (where the MI peaks): *reproduced* or *not reproduced*;
- a viability claim (the paper: a setting "remains viable"): *reproduced* when the interval of its success
  minus the base preset's reaches 0 or above, else *lower than the base*;
- *not measured*, with the reason, where no table or no method of the harness measures it.
A claim with `extends = "ID"` is not the paper's: it applies paper claim ID's contrast to a method the
paper did not run (Diffusion Policy in place of FM) or asks it of a latent the paper did not steer (a
policy's source noise beside SL-FM's handle); it is scored by the same rules, in its own table and its
own count, never among the paper's claims. A two-method contrast may name `other_preset`: the other
method's side is then read at that preset (its own training length) instead of the claim method's.
Intervals: the two-level bootstrap (seeds, then episodes / pairs / targets / samples) for means of
per-unit values; a t-interval over seeds for per-seed statistics (route entropy).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from ..core.tables import TableError, write_text
from .common import base_preset, two_level_bootstrap
from .control import FORM, fit_streams_text

CLAIMS_FILE = Path(__file__).with_name("claims.toml")
AVOIDING_SETTINGS = (("d3il", "paper"), ("d3il", "cpu"))  # the point mass stands in only where these are empty
# The paper's band rule, and the depth rules that decide after a real prefix (the band holds the start, so there
# the band rule decides at the reset state): y >= -0.2, where the level-1 digit is still open in most states, and
# y >= -0.15, where it is decided in most (each depth rule is also read on its open states alone).
PROTOCOL_RULES = ("band", "depth>=-0.2", "depth>=-0.15")


@dataclass(frozen=True)
class Claim:
    id: str
    statement: str
    where: str
    measure: str
    paper: float | None = None
    params: dict = field(default_factory=dict)
    extends: str | None = None  # the paper claim whose contrast this one applies to another method


@dataclass(frozen=True)
class Measured:
    """One claim measured at one setting: our value with its spread and interval, and the verdict."""

    setting: str
    value: float | None
    text: str  # ours, as shown: "0.867 ± 0.010 (0.851–0.882)"
    verdict: str


def load_claims(path: Path = CLAIMS_FILE) -> list[Claim]:
    """The claims file, checked: unique ids, known measures, a number where the measure needs one."""
    try:
        entries = tomllib.loads(path.read_text())["claim"]
    except (OSError, tomllib.TOMLDecodeError, KeyError) as exc:
        raise TableError(f"report: cannot read the claims file {path} ({type(exc).__name__})") from None
    claims, seen = [], set()
    for entry in entries:
        entry = dict(entry)
        try:
            claim = Claim(entry.pop("id"), entry.pop("statement"), entry.pop("where"), entry.pop("measure"),
                          entry.pop("paper", None), extends=entry.pop("extends", None), params=entry)
        except KeyError as exc:
            raise TableError(f"report: a claim in {path} lacks {exc}") from None
        if claim.id in seen:
            raise TableError(f"report: claim '{claim.id}' appears twice in {path}")
        if claim.measure not in MEASURES:
            raise TableError(f"report: claim '{claim.id}' names an unknown measure '{claim.measure}'")
        if claim.extends is None and claim.measure in NEEDS_PAPER and claim.paper is None:
            raise TableError(f"report: claim '{claim.id}' ({claim.measure}) needs the paper's number")
        if claim.extends is not None and claim.measure not in DIRECTION_MEASURES:
            raise TableError(f"report: claim '{claim.id}' extends '{claim.extends}' but its measure "
                             f"'{claim.measure}' needs the paper's number; an extension compares two methods")
        if claim.extends is not None and claim.paper is not None:
            raise TableError(f"report: claim '{claim.id}' extends '{claim.extends}', so the paper has no number "
                             "for it; drop its `paper`")
        if "other_preset" in claim.params and claim.measure not in OTHER_PRESET_MEASURES:
            raise TableError(f"report: claim '{claim.id}' names `other_preset`, which only the Avoiding contrasts "
                             f"({', '.join(sorted(OTHER_PRESET_MEASURES))}) read")
        seen.add(claim.id)
        claims.append(claim)
    by_id = {c.id: c for c in claims}
    for claim in claims:
        if claim.extends is not None and (claim.extends not in by_id or by_id[claim.extends].extends is not None):
            raise TableError(f"report: claim '{claim.id}' extends '{claim.extends}', which is not a paper claim "
                             f"of {path}")
    return claims


# --- intervals and verdicts -------------------------------------------------------------------------------
def bootstrap_interval(values: np.ndarray, seeds: np.ndarray, units: np.ndarray, purpose: str
                       ) -> tuple[float, float, np.ndarray]:
    reps = two_level_bootstrap(np.asarray(values, float), np.asarray(seeds), np.asarray(units), purpose)
    lo, hi = np.percentile(reps, [2.5, 97.5])
    return float(lo), float(hi), reps


def seed_interval(per_seed: np.ndarray) -> tuple[float, float] | None:
    """95% t-interval of the mean over seeds; None with one seed."""
    from scipy.stats import t

    n = len(per_seed)
    if n < 2:
        return None
    half = t.ppf(0.975, n - 1) * per_seed.std(ddof=1) / math.sqrt(n)
    return float(per_seed.mean() - half), float(per_seed.mean() + half)


# The equivalence margin of a value claim, per measure (absolute, in the measure's units): "reproduced" needs our
# whole 95% interval within it of the paper's number. 0.05 on a rate or a normalised entropy in [0, 1]: one seed's
# 480 rollouts alone put a 95% half-width of about 0.03 on a success rate near 0.85, so 0.05 is the tightest margin
# a reproduction on a few seeds can meet, and half the +-0.10 a 3-seed t-interval of route entropy spans. The
# future separation is in metres (about 0.2 m in the paper's table): 0.02 m, the same tenth of its scale.
DEFAULT_MARGIN = 0.05
METRIC_MARGINS = {"future_sep_m": 0.02}
MAX_SEEDS_NEEDED = 1000


def margin_of(claim: Claim) -> float:
    if "margin" in claim.params:
        return float(claim.params["margin"])
    return METRIC_MARGINS.get(claim.params.get("metric", ""), DEFAULT_MARGIN)


def seeds_needed(n: int, interval: tuple[float, float], mean: float, paper: float, margin: float,
                 per_seed: np.ndarray | None = None) -> int | None:
    """Seeds at which an interval of this spread would decide the claim: shrunk enough to lie within the margin
    of the paper's number, or to exclude it, whichever needs fewer. A t-interval over seeds (`per_seed` given)
    shrinks as t(n-1) s / sqrt(n); a bootstrap interval as 1 / sqrt(n), whose asymmetry the half-width ignores, so
    the count is at least n + 1 (the interval at n seeds holds the number). None when the spread is 0."""
    from scipy.stats import t

    gap = abs(mean - paper)
    target = max(margin - gap, gap)
    half = (interval[1] - interval[0]) / 2
    if target <= 0 or half <= 0:
        return None
    if per_seed is None:
        return min(max(math.ceil(n * (half / target) ** 2 - 1e-9), n + 1), MAX_SEEDS_NEEDED)
    spread = float(np.std(per_seed, ddof=1))
    for m in range(max(n + 1, 2), MAX_SEEDS_NEEDED):
        if t.ppf(0.975, m - 1) * spread / math.sqrt(m) <= target:
            return m
    return MAX_SEEDS_NEEDED


def value_verdict(paper: float, interval: tuple[float, float] | None, mean: float, margin: float = DEFAULT_MARGIN,
                  n_seeds: int = 0, per_seed: np.ndarray | None = None) -> str:
    """*reproduced*: our whole interval lies within `margin` of the paper's number; *consistent (underpowered)*:
    it holds the paper's number but reaches beyond the margin (with the seeds that would decide it at this
    spread); else *higher* / *lower*."""
    if interval is None:
        side = "higher" if mean > paper else "lower" if mean < paper else "equal"
        return f"{side} (no interval: one seed)"
    lo, hi = interval
    eps = 1e-12
    if paper - margin - eps <= lo and hi <= paper + margin + eps:
        return "reproduced"
    if lo - eps <= paper <= hi + eps:
        need = seeds_needed(n_seeds, interval, mean, paper, margin, per_seed)
        decide = "" if need is None else (f": about {need} seeds would decide it at this spread" if need <
                                          MAX_SEEDS_NEEDED else f": more than {MAX_SEEDS_NEEDED - 1} seeds at this "
                                          "spread")
        return f"consistent (underpowered, interval wider than the +-{margin:g} margin{decide})"
    return "higher" if lo > paper else "lower"


def direction_verdict(interval: tuple[float, float]) -> str:
    lo, hi = interval
    if lo > 0:
        return "reproduced"
    if hi < 0:
        return "direction reversed"
    return "inconclusive (interval covers 0)"


def _spread_text(per_seed: np.ndarray, interval: tuple[float, float] | None, digits: int = 3) -> str:
    text = f"{per_seed.mean():.{digits}f}"
    if len(per_seed) > 1:
        text += f" ± {per_seed.std(ddof=1):.{digits}f}"
    text += f" ({len(per_seed)} seed{'s' if len(per_seed) != 1 else ''})"
    if interval is not None:
        text += f" [{interval[0]:.{digits}f}, {interval[1]:.{digits}f}]"
    return text


# --- settings ---------------------------------------------------------------------------------------------
def _released_geometry(df: pd.DataFrame) -> pd.DataFrame:
    """The rows at D3IL's released level-3 radius (0.025), the geometry every Avoiding claim is scored at."""
    return df[df.l3_radius == 0.025] if "l3_radius" in df.columns else df


def _avoiding_settings(df: pd.DataFrame, methods: list[str]) -> list[tuple[str, pd.DataFrame]]:
    """(label, rows) per setting at which every method of the claim has rows."""
    base = _released_geometry(df)
    out = []
    for backend, preset in AVOIDING_SETTINGS:
        rows = base[(base.backend == backend) & (base.preset == preset)]
        if all((rows.method == m).any() for m in methods):
            out.append((f"D3IL Panda, preset `{preset}`", rows))
    if not out:
        rows = base[(base.backend == "pointmass") & (base.preset == "cpu")]
        if all((rows.method == m).any() for m in methods):
            out.append(("point mass, preset `cpu`", rows))
    return out


def _two_sides(df: pd.DataFrame, claim: Claim) -> list[tuple[str, pd.DataFrame, pd.DataFrame]]:
    """(label, the claim's method's rows, the other method's rows) per setting. Both sides
    share the setting, unless the claim names `other_preset`: then the claim's method is read at that preset's
    base (`cpu` for `cpu + train.epochs=5000`) and the other at the preset itself on the same backend, so each
    method is scored at its own training length of one recipe (Diffusion Policy needs about five times FM's
    epochs)."""
    method, other = claim.params["method"], claim.params["other"]
    other_preset = claim.params.get("other_preset")
    if other_preset is None:
        return _per_kind([(label, rows[rows.method == method], rows[rows.method == other])
                          for label, rows in _avoiding_settings(df, [method, other])])
    base = _released_geometry(df)
    out = []
    for label, rows in _avoiding_settings(df, [method]):
        if rows.preset.iloc[0] != base_preset(other_preset):
            continue
        b = base[(base.backend == rows.backend.iloc[0]) & (base.preset == other_preset) & (base.method == other)]
        if not b.empty:
            out.append((f"{label}; `{other}` at preset `{other_preset}`", rows[rows.method == method], b))
    return _per_kind(out)


def _kinds(df: pd.DataFrame) -> list[str]:
    return sorted(df.cpu_kind.unique()) if "cpu_kind" in df.columns else []


def _per_kind(sides: list[tuple[str, pd.DataFrame, pd.DataFrame]]) -> list[tuple[str, pd.DataFrame, pd.DataFrame]]:
    """Each (label, a, b) of a two-method contrast, then, where its seeds were trained on more than one CPU kind,
    the same contrast on each kind both sides have seeds of (other kernels give other weights: a contrast within
    one kind compares policies trained alike)."""
    out = []
    for label, a, b in sides:
        out.append((label, a, b))
        kinds = sorted(set(_kinds(a)) | set(_kinds(b)))
        if len(kinds) < 2:
            continue
        for kind in sorted(set(_kinds(a)) & set(_kinds(b))):
            out.append((f"{label}; trained on {kind} only", a[a.cpu_kind == kind], b[b.cpu_kind == kind]))
    return out


# --- measures ---------------------------------------------------------------------------------------------
def _rate(claim: Claim, label: str, g: pd.DataFrame, metric: str, unit: str) -> Measured:
    """A value claim on the mean of per-unit values (episodes, pairs): two-level bootstrap interval."""
    lo, hi, _ = bootstrap_interval(g[metric].to_numpy(float), g.seed.to_numpy(), g[unit].to_numpy(),
                                   f"scorecard/{claim.id}/{label}")
    per_seed = g.groupby("seed")[metric].mean().to_numpy()
    mean = float(g[metric].mean())
    return Measured(label, mean, _spread_text(per_seed, (lo, hi)),
                    value_verdict(claim.paper, (lo, hi), mean, margin_of(claim), len(per_seed)))


def _success(tables, claim: Claim) -> list[Measured]:
    episodes = tables.get("avoiding_episodes")
    if episodes is None:
        return []
    out = []
    for label, rows in _avoiding_settings(episodes, [claim.params["method"]]):
        out.append(_rate(claim, label, rows[rows.method == claim.params["method"]], "success", "episode"))
    return out


def _entropy(tables, claim: Claim) -> list[Measured]:
    from .avoiding import per_seed as avoiding_per_seed

    episodes = tables.get("avoiding_episodes")
    if episodes is None:
        return []
    out = []
    for label, rows in _avoiding_settings(episodes, [claim.params["method"]]):
        stats = avoiding_per_seed(rows[rows.method == claim.params["method"]])
        values = stats.entropy.to_numpy(float)
        interval = seed_interval(values)
        out.append(Measured(label, values.mean(), _spread_text(values, interval),
                            value_verdict(claim.paper, interval, values.mean(), margin_of(claim), len(values),
                                          values)))
    return out


def _difference(a: pd.DataFrame, b: pd.DataFrame, metric: str, unit: str, purpose: str) -> tuple[float, tuple]:
    """Difference of means a - b with the 95% interval of independent bootstrap replicates' difference."""
    _, _, reps_a = bootstrap_interval(a[metric].to_numpy(float), a.seed.to_numpy(), a[unit].to_numpy(), f"{purpose}/a")
    _, _, reps_b = bootstrap_interval(b[metric].to_numpy(float), b.seed.to_numpy(), b[unit].to_numpy(), f"{purpose}/b")
    lo, hi = np.percentile(reps_a - reps_b, [2.5, 97.5])
    return float(a[metric].mean() - b[metric].mean()), (float(lo), float(hi))


def _sides(a: pd.DataFrame, b: pd.DataFrame) -> str:
    """Seeds on each side of a difference, and the CPU kinds that trained them where they are not one kind
    (other kernels, other weights)."""
    text = f"{a.seed.nunique()} / {b.seed.nunique()} seeds"
    kinds_a, kinds_b = _kinds(a), _kinds(b)
    if kinds_a and kinds_b and (kinds_a != kinds_b or len(kinds_a) > 1):
        text += f"; trained on {' + '.join(kinds_a)} / {' + '.join(kinds_b)}"
    return text


def _difference_text(diff: float, interval: tuple, seeds: str) -> str:
    return f"{diff:+.3f} [{interval[0]:+.3f}, {interval[1]:+.3f}] ({seeds})"


def _direction(claim: Claim, label: str, diff: float, interval: tuple, seeds: str) -> Measured:
    return Measured(label, diff, _difference_text(diff, interval, seeds), direction_verdict(interval))


def _success_difference(tables, claim: Claim) -> list[Measured]:
    episodes = tables.get("avoiding_episodes")
    if episodes is None:
        return []
    out = []
    for label, a, b in _two_sides(episodes, claim):
        diff, interval = _difference(a, b, "success", "episode", f"scorecard/{claim.id}/{label}")
        out.append(_direction(claim, label, diff, interval, _sides(a, b)))
    return out


def _pusht_rows(tables, methods: list[str]) -> list[tuple[str, pd.DataFrame]]:
    episodes = tables.get("pusht_episodes")
    if episodes is None:
        return []
    base = episodes[~episodes.recipe.str.contains(r" \+ ", regex=True)]
    return [(f"PushT, recipe `{recipe}`", g) for recipe, g in base.groupby("recipe", sort=True)
            if all((g.method == m).any() for m in methods)]


def _coverage(tables, claim: Claim) -> list[Measured]:
    out = []
    for label, rows in _pusht_rows(tables, [claim.params["method"]]):
        out.append(_rate(claim, label, rows[rows.method == claim.params["method"]], "max_coverage", "episode"))
    return out


def _coverage_difference(tables, claim: Claim) -> list[Measured]:
    method, other = claim.params["method"], claim.params["other"]
    out = []
    sides = [(label, rows[rows.method == method], rows[rows.method == other])
             for label, rows in _pusht_rows(tables, [method, other])]
    for label, a, b in _per_kind(sides):
        diff, interval = _difference(a, b, "max_coverage", "episode", f"scorecard/{claim.id}/{label}")
        out.append(_direction(claim, label, diff, interval, _sides(a, b)))
    return out


def _best_difference(tables, claim: Claim) -> list[Measured]:
    """'The claim's method beats every other method of the paper's column': at each recipe (preset and training
    length) the claim's method was run at, its difference to every other method, all read at that recipe.
    *reproduced* when every difference's interval lies above 0, *direction reversed* when some lies below (that
    method named), else *inconclusive*; a recipe some method lacks is *not measured*, naming it."""
    p = claim.params
    method, others = p["method"], list(p["others"])
    if p["task"] == "pusht":
        episodes, metric = tables.get("pusht_episodes"), "max_coverage"
        groups = [] if episodes is None else _pusht_rows(tables, [method])
    else:
        episodes, metric = tables.get("avoiding_episodes"), "success"
        groups = [] if episodes is None else _avoiding_settings(episodes, [method])
    out = []
    for label, rows in groups:
        missing = [o for o in others if not (rows.method == o).any()]
        if missing:
            verb = "has" if len(missing) == 1 else "have"
            out.append(Measured(label, None, "—", f"not measured: {', '.join(missing)} {verb} no rows at this recipe, "
                                "so the column cannot be read at one recipe"))
            continue
        subsets = [(label, rows)]
        kinds = _kinds(rows)
        if len(kinds) > 1:  # the same comparison on each CPU kind that trained every method of the column
            subsets += [(f"{label}; trained on {k} only", rows[rows.cpu_kind == k]) for k in kinds
                        if all((rows[rows.cpu_kind == k].method == m).any() for m in [method, *others])]
        for sub_label, rest in subsets:
            mine = rest[rest.method == method]
            diffs = {o: _difference(mine, rest[rest.method == o], metric, "episode",
                                    f"scorecard/{claim.id}/{sub_label}/{o}") for o in others}
            rival = max(others, key=lambda o: rest[rest.method == o][metric].mean())
            diff, interval = diffs[rival]
            below = [o for o, (_, (_, hi)) in diffs.items() if hi < 0]
            verdict = ("reproduced" if all(lo > 0 for _, (lo, _) in diffs.values()) else
                       f"direction reversed ({', '.join(below)} above it)" if below else
                       "inconclusive (an interval covers 0)")
            text = (f"{diff:+.3f} [{interval[0]:+.3f}, {interval[1]:+.3f}] against {rival}, the best other "
                    f"({rest[rest.method == rival][metric].mean():.3f}; {_sides(mine, rest[rest.method == rival])})")
            out.append(Measured(sub_label, diff, text, verdict))
    return out


def _protocol_rules(tables) -> list[tuple[str, pd.DataFrame]]:
    """(rule, prepared pairs) at window 5 for the paper's band rule and for the depth rule before level 1
    (a real prefix)."""
    from .protocol import prepare

    pairs = tables.get("avoiding_interventions")
    if pairs is None:
        return []
    df = prepare(pairs)
    return [(rule, df[(df.decision_rule == rule) & (df.window == 5)]) for rule in PROTOCOL_RULES]


def _rule_label(label: str, rule: str, *sides: pd.DataFrame, states: str = "") -> str:
    """The setting, the rule ('decision at y >= -0.15' for a depth rule), which of its states are read, and where
    each side decided (median decision step over its matched states): one median per method, as a median pooled
    over the setting's methods describes none of them."""
    from .protocol import decision_label, median_decision_step

    steps = " / ".join(f"{median_decision_step(side):g}" for side in sides)
    depth = sides[0].decision_depth.iloc[0] if "decision_depth" in sides[0] else np.nan
    rule_text = f"rule `{rule}`" if np.isnan(depth) else decision_label(depth)
    return (f"{label}, {rule_text}{', ' + states if states else ''} "
            f"(median decision step{'s' if len(sides) > 1 else ''} {steps})")


def _state_sets(*sides: pd.DataFrame) -> list[tuple[str, tuple[pd.DataFrame, ...]]]:
    """(which states, the sides' pairs on them): a depth rule's contrast on all its states and on the states whose
    digit of the level the rule decides before was still open (the protocol's own route_at_decision), with the
    state counts; the band rule on all its states."""
    from .protocol import digit_in_question, open_at

    depth = sides[0].decision_depth.iloc[0] if "decision_depth" in sides[0] else np.nan
    level = digit_in_question(float(depth))
    if level is None or "route_at_decision" not in sides[0] or any(s.route_at_decision.isna().any() for s in sides):
        return [("", sides)]
    counts = lambda parts: " / ".join(str(part.drop_duplicates(["seed", "state_id"]).shape[0])  # noqa: E731
                                      for part in parts)
    opened = tuple(open_at(side, level) for side in sides)
    out = [(f"all states ({counts(sides)})", sides)]
    if all(len(o) for o in opened):
        out.append((f"L{level + 1} digit open ({counts(opened)} states)", opened))
    else:
        out.append((f"L{level + 1} digit open (no open state on a side: {counts(opened)})", ()))
    return out


def _intervention(tables, claim: Claim) -> list[Measured]:
    p = claim.params
    out = []
    for rule, at_rule in _protocol_rules(tables):
        for label, rows in _avoiding_settings(at_rule, [p["method"]]):
            mine = rows[rows.method == p["method"]]
            if mine.empty or mine[mine.intervention == p["intervention"]].empty:
                continue
            for states, parts in _state_sets(mine):
                if not parts:
                    out.append(Measured(_rule_label(label, rule, mine, states=states), None, "—",
                                        "not measured: no decision state with the digit open"))
                    continue
                g = parts[0][parts[0].intervention == p["intervention"]]
                if not g.empty:
                    out.append(_rate(claim, _rule_label(label, rule, parts[0], states=states), g, p["metric"],
                                     "state_id"))
    return out


def _intervention_difference(tables, claim: Claim) -> list[Measured]:
    from .protocol import comparability

    p = claim.params
    out = []
    for rule, at_rule in _protocol_rules(tables):
        for setting, a_all, b_all in _two_sides(at_rule, claim):
            a_all = a_all[a_all.intervention == p["intervention"]]
            b_all = b_all[b_all.intervention == p["other_intervention"]]
            if a_all.empty or b_all.empty:
                continue
            for states, parts in _state_sets(a_all, b_all):
                if not parts:
                    out.append(Measured(_rule_label(setting, rule, a_all, b_all, states=states), None, "—",
                                        "not measured: no decision state with the digit open on a side"))
                    continue
                a, b = parts
                label = _rule_label(setting, rule, a, b, states=states)
                why = comparability(a, b)
                if why is not None:
                    out.append(Measured(label, None, "—", f"not comparable: {why}"))
                    continue
                diff, interval = _difference(a, b, p["metric"], "state_id", f"scorecard/{claim.id}/{label}")
                out.append(_direction(claim, label, diff, interval, _sides(a, b)))
    return out


def _mi_curves(tables, claim: Claim) -> list[tuple[str, pd.DataFrame]]:
    mi = tables.get("mi")
    if mi is None or mi.empty:
        return []
    mine = mi[mi.method == claim.params["method"]]
    return [(label, rows) for label, rows in _avoiding_settings(mine, [claim.params["method"]])]


def _peak(curve: pd.DataFrame, target: str) -> pd.Series:
    t = curve[curve.target == target]
    return t.loc[t.mi_nats.idxmax()]


def _level_step(tables, setting_rows: pd.DataFrame, method: str, level: int) -> float | None:
    """Median env step at which successful episodes first enter route level `level`'s band."""
    from tasks.avoiding import BAND_HALF_WIDTH, L1_Y, L2_Y

    steps = tables.get("avoiding_steps")
    episodes = tables.get("avoiding_episodes")
    if steps is None or episodes is None:
        return None
    keys = setting_rows[["backend", "preset"]].drop_duplicates()
    ok = episodes.merge(keys, on=["backend", "preset"])
    ok = ok[(ok.method == method) & ok.success][["seed", "episode"]]
    s = steps.merge(keys, on=["backend", "preset"]) if "preset" in steps.columns else steps
    s = s[s.method == method].merge(ok, on=["seed", "episode"])
    y_level = (L1_Y, L2_Y)[level - 1] - BAND_HALF_WIDTH
    first = s[s.y >= y_level].groupby(["seed", "episode"]).step.min()
    return float(first.median()) if len(first) else None


def _mi_before_level(tables, claim: Claim) -> list[Measured]:
    out = []
    for label, curve in _mi_curves(tables, claim):
        peak = _peak(curve, claim.params["target"])
        reach = _level_step(tables, curve, claim.params["method"], int(claim.params["level"]))
        if reach is None:
            out.append(Measured(label, None, f"peak at step {int(peak.step)}", "not measured: no per-step table"))
            continue
        ok = peak.step < reach
        out.append(Measured(label, float(peak.step), f"peak at step {int(peak.step)} ({peak.mi_nats:.3f} nats); "
                            f"level {claim.params['level']} reached at step {reach:g} (median)",
                            "reproduced" if ok else "not reproduced"))
    return out


def _mi_later(tables, claim: Claim) -> list[Measured]:
    out = []
    for label, curve in _mi_curves(tables, claim):
        mine, other = _peak(curve, claim.params["target"]), _peak(curve, claim.params["other_target"])
        out.append(Measured(label, float(mine.step), f"{claim.params['target']} peak at step {int(mine.step)}, "
                            f"{claim.params['other_target']} at step {int(other.step)}",
                            "reproduced" if mine.step > other.step else "not reproduced"))
    return out


def _mi_weaker(tables, claim: Claim) -> list[Measured]:
    target = claim.params["target"]
    digits = [d for d in ("digit0", "digit1", "digit2") if d != target]
    out = []
    for label, curve in _mi_curves(tables, claim):
        mine = _peak(curve, target).mi_nats
        others = {d: _peak(curve, d).mi_nats for d in digits}
        text = f"{target} peak {mine:.3f} nats; " + ", ".join(f"{d} {v:.3f}" for d, v in others.items())
        out.append(Measured(label, float(mine), text,
                            "reproduced" if all(mine < v for v in others.values()) else "not reproduced"))
    return out


def _control_runs(tables, claim: Claim) -> list[tuple[str, pd.DataFrame]]:
    """The paper's selector: runs whose schedules set the handle, per setting and form."""
    from .control import with_interface

    rows = tables.get("avoiding_control")
    if rows is None:
        return []
    rows = with_interface(rows)
    rows = rows[(rows.method == claim.params["method"]) & (rows.search != "none") & (rows.interface == "handle")]
    out = []
    for label, setting in _avoiding_settings(rows, [claim.params["method"]]):
        for (search, slots, every, noise, n_fit), g in setting.groupby(FORM, sort=True):
            out.append((f"{label}, {search} {slots} x {every}, {fit_streams_text(int(n_fit))}"
                        + ("" if noise == "stream" else f", source noise {noise}"), g))
    return out


def _control_breadth(tables, claim: Claim) -> list[Measured]:
    from .control import REACHED

    n = int(claim.params["targets"])
    out = []
    for label, g in _control_runs(tables, claim):
        # held-out: scored on streams the schedule never saw; in-sample: on the fit streams it was chosen on
        # (the paper's fixed-start form)
        for form, column in (("held-out streams", "test_success"), ("in-sample, the fit streams", "fit_success")):
            values, seeds, units = [], [], []
            for seed, s in g.groupby("seed"):
                order = s.sort_values("free_success", ascending=False, kind="stable").iloc[:n]
                if len(order) < n or order[column].isna().any():  # too few targets, or the form not measured
                    continue
                values += list((order[column] >= REACHED).astype(float))
                seeds += [seed] * n
                units += list(range(n))
            if not values:
                continue
            values, seeds, units = np.array(values), np.array(seeds), np.array(units)
            lo, hi, _ = bootstrap_interval(values, seeds, units, f"scorecard/{claim.id}/{label}/{column}")
            per_seed = pd.Series(values).groupby(seeds).mean().to_numpy()
            out.append(Measured(f"{label} ({form})", values.mean(), _spread_text(per_seed, (lo, hi)),
                                value_verdict(claim.paper, (lo, hi), values.mean(), margin_of(claim),
                                              len(per_seed))))
    return out


def _control_free(tables, claim: Claim) -> list[Measured]:
    out = []
    for label, g in _control_runs(tables, claim):
        per_seed = g.groupby("seed").free_success.mean().to_numpy()
        targets = g.target.astype("category").cat.codes.to_numpy()
        lo, hi, _ = bootstrap_interval(g.free_success.to_numpy(float), g.seed.to_numpy(), targets,
                                       f"scorecard/{claim.id}/{label}")
        out.append(Measured(label, float(per_seed.mean()), _spread_text(per_seed, (lo, hi)),
                            value_verdict(claim.paper, (lo, hi), float(g.free_success.mean()), margin_of(claim),
                                          len(per_seed))))
    return out


def _interface_rows(rows: pd.DataFrame, method: str, interface: str, noise_space: str, atoms: int | None
                    ) -> pd.DataFrame:
    mine = rows[(rows.method == method) & (rows.interface == interface) & (rows.search != "none")]
    if interface != "handle":
        mine = mine[mine.noise_space == noise_space]
        if atoms is not None:
            mine = mine[mine.atoms == atoms]
    return mine


def _control_interface_difference(tables, claim: Claim) -> list[Measured]:
    """One interface's route control against another's at equal budget: per setting and form (the same search,
    schedule shape, source noise and fit streams on both sides), the difference in targets reached on held-out
    streams (two-level bootstrap over seeds and targets) or in the controllability gap (hierarchical bootstrap
    over seeds, targets and test streams, independent per side)."""
    from .control import REACHED, controllability_gap, form_text, with_interface

    rows = tables.get("avoiding_control")
    if rows is None:
        return []
    rows = with_interface(rows)
    p = claim.params
    atoms = p.get("atoms")
    out = []
    for label, setting in _avoiding_settings(rows, [p["method"], p["other"]]):
        a_all = _interface_rows(setting, p["method"], p["interface"], p.get("noise_space", ""), atoms)
        b_all = _interface_rows(setting, p["other"], p["other_interface"], p.get("other_noise_space", ""), atoms)
        for form, a in a_all.groupby(FORM, sort=True):
            b = b_all[b_all[FORM].eq(pd.Series(form, index=FORM)).all(axis=1)]
            if b.empty:
                continue
            where = f"{label}, {form_text(*form)}"
            purpose = f"scorecard/{claim.id}/{where}"
            if p["metric"] == "reached":
                a, b = (g.assign(reached=(g.test_success >= REACHED).astype(float),
                                 target_id=g.target.astype("category").cat.codes) for g in (a, b))
                diff, interval = _difference(a, b, "reached", "target_id", purpose)
                diff *= a.groupby("seed").size().mean()  # in targets, not as a share of them
                n = a.groupby("seed").size().mean()
                interval = (interval[0] * n, interval[1] * n)
                text = f"{diff:+.1f} targets [{interval[0]:+.1f}, {interval[1]:+.1f}] ({_sides(a, b)})"
                out.append(Measured(where, diff, text, direction_verdict(interval)))
                continue
            ga, gb = controllability_gap(a, f"{purpose}/a"), controllability_gap(b, f"{purpose}/b")
            if ga is None or gb is None:
                out.append(Measured(where, None, "—", "not measured: a table without per-stream outcomes"))
                continue
            diff = ga[0] - gb[0]
            reps_text = _gap_difference_interval(a, b, purpose)
            out.append(Measured(where, diff, _difference_text(diff, reps_text, _sides(a, b)),
                                direction_verdict(reps_text)))
    return out


def _gap_difference_interval(a: pd.DataFrame, b: pd.DataFrame, purpose: str) -> tuple[float, float]:
    from .control import controllability_gap_replicates

    reps = controllability_gap_replicates(a, f"{purpose}/a") - controllability_gap_replicates(b, f"{purpose}/b")
    lo, hi = np.percentile(reps, [2.5, 97.5])
    return float(lo), float(hi)


def _crossing(tables, claim: Claim) -> list[Measured]:
    per_seed = _crossing_per_seed(tables, claim.params["method"], claim.params["metric"])
    if per_seed is None:
        return []
    interval = seed_interval(per_seed)
    return [Measured("crossing diagnostic", float(per_seed.mean()), _spread_text(per_seed, interval),
                     value_verdict(claim.paper, interval, float(per_seed.mean()), margin_of(claim), len(per_seed),
                                   per_seed))]


def _crossing_difference(tables, claim: Claim) -> list[Measured]:
    a = _crossing_per_seed(tables, claim.params["method"], claim.params["metric"])
    b = _crossing_per_seed(tables, claim.params["other"], claim.params["metric"])
    if a is None or b is None:
        return []
    diff = float(a.mean() - b.mean())
    if len(a) < 2 or len(b) < 2:
        return [Measured("crossing diagnostic", diff, f"{diff:+.3f} (one seed)", "inconclusive (one seed)")]
    from scipy.stats import t

    se = math.sqrt(a.var(ddof=1) / len(a) + b.var(ddof=1) / len(b))
    half = t.ppf(0.975, len(a) + len(b) - 2) * se
    return [_direction(claim, "crossing diagnostic", diff, (diff - half, diff + half),
                       f"{len(a)} / {len(b)} seeds")]


def _crossing_per_seed(tables, method: str, metric: str) -> np.ndarray | None:
    from tasks.crossing import crossing_metrics

    samples = tables.get("crossing_samples")
    if samples is None or not (samples.method == method).any():
        return None
    return np.array([crossing_metrics(g)[metric] for _, g in samples[samples.method == method].groupby("seed")])


def _same_value(a: str, b: str) -> bool:
    try:
        return float(a) == float(b)
    except ValueError:
        return a == b


def _sensitivity_points(tables, claim: Claim) -> dict[str, dict[str, pd.DataFrame]]:
    """{base preset: {value of the claim's key: the method's D3IL episodes there}}: the one-change presets
    `slfm sweep --vary` makes ("cpu + loss.alpha=0") at their values, and the base preset's own rows at its."""
    from .sensitivity import one_change_points

    episodes = tables.get("avoiding_episodes")
    if episodes is None:
        return {}
    rows = _released_geometry(episodes)
    rows = rows[(rows.backend == "d3il") & (rows.method == claim.params["method"])]
    return {base: {value: rows[rows.preset == preset] for value, preset in values}
            for (base, key), values in one_change_points(rows.preset.unique()).items()
            if key == claim.params["key"]}


def _values(claim: Claim, name: str) -> list[str]:
    given = claim.params[name]
    return [str(v) for v in (given if isinstance(given, list) else [given])]


def _find(points: dict[str, pd.DataFrame], value: str) -> tuple[str, pd.DataFrame] | None:
    return next(((v, g) for v, g in points.items() if _same_value(v, value)), None)


def _paired(a: pd.DataFrame, b: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame] | None:
    """Both sides on the seeds they share (a point run on seed 0 only is compared with the base's seed 0, so the
    contrast is the setting's, not the seeds'); None when they share none."""
    common = sorted(set(a.seed) & set(b.seed))
    return (a[a.seed.isin(common)], b[b.seed.isin(common)]) if common else None


def _sensitivity_difference(tables, claim: Claim) -> list[Measured]:
    """The paper's direction between two values of one key (success at `higher` above success at `lower`),
    every other setting at its base preset; one row per pair of values measured."""
    key, out = claim.params["key"], []
    for base, points in _sensitivity_points(tables, claim).items():
        for high in _values(claim, "higher"):
            for low in _values(claim, "lower"):
                a, b = _find(points, high), _find(points, low)
                sides = None if a is None or b is None else _paired(a[1], b[1])
                if sides is None:
                    continue
                label = f"D3IL Panda, preset `{base}`, `{key}` {a[0]} vs {b[0]}"
                diff, interval = _difference(*sides, "success", "episode", f"scorecard/{claim.id}/{label}")
                out.append(_direction(claim, label, diff, interval, _sides(*sides)))
    return out


def viable_verdict(interval: tuple[float, float]) -> str:
    """A setting 'remains viable' when its success is not below the base preset's: the interval of the
    difference reaches 0 or above."""
    return "reproduced (not below the base)" if interval[1] >= 0 else "lower than the base"


def _sensitivity_viable(tables, claim: Claim) -> list[Measured]:
    from .sensitivity import base_value

    key, out = claim.params["key"], []
    for base, points in _sensitivity_points(tables, claim).items():
        reference = _find(points, base_value(base, key))
        for value in _values(claim, "values"):
            point = _find(points, value)
            sides = None if point is None or reference is None else _paired(point[1], reference[1])
            if sides is None:
                continue
            label = f"D3IL Panda, preset `{base}`, `{key}` {point[0]} vs {reference[0]} (base)"
            diff, interval = _difference(*sides, "success", "episode", f"scorecard/{claim.id}/{label}")
            out.append(Measured(label, diff, _difference_text(diff, interval, _sides(*sides)),
                                viable_verdict(interval)))
    return out


def _kitchen_completion_difference(tables, claim: Claim) -> list[Measured]:
    """Completed subtasks (of 7, 500-step rollouts) of the claim's method minus the other's, per recipe, on rows
    trained on a D4RL Kitchen dataset only: a scripted or test-recorded dataset is no measurement of the paper."""
    from tasks.kitchen_data import D4RL_DATASETS

    episodes = tables.get("kitchen_episodes")
    if episodes is None or "data_source" not in episodes.columns:
        return []
    method, other = claim.params["method"], claim.params["other"]
    dataset = episodes.data_variant.map(lambda v: D4RL_DATASETS.get(v, v))
    d4rl = episodes[(episodes.data_source == "real") & dataset.isin(D4RL_DATASETS.values())]
    out = []
    for (variant, recipe), g in d4rl.groupby(["data_variant", "recipe"], sort=True):
        a, b = g[g.method == method], g[g.method == other]
        if a.empty or b.empty:
            continue
        label = f"Kitchen `{variant}`, recipe `{recipe}`"
        diff, interval = _difference(a, b, "completed", "episode", f"scorecard/{claim.id}/{label}")
        out.append(_direction(claim, label, diff, interval, _sides(a, b)))
    return out


def _not_run(tables, claim: Claim) -> list[Measured]:
    return []


MEASURES = {
    "avoiding_success": _success, "avoiding_entropy": _entropy, "avoiding_success_difference": _success_difference,
    "pusht_coverage": _coverage, "pusht_coverage_difference": _coverage_difference,
    "best_difference": _best_difference,
    "intervention": _intervention, "intervention_difference": _intervention_difference,
    "mi_peak_before_level": _mi_before_level, "mi_peak_later": _mi_later, "mi_peak_weaker": _mi_weaker,
    "control_breadth": _control_breadth, "control_free": _control_free,
    "control_interface_difference": _control_interface_difference,
    "crossing": _crossing, "crossing_difference": _crossing_difference,
    "sensitivity_difference": _sensitivity_difference, "sensitivity_viable": _sensitivity_viable,
    "kitchen_completion_difference": _kitchen_completion_difference,
    "not_run": _not_run,
}
DIRECTION_MEASURES = {"avoiding_success_difference", "pusht_coverage_difference", "intervention_difference",
                      "crossing_difference", "sensitivity_difference", "control_interface_difference",
                      "best_difference", "kitchen_completion_difference"}
OTHER_PRESET_MEASURES = {"avoiding_success_difference", "intervention_difference"}
# Why a measure found nothing, where every claim it scores fails for the same reason (a claim's own wins).
UNMEASURED_REASONS = dict.fromkeys(("sensitivity_difference", "sensitivity_viable"),
                                   "these tables hold no `slfm sweep --vary` point of this key beside its base")
NEEDS_PAPER = {"avoiding_success", "avoiding_entropy", "pusht_coverage", "intervention", "control_breadth",
               "control_free", "crossing"}


def score(tables: dict[str, pd.DataFrame], claims: list[Claim]) -> pd.DataFrame:
    """One row per (claim, setting); a claim measured nowhere gets one 'not measured' row with its reason."""
    rows = []
    for claim in claims:
        measured = MEASURES[claim.measure](tables, claim)
        if not measured:
            reason = (claim.params.get("reason") or UNMEASURED_REASONS.get(claim.measure)
                      or "no table of this run measures it")
            measured = [Measured("—", None, "—", f"not measured: {reason}")]
        for m in measured:
            rows.append({"claim": claim.id, "statement": claim.statement, "where": claim.where,
                         "paper": claim.paper, "extends": claim.extends, "setting": m.setting, "ours": m.text,
                         "verdict": m.verdict})
    return pd.DataFrame(rows, columns=["claim", "statement", "where", "paper", "extends", "setting", "ours",
                                       "verdict"])


def _table(rows: pd.DataFrame) -> list[str]:
    lines = ["| Claim | Where | Paper | Setting | Ours | Verdict |", "|---|---|---|---|---|---|"]
    for r in rows.itertuples():
        paper = "—" if r.paper is None or (isinstance(r.paper, float) and math.isnan(r.paper)) else f"{r.paper:.3f}"
        cells = (r.statement, r.where, paper, r.setting, r.ours, r.verdict)
        lines.append("| " + " | ".join(str(c).replace("|", "\\|") for c in cells) + " |")  # a '|' ends a cell
    return lines


def _counts(rows: pd.DataFrame) -> str:
    counts = rows.verdict.str.split(r" \(|:", regex=True).str[0].value_counts()  # the verdict, no reason
    return ", ".join(f"{n} {v}" for v, n in counts.items())


def _extension_part(rows: pd.DataFrame, level: str) -> list[str]:
    """The extensions' table: the paper's contrasts applied to methods the paper did not run."""
    if rows.empty:
        return []
    return [f"{level} Beyond the paper: its contrasts against other methods", "",
            "Not claims of the paper and not counted above: each row applies one of the paper's contrasts (named "
            "under Where) to a method the paper did not run, or to a latent it did not steer (the source noise "
            "beside the handle), scored by the same rules "
            f"({len(rows)} row{'s' if len(rows) != 1 else ''}: {_counts(rows)}).", "", *_table(rows)]


def scorecard_section(tables: dict[str, pd.DataFrame], out: Path) -> str:
    """The section of the main report (measured claims only) and `reproduction.md` (every claim)."""
    rows = score(tables, load_claims())
    is_paper = rows.extends.isna()
    not_measured = rows.verdict.str.startswith("not measured")
    measured = rows[is_paper & ~not_measured]
    if measured.empty:
        return ""
    intro = ["Each claim of the paper the harness measures, the paper's number beside ours (mean ± s.d. over seeds, "
             "95% interval in brackets: two-level bootstrap for rates, t over seeds for route entropy and the "
             "crossing metrics) and the verdict the numbers give (a value: reproduced when our whole interval lies "
             f"within the equivalence margin of the paper's number, +-{DEFAULT_MARGIN:g} for rates and entropy and "
             f"+-{METRIC_MARGINS['future_sep_m']:g} m for the future separation; consistent (underpowered) when it "
             "holds the paper's number but is wider than the margin; else higher / lower; a direction claim: "
             "reproduced / direction reversed / inconclusive). "
             f"Measured here: {len(measured)} rows ({_counts(measured)}); "
             f"{rows[is_paper & not_measured].claim.nunique()} claims not measured "
             "(listed with their reasons in `reproduction.md`)."]
    file_part = _extension_part(rows[~is_paper], "##")
    text = "\n".join(["# Reproduction scorecard", "", *intro, "", *_table(rows[is_paper]),
                      *([""] + file_part if file_part else [])]) + "\n"
    write_text(out / "reproduction.md", text)
    report_part = _extension_part(rows[~is_paper & ~not_measured], "###")
    return "\n".join(["## Reproduction scorecard", "", *intro, "", *_table(measured),
                      *([""] + report_part if report_part else [])])
