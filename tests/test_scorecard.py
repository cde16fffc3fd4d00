"""The reproduction scorecard: claims are data, verdicts follow from planted numbers."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from slfm_cli.core.tables import TableError
from slfm_cli.report.scorecard import (
    MEASURES,
    Claim,
    direction_verdict,
    load_claims,
    score,
    scorecard_section,
    value_verdict,
)

LABELLED = {"backend": "d3il", "l3_radius": 0.025, "preset": "cpu"}


def episodes(method: str, rate: float, seeds=(0, 1, 2), n: int = 200, routes=("000", "111")) -> pd.DataFrame:
    parts = []
    for seed in seeds:
        ok = np.arange(n) < round(rate * n)
        route = [routes[i % len(routes)] for i in range(n)]
        parts.append(pd.DataFrame({"method": method, "seed": seed, "episode": np.arange(n), "success": ok,
                                   "collision": ~ok, "steps": 80, "route": route}))
    return pd.concat(parts, ignore_index=True).assign(**LABELLED)


def claim(measure: str, paper=None, **params) -> Claim:
    return Claim(f"test/{measure}", "a planted claim", "nowhere", measure, paper, params)


def verdicts(tables, c: Claim) -> list[str]:
    return score(tables, [c]).verdict.tolist()


def test_the_claims_file_covers_the_papers_tables_and_loads_cleanly():
    claims = load_claims()
    ids = {c.id for c in claims}
    assert len(ids) == len(claims)
    assert all(c.measure in MEASURES for c in claims)
    for method in ("slfm", "slfm-nolift", "fm", "cpd", "mm-fm", "modal-coupling"):  # the Avoiding table's cells
        assert {f"avoiding/success/{method}", f"avoiding/entropy/{method}"} <= ids
    for method in ("slfm", "fm", "cpd", "mm-fm", "modal-coupling", "z-field"):  # the PushT column
        assert f"pusht/coverage/{method}" in ids
    for cell in ("future_sep_m", "route_changed", "both_success", "both_success_route_change"):
        assert {f"intervene/slfm/change_handle/{cell}", f"intervene/fm/noise_resample/{cell}",
                f"intervene/z-field/change_z/{cell}"} <= ids
    assert {"control/breadth10", "control/breadth15", "control/breadth24", "mi/digit0-before-obstacle1",
            "mi/digit1-later", "mi/digit2-weaker", "mi/success-small", "crossing/composite/slfm"} <= ids


PAPER_CLAIM = '[[claim]]\nid = "p"\nstatement = "s"\nwhere = "w"\nmeasure = "not_run"\n'
EXTENSION = ('[[claim]]\nid = "e"\nstatement = "s"\nwhere = "w"\nmeasure = "avoiding_success_difference"\n'
             'extends = "p"\nmethod = "slfm"\nother = "dp"\n{extra}')


@pytest.mark.parametrize(("text", "needle"), [
    ('[[claim]]\nid = "a"\nstatement = "s"\nwhere = "w"\nmeasure = "nope"\n', "unknown measure 'nope'"),
    ('[[claim]]\nid = "a"\nstatement = "s"\nwhere = "w"\nmeasure = "avoiding_success"\nmethod = "fm"\n',
     "needs the paper's number"),
    ('[[claim]]\nid = "a"\nstatement = "s"\nwhere = "w"\nmeasure = "not_run"\n' * 2, "appears twice"),
    ('[[claim]]\nstatement = "s"\n', "lacks 'id'"),
    ("claim = [", "cannot read the claims file"),
    (PAPER_CLAIM + EXTENSION.format(extra='paper = 0.1\n'), "drop its `paper`"),
    (PAPER_CLAIM + EXTENSION.format(extra='').replace('"p"', '"q"'), "'q', which is not a paper claim"),
    (PAPER_CLAIM + EXTENSION.format(extra='').replace("avoiding_success_difference", "avoiding_success"),
     "an extension compares two methods"),
    (PAPER_CLAIM + EXTENSION.format(extra='other_preset = "cpu"\n').replace("avoiding_success_difference",
                                                                            "pusht_coverage_difference"),
     "names `other_preset`, which only the Avoiding contrasts"),
])
def test_a_bad_claims_file_is_one_error(tmp_path, text, needle):
    path = tmp_path / "claims.toml"
    path.write_text(text)
    with pytest.raises(TableError, match=needle):
        load_claims(path)


def test_value_verdict_rules():
    assert value_verdict(0.8, (0.75, 0.85), 0.8) == "reproduced"
    assert value_verdict(0.7, (0.75, 0.85), 0.8) == "higher"
    assert value_verdict(0.9, (0.75, 0.85), 0.8) == "lower"
    assert value_verdict(0.9, None, 0.8) == "lower (no interval: one seed)"
    assert direction_verdict((0.01, 0.2)) == "reproduced"
    assert direction_verdict((-0.2, -0.01)) == "direction reversed"
    assert direction_verdict((-0.1, 0.1)) == "inconclusive (interval covers 0)"


@pytest.mark.parametrize(("rate", "verdict"), [(0.825, "reproduced"), (0.95, "higher"), (0.5, "lower")])
def test_success_claims_on_planted_episodes(rate, verdict):
    tables = {"avoiding_episodes": episodes("slfm", rate)}
    rows = score(tables, [claim("avoiding_success", 0.825, method="slfm")])
    assert rows.verdict.tolist() == [verdict]
    assert rows.setting.iloc[0] == "D3IL Panda, preset `cpu`" and "(3 seeds)" in rows.ours.iloc[0]


def test_each_setting_is_its_own_row_and_the_paper_preset_comes_first():
    tables = {"avoiding_episodes": pd.concat([episodes("slfm", 0.825), episodes("slfm", 0.95, seeds=(0,)).assign(
        preset="paper")])}
    rows = score(tables, [claim("avoiding_success", 0.825, method="slfm")])
    assert rows.setting.tolist() == ["D3IL Panda, preset `paper`", "D3IL Panda, preset `cpu`"]
    assert rows.verdict.tolist() == ["higher", "reproduced"]


def test_entropy_with_one_seed_has_no_interval():
    tables = {"avoiding_episodes": episodes("fm", 1.0, seeds=(0,))}  # two routes, equal: entropy ln 2 / ln 24
    rows = score(tables, [claim("avoiding_entropy", 0.9, method="fm")])
    assert rows.verdict.tolist() == ["lower (no interval: one seed)"]
    assert rows.ours.iloc[0].startswith(f"{np.log(2) / np.log(24):.3f} (1 seed)")


@pytest.mark.parametrize(("a", "b", "verdict"), [(0.9, 0.6, "reproduced"), (0.6, 0.9, "direction reversed"),
                                                 (0.8, 0.8, "inconclusive (interval covers 0)")])
def test_direction_claims(a, b, verdict):
    tables = {"avoiding_episodes": pd.concat([episodes("slfm", a), episodes("fm", b)])}
    assert verdicts(tables, claim("avoiding_success_difference", 0.027, method="slfm", other="fm")) == [verdict]


def pairs(method: str, kind: str, changed: float, threshold: float, rule: str = "band", step: int = 0):
    n = 40
    rows = [{"method": method, "seed": seed, "state_id": s, "decision_rule": rule, "decision_depth": np.nan,
             "decision_step": step, "intervention": kind, "handle_a": 0, "handle_b": 1, "route_a": "000",
             "route_b": "012" if s < changed * n else "000", "success_a": True, "success_b": True,
             "future_sep_m": 0.1, "entropy_threshold": threshold, "min_prefix_calls": 0, "window": 5}
            for seed in (0, 1) for s in range(n)]
    return pd.DataFrame(rows).assign(**LABELLED)


def test_intervention_cells_and_their_guarded_contrast():
    mine = pairs("slfm", "change_handle", 0.9, 0.5, step=4)
    fm = pairs("fm", "noise_resample", 0.5, 0.5)
    tables = {"avoiding_interventions": pd.concat([mine, fm])}
    cell = score(tables, [claim("intervention", 0.9, method="slfm", intervention="change_handle",
                                metric="route_changed")])
    # the cell names where its own method decided, not a median pooled with FM's start-state decisions
    assert cell.verdict.iloc[0].startswith("consistent (underpowered")  # 40 states: wider than the margin
    assert "rule `band` (median decision step 4)" in cell.setting.iloc[0]
    contrast = claim("intervention_difference", 0.144, method="slfm", intervention="change_handle", other="fm",
                     other_intervention="noise_resample", metric="route_changed")
    assert verdicts(tables, contrast)[0].startswith("not comparable: rule definitions differ")
    same_rule = {"avoiding_interventions": pd.concat([pairs("slfm", "change_handle", 0.9, 0.0), fm])}
    assert verdicts(same_rule, contrast) == ["reproduced"]
    assert score(same_rule, [contrast]).setting.iloc[0].endswith("rule `band` (median decision steps 0 / 0)")


def test_mi_claims_read_peaks_and_the_level_step():
    curve = []
    for target, peak_step, peak in (("digit0", 8, 0.4), ("digit1", 26, 0.41), ("digit2", 50, 0.3),
                                    ("success", 30, 0.02)):
        for step in range(0, 76, 2):
            curve.append({"method": "slfm", **LABELLED, "step": step, "target": target,
                          "mi_nats": peak if step == peak_step else 0.01})
    eps = episodes("slfm", 1.0, seeds=(0,), n=4)
    entering_l1 = -0.1 - 0.03  # the level-1 band's lower edge, reached at step 15
    steps = pd.DataFrame([{"method": "slfm", "seed": 0, "episode": e, "step": t, "x": 0.5,
                           "y": entering_l1 + 0.01 * (t - 15)} for e in range(4) for t in range(1, 40)]
                         ).assign(**LABELLED)
    tables = {"mi": pd.DataFrame(curve), "avoiding_episodes": eps, "avoiding_steps": steps}
    before = score(tables, [claim("mi_peak_before_level", method="slfm", target="digit0", level=1)])
    assert before.verdict.tolist() == ["reproduced"] and "level 1 reached at step 15" in before.ours.iloc[0]
    assert verdicts(tables, claim("mi_peak_later", method="slfm", target="digit1", other_target="digit0")) == [
        "reproduced"]
    assert verdicts(tables, claim("mi_peak_later", method="slfm", target="digit0", other_target="digit1")) == [
        "not reproduced"]
    assert verdicts(tables, claim("mi_peak_weaker", method="slfm", target="digit2")) == ["reproduced"]
    assert verdicts(tables, claim("mi_peak_weaker", method="slfm", target="digit1")) == ["not reproduced"]


def test_control_breadth_counts_targets_reached_on_held_out_streams_and_in_sample():
    routes = [f"{a}{b}{c}" for a in "01" for b in "012" for c in "0123"]
    rows = pd.DataFrame({"method": "slfm", "seed": 0, "target": routes, "search": "exhaustive", "slots": 4,
                         "every": 5, "source_noise": "stream", "fit_episodes": 1,
                         "free_success": np.linspace(0.5, 0.0, 24), "fit_success": 1.0,
                         "test_success": [1.0] * 12 + [0.0] * 12}).assign(**LABELLED)
    tables = {"avoiding_control": rows}
    ten = score(tables, [claim("control_breadth", 1.0, method="slfm", targets=10)])
    assert ten.verdict.tolist() == ["reproduced", "reproduced"]  # the 10 most frequent targets are all reached
    all24 = score(tables, [claim("control_breadth", 0.917, method="slfm", targets=24)])
    held_out, in_sample = all24.itertuples()
    assert held_out.verdict == "lower" and held_out.ours.startswith("0.500") and "held-out" in held_out.setting
    assert in_sample.ours.startswith("1.000") and "in-sample" in in_sample.setting
    assert "1 fit stream (" in in_sample.setting
    # another fit set or source-noise form is its own row, never pooled with this one
    zero = rows.assign(source_noise="zero", fit_episodes=16, test_success=1.0)
    both = score({"avoiding_control": pd.concat([rows, zero])}, [claim("control_breadth", 0.917, method="slfm",
                                                                      targets=24)])
    assert len(both) == 4 and both.setting.str.contains("source noise zero").sum() == 2
    # a form the table does not measure (fit_success missing) gets no in-sample row, never a 0
    unmeasured = score({"avoiding_control": rows.assign(fit_success=np.nan)},
                       [claim("control_breadth", 0.917, method="slfm", targets=24)])
    assert len(unmeasured) == 1 and "held-out" in unmeasured.setting.iloc[0]


def test_not_measured_rows_say_why():
    rows = score({}, [claim("not_run", reason="not a task here"), claim("avoiding_success", 0.8, method="slfm"),
                      claim("sensitivity_viable", method="slfm", key="loss.beta", values=["3"]),
                      claim("sensitivity_viable", method="slfm", key="loss.beta", values=["3"], reason="own")])
    assert rows.verdict.tolist() == ["not measured: not a task here",
                                     "not measured: no table of this run measures it",
                                     "not measured: these tables hold no `slfm sweep --vary` point of this key "
                                     "beside its base",
                                     "not measured: own"]  # a claim's own reason wins over its measure's


def test_the_section_lists_measured_claims_and_the_file_every_claim(tmp_path):
    tables = {"avoiding_episodes": episodes("slfm", 0.825)}
    text = scorecard_section(tables, tmp_path)
    assert text.startswith("## Reproduction scorecard") and "SL-FM success on Avoiding" in text
    assert "Measured here: 2 rows (1 reproduced, 1 lower)" in text  # success 0.825; entropy ln 2 / ln 24
    assert "not measured" not in text.split("\n", 4)[-1].replace("claims not measured", "")
    whole = (tmp_path / "reproduction.md").read_text()
    assert "BeT" in whole and "not measured: D3IL Aligning is not a task of this harness" in whole
    header = "| Claim | Where | Paper | Setting | Ours | Verdict |"
    assert len([line for line in whole.splitlines() if line.startswith("| ") and line != header]) == len(
        score(tables, load_claims()))
    assert scorecard_section({}, tmp_path / "none") == "" and not (tmp_path / "none").exists()


def test_extensions_are_scored_apart_from_the_papers_claims(tmp_path):
    """A contrast applied to Diffusion Policy gets its verdict by the same rules, in its own table and count."""
    tables = {"avoiding_episodes": pd.concat([episodes("slfm", 0.825), episodes("dp", 0.4)])}
    claims = load_claims()
    ext = next(c for c in claims if c.id == "ext/avoiding/order/slfm-dp")
    assert ext.extends == "avoiding/order/slfm-fm" and ext.paper is None
    assert verdicts(tables, ext) == ["reproduced"]
    text = scorecard_section(tables, tmp_path)
    paper_part, ext_part = text.split("### Beyond the paper")
    assert "Measured here: 2 rows (1 reproduced, 1 lower)" in paper_part  # the extension is not counted
    assert "Diffusion Policy" not in paper_part
    assert "(1 row: 1 reproduced)" in ext_part and "SL-FM succeeds more often than Diffusion Policy" in ext_part
    assert "## Beyond the paper" in (tmp_path / "reproduction.md").read_text()


def test_a_difference_names_the_cpu_kinds_when_its_sides_differ():
    a = episodes("slfm", 0.9).assign(cpu_kind="AMD EPYC (AVX2)")
    b = episodes("fm", 0.6).assign(cpu_kind="Intel Xeon (AVX512)")
    c = claim("avoiding_success_difference", 0.027, method="slfm", other="fm")
    rows = score({"avoiding_episodes": pd.concat([a, b])}, [c])
    assert len(rows) == 1  # no kind trained both sides: no one-kind row
    assert rows.ours.iloc[0].endswith("(3 / 3 seeds; trained on AMD EPYC (AVX2) / Intel Xeon (AVX512))")
    same = score({"avoiding_episodes": pd.concat([a, b.assign(cpu_kind="AMD EPYC (AVX2)")])}, [c]).ours.iloc[0]
    assert same.endswith("(3 / 3 seeds)")


def test_a_contrast_of_seeds_trained_on_two_kinds_is_also_read_within_each_kind():
    kinds = {0: "AMD EPYC (AVX2)", 1: "AMD EPYC (AVX2)", 2: "Intel Xeon (AVX512)"}
    a = episodes("slfm", 0.9).assign(cpu_kind=lambda d: d.seed.map(kinds))
    b = episodes("fm", 0.6).assign(cpu_kind=lambda d: d.seed.map(kinds))
    rows = score({"avoiding_episodes": pd.concat([a, b])},
                 [claim("avoiding_success_difference", 0.027, method="slfm", other="fm")])
    assert rows.setting.tolist() == ["D3IL Panda, preset `cpu`",
                                     "D3IL Panda, preset `cpu`; trained on AMD EPYC (AVX2) only",
                                     "D3IL Panda, preset `cpu`; trained on Intel Xeon (AVX512) only"]
    assert rows.ours.iloc[1].endswith("(2 / 2 seeds)") and rows.ours.iloc[2].endswith("(1 / 1 seeds)")


@pytest.mark.parametrize(("lo", "hi", "verdict"), [
    (0.776, 0.874, "reproduced"),  # the whole interval within +-0.05 of 0.825 (its edges included)
    (0.775, 0.875, "reproduced"),
    (0.83, 0.87, "reproduced"),  # within the margin, though it misses the paper's number
    (0.70, 0.90, "consistent (underpowered"),  # holds 0.825, wider than the margin
    (0.876, 0.95, "higher"),  # misses it above, beyond the margin
    (0.70, 0.82, "lower")])
def test_the_equivalence_rule_at_the_margins_edges(lo, hi, verdict):
    from slfm_cli.report.scorecard import value_verdict

    got = value_verdict(0.825, (lo, hi), (lo + hi) / 2, 0.05, 3)
    assert got.startswith(verdict), got


def test_an_underpowered_verdict_says_how_many_seeds_would_decide_it():
    from slfm_cli.report.scorecard import seeds_needed, value_verdict

    # a bootstrap interval of half-width 0.1 around the paper's number: 0.05 needs four times the seeds
    assert seeds_needed(3, (0.725, 0.925), 0.825, 0.825, 0.05) == 12
    assert "about 12 seeds would decide it" in value_verdict(0.825, (0.725, 0.925), 0.825, 0.05, 3)
    # a t-interval over seeds: t(n-1) s / sqrt(n) <= 0.05 at s = 0.1 first holds at n = 18
    per_seed = np.array([0.725, 0.825, 0.925])
    assert seeds_needed(3, (0.577, 1.073), 0.825, 0.825, 0.05, per_seed) == 18


def test_an_interval_that_holds_the_number_asks_for_more_seeds_than_it_has():
    """A skewed one-seed bootstrap interval [0.625, 0.938] around 0.812 holds the paper's 0.639 at its edge; its
    half-width alone would call one seed enough."""
    from slfm_cli.report.scorecard import seeds_needed, value_verdict

    assert seeds_needed(1, (0.625, 0.938), 0.812, 0.639, 0.05) == 2
    assert "about 2 seeds would decide it" in value_verdict(0.639, (0.625, 0.938), 0.812, 0.05, 1)


def test_other_preset_reads_the_other_side_at_its_own_training_length():
    """`dp` at 3000 epochs against SL-FM at the preset's 1000: the label says so, the rows are those two."""
    longer = "cpu + train.epochs=3000"
    tables = {"avoiding_episodes": pd.concat([episodes("slfm", 0.8), episodes("dp", 0.4),
                                              episodes("dp", 0.95, seeds=(0, 1)).assign(preset=longer)])}
    same = claim("avoiding_success_difference", method="slfm", other="dp")
    own = claim("avoiding_success_difference", method="slfm", other="dp", other_preset=longer)
    assert verdicts(tables, same) == ["reproduced"]
    rows = score(tables, [own])
    assert rows.setting.tolist() == [f"D3IL Panda, preset `cpu`; `dp` at preset `{longer}`"]
    assert rows.verdict.tolist() == ["direction reversed"] and rows.ours.iloc[0].startswith("-0.150")
    assert "(3 / 2 seeds)" in rows.ours.iloc[0]
    assert verdicts({"avoiding_episodes": episodes("slfm", 0.8)}, own)[0].startswith("not measured")
    # SL-FM's other preset is another recipe, not this one trained shorter: no row for it
    with_paper = pd.concat([tables["avoiding_episodes"], episodes("slfm", 0.9).assign(preset="paper")])
    assert score({"avoiding_episodes": with_paper}, [own]).setting.tolist() == rows.setting.tolist()
    handle = pairs("slfm", "change_handle", 0.9, 0.0, rule="depth>=-0.15", step=12)
    noise = pairs("dp", "noise_resample", 0.5, 0.0, rule="depth>=-0.15", step=14).assign(preset=longer)
    contrast = claim("intervention_difference", method="slfm", intervention="change_handle", other="dp",
                     other_intervention="noise_resample", metric="route_changed", other_preset=longer)
    rows = score({"avoiding_interventions": pd.concat([handle, noise])}, [contrast])
    assert rows.verdict.tolist() == ["reproduced"] and rows.ours.iloc[0].startswith("+0.400")
    assert rows.setting.iloc[0] == (f"D3IL Panda, preset `cpu`; `dp` at preset `{longer}`, rule `depth>=-0.15` "
                                    "(median decision steps 12 / 14)")


def _point(rate: float, preset: str, seeds=(0,)) -> pd.DataFrame:
    return episodes("slfm", rate, seeds=seeds).assign(preset=preset)


def test_sensitivity_difference_compares_two_values_of_one_key_on_the_seeds_they_share():
    base = _point(0.85, "cpu", seeds=(0, 1, 2))
    floors = [_point(0.60, "cpu + loss.alpha=0"), _point(0.90, "cpu + loss.alpha=0.1")]
    tables = {"avoiding_episodes": pd.concat([base, *floors], ignore_index=True)}
    rows = score(tables, [claim("sensitivity_difference", method="slfm", key="loss.alpha", higher=["0.1", "0.25"],
                                lower="0")])
    assert rows.setting.tolist() == ["D3IL Panda, preset `cpu`, `loss.alpha` 0.1 vs 0",
                                     "D3IL Panda, preset `cpu`, `loss.alpha` 0.25 vs 0"]
    assert (rows.verdict == "reproduced").all()
    assert rows.ours.iloc[0].startswith("+0.300") and "(1 / 1 seeds)" in rows.ours.iloc[1]  # base: seed 0 only
    # the point below the base reverses the direction; another key's points are not read
    lift = pd.concat([base, _point(0.95, "cpu + model.lift_scale=3"), _point(0.2, "cpu + loss.alpha=3")])
    lift_rows = score({"avoiding_episodes": lift}, [claim("sensitivity_difference", method="slfm",
                                                          key="model.lift_scale", higher="1", lower=["0.3", "3"])])
    assert lift_rows.verdict.tolist() == ["direction reversed"] and "1.0 vs 3" in lift_rows.setting.iloc[0]
    # a point whose seeds the base lacks is not compared
    alone = pd.concat([_point(0.85, "cpu", seeds=(1,)), _point(0.3, "cpu + loss.alpha=0")])
    assert verdicts({"avoiding_episodes": alone}, claim("sensitivity_difference", method="slfm", key="loss.alpha",
                                                        higher="0.25", lower="0"))[0].startswith("not measured")


def test_sensitivity_viable_is_not_below_the_base():
    base = _point(0.85, "cpu", seeds=(0, 1, 2))
    tables = {"avoiding_episodes": pd.concat([base, _point(0.84, "cpu + loss.beta=0.03"),
                                              _point(0.40, "cpu + loss.beta=3")], ignore_index=True)}
    rows = score(tables, [claim("sensitivity_viable", method="slfm", key="loss.beta", values=["0.03", "3"])])
    assert rows.verdict.tolist() == ["reproduced (not below the base)", "lower than the base"]
    assert rows.setting.iloc[0] == "D3IL Panda, preset `cpu`, `loss.beta` 0.03 vs 0.3 (base)"


def _control_run(method: str, interface: str, hits: float, seeds=(0, 1), noise_space="", atoms=0) -> pd.DataFrame:
    """24 targets per seed; the chosen schedules reach every target on a share `hits` of the 32 test streams,
    free sampling on none."""
    routes = [f"{a}{b}{c}" for a in "01" for b in "012" for c in "0123"]
    n_hit = round(hits * 32)
    rows = [{"method": method, "seed": s, "target": t, "search": "exhaustive", "slots": 4, "every": 5,
             "source_noise": "stream", "fit_episodes": 16, "interface": interface, "noise_space": noise_space,
             "atoms": atoms, "fit_success": hits, "test_success": n_hit / 32, "free_success": 0.0,
             "test_hits": [i < n_hit for i in range(32)], "free_hits": [False] * 32}
            for s in seeds for t in routes]
    return pd.DataFrame(rows).assign(**LABELLED)


def test_interface_contrasts_read_one_form_on_both_sides():
    handle = _control_run("slfm", "handle", 0.75)
    noise = _control_run("fm", "noise", 0.25, noise_space="codebook", atoms=4)
    tables = {"avoiding_control": pd.concat([handle, noise], ignore_index=True)}
    params = dict(method="slfm", interface="handle", other="fm", other_interface="noise", other_noise_space="codebook",
                  atoms=4)
    reached = score(tables, [claim("control_interface_difference", metric="reached", **params)])
    assert reached.verdict.tolist() == ["reproduced"] and reached.ours.iloc[0].startswith("+24.0 targets")
    gap = score(tables, [claim("control_interface_difference", metric="gap", **params)])
    assert gap.verdict.tolist() == ["reproduced"] and gap.ours.iloc[0].startswith("+0.500")
    assert "held out (16 fit streams)" in gap.setting.iloc[0]
    # the rival reaching as much: inconclusive (equal), never reproduced
    even = {"avoiding_control": pd.concat([handle, noise.assign(test_success=0.75, fit_success=0.75,
                                                                test_hits=handle.test_hits)], ignore_index=True)}
    assert score(even, [claim("control_interface_difference", metric="gap", **params)]).verdict.iloc[0].startswith(
        "inconclusive")
    # another form on one side only: nothing to compare
    other_form = {"avoiding_control": pd.concat([handle, noise.assign(fit_episodes=1)], ignore_index=True)}
    assert score(other_form, [claim("control_interface_difference", metric="reached", **params)]
                 ).verdict.iloc[0].startswith("not measured")
    # the paper's breadth claim reads the handle's runs only
    breadth = score(tables, [claim("control_breadth", 0.917, method="slfm", targets=24)])
    assert len(breadth) == 2 and breadth.ours.iloc[0].startswith("1.000")
    fm_breadth = score(tables, [claim("control_breadth", 0.917, method="fm", targets=24)])
    assert fm_breadth.verdict.iloc[0].startswith("not measured")


def depth_pairs(method: str, kind: str, open_changed: float, closed_changed: float, n: int = 40, n_open: int = 10):
    """Pairs at y >= -0.15: the first n_open states of each seed decided with the level-1 digit still open."""
    rows = []
    for seed in (0, 1):
        for s in range(n):
            is_open = s < n_open
            share = open_changed if is_open else closed_changed
            k = s if is_open else s - n_open
            changed = k < share * (n_open if is_open else n - n_open)
            rows.append({"method": method, "seed": seed, "state_id": s, "decision_rule": "depth>=-0.15",
                         "decision_depth": -0.15, "decision_step": 20, "intervention": kind, "handle_a": 0,
                         "handle_b": 1, "route_a": "000", "route_b": "012" if changed else "000",
                         "route_at_decision": "---" if is_open else "0--", "success_a": True, "success_b": True,
                         "future_sep_m": 0.1, "entropy_threshold": 0.0, "min_prefix_calls": 0, "window": 5})
    return pd.DataFrame(rows).assign(**LABELLED)


def test_a_depth_contrast_is_also_read_on_the_states_whose_digit_is_open():
    handle = depth_pairs("slfm", "change_handle", open_changed=1.0, closed_changed=0.0)
    noise = depth_pairs("fm", "noise_resample", open_changed=0.0, closed_changed=0.5)
    tables = {"avoiding_interventions": pd.concat([handle, noise])}
    contrast = claim("intervention_difference", 0.144, method="slfm", intervention="change_handle", other="fm",
                     other_intervention="noise_resample", metric="route_changed")
    rows = score(tables, [contrast])
    all_states, opened = rows.itertuples()
    assert "decision at y >= -0.15, all states (80 / 80)" in all_states.setting
    assert "before level" not in all_states.setting
    assert all_states.ours.startswith("-0.125")
    # only the 10 open states of each seed: the handle changes every route there, the noise none
    assert "L1 digit open (20 / 20 states)" in opened.setting
    assert opened.ours.startswith("+1.000") and opened.verdict == "reproduced"
    # the protocol section of report.md reads them alike
    from slfm_cli.report.protocol import intervention_section

    text = intervention_section(pd.concat([handle, noise]))
    assert "SL-FM handle − FM noise resampling (L1 digit open: 20 / 20 states)" in text
    assert "SL-FM handle − FM noise resampling (all states: 80 / 80 states)" in text


def pusht(method: str, coverage: float, recipe: str, seeds=(0, 1), n: int = 50) -> pd.DataFrame:
    return pd.DataFrame([{"method": method, "seed": s, "episode": e, "max_coverage": coverage + 0.01 * (e % 3 - 1),
                          "recipe": recipe} for s in seeds for e in range(n)])


def test_the_column_best_claim_reads_every_method_at_one_recipe():
    column = ["fm", "cpd", "mm-fm", "modal-coupling", "z-field"]
    at_200 = pd.concat([pusht("slfm", 0.80, "cpu, 200 epochs"), pusht("z-field", 0.91, "cpu, 200 epochs"),
                        *[pusht(m, 0.6, "cpu, 200 epochs") for m in ("fm", "cpd", "mm-fm", "modal-coupling")]])
    at_1000 = pd.concat([pusht("slfm", 0.85, "cpu, 1000 epochs"), pusht("fm", 0.82, "cpu, 1000 epochs")])
    tables = {"pusht_episodes": pd.concat([at_200, at_1000])}
    best = claim("best_difference", 0.013, task="pusht", method="slfm", others=column)
    rows = score(tables, [best]).set_index("setting")
    # 1000 epochs: SL-FM above FM, but four methods of the column were never trained so long
    assert rows.loc["PushT, recipe `cpu, 1000 epochs`"].verdict == (
        "not measured: cpd, mm-fm, modal-coupling, z-field have no rows at this recipe, so the column cannot be read "
        "at one recipe")
    at200 = rows.loc["PushT, recipe `cpu, 200 epochs`"]
    assert at200.verdict == "direction reversed (z-field above it)" and "against z-field" in at200.ours
    # the pairwise claim reads its two methods at each recipe both have
    pair = score(tables, [claim("pusht_coverage_difference", 0.013, method="slfm", other="fm")])
    assert sorted(pair.setting) == ["PushT, recipe `cpu, 1000 epochs`", "PushT, recipe `cpu, 200 epochs`"]


def test_a_pipe_in_a_cell_is_escaped_so_the_row_keeps_its_six_columns():
    from slfm_cli.report.scorecard import _table

    rows = pd.DataFrame([{"claim": "x", "statement": "P(a | b) rises", "where": "w", "paper": None, "extends": None,
                          "setting": "s | t", "ours": "0.5", "verdict": "reproduced"}])
    line = _table(rows)[2]
    assert line.replace("\\|", "").count("|") == 7 and "P(a \\| b)" in line
