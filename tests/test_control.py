"""Handle schedules as an input: the planner interface and route control (protocols/control.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from tiny import train_avoiding

from protocols.control import (
    ControlConfig,
    TaskEvaluation,
    control,
    parse_range,
    parse_targets,
    rollout_schedules,
    schedule_paths,
)
from protocols.rollout import CallLog, OpenLoopSchedule, Rollouts
from slfm_cli.core import checkpoint
from slfm_cli.core.config import ConfigError
from tasks.avoiding import AvoidingEnv
from tasks.avoiding_task import AvoidingTask


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    return train_avoiding(tmp_path_factory.mktemp("control"))


@pytest.fixture(scope="module")
def cks(runs):
    return {m: checkpoint.load(p) for m, p in runs.items()}


AVOIDING = AvoidingTask()


@pytest.fixture(scope="module")
def bench(physics):
    """The point-mass Avoiding evaluation every route-control rollout of these tests runs on."""
    return TaskEvaluation(AVOIDING, AVOIDING.on_physics(physics))


def run(ck, physics, episodes, schedule=None):
    runner = Rollouts(ck, 0, AvoidingEnv(len(episodes), physics))
    calls = CallLog()
    state = runner.run(runner.initial(np.asarray(episodes)), calls_log=calls, schedule=schedule)
    return state, calls.frame()


def test_all_free_schedule_equals_free_deployment_bit_for_bit(cks, physics):
    episodes = np.arange(6)
    free, free_calls = run(cks["slfm"], physics, episodes)
    planned, planned_calls = run(cks["slfm"], physics, episodes, OpenLoopSchedule(np.full((40, 6), -1)))
    assert np.array_equal(free.env.physics, planned.env.physics) and np.array_equal(free.env.steps, planned.env.steps)
    pd.testing.assert_frame_equal(free_calls, planned_calls)


def test_schedule_sets_the_handle_and_twice_gives_identical_rollouts(cks, physics):
    handles = np.tile(np.array([[0], [3], [1], [2]]), (10, 3))  # calls x rows
    first, calls = run(cks["slfm"], physics, [4, 4, 9], OpenLoopSchedule(handles))
    again, _ = run(cks["slfm"], physics, [4, 4, 9], OpenLoopSchedule(handles))
    assert np.array_equal(first.env.physics, again.env.physics)
    scheduled = calls[calls.call < 40]
    assert (scheduled.handle.to_numpy() == handles[scheduled.call.to_numpy(), 0]).all()
    # a closed-loop planner sees the live rows' observations every call
    seen = []

    def planner(observations, call_index, live):
        seen.append((observations.shape, live.copy()))
        return np.where(observations[:, -1, 3] > -0.2, 1, 2)

    run(cks["slfm"], physics, [0, 1], planner)
    assert seen and all(shape[0] == 2 and shape[2] == 4 for shape, _ in seen)


def test_schedule_errors(cks, physics):
    with pytest.raises(ValueError, match="handles in"):
        run(cks["slfm"], physics, [0], OpenLoopSchedule(np.full((5, 1), 7)))
    with pytest.raises(ValueError, match="no handles"):
        run(cks["fm"], physics, [0], OpenLoopSchedule(np.zeros((5, 1), dtype=np.int64)))


def test_exhaustive_control_chooses_on_fit_and_tests_on_held_out(cks, physics, bench):
    cfg = ControlConfig(targets=("012", "123"), every=5, slots=2, fit_episodes=(0, 3), test_episodes=(100, 104))
    table = control(cks["slfm"], cfg, bench)
    assert list(table.target) == ["012", "123"] and (table.schedule.str.len() == 2).all()
    assert (table.fit_episodes == 3).all() and (table.test_episodes == 4).all()
    # the chosen schedule is the one with the best fit success among all 16
    outcomes = rollout_schedules(cks["slfm"], bench, 0, np.array([[a, b] for a in range(4) for b in range(4)]),
                                 np.arange(3), 5)
    for row in table.itertuples():
        rate = ((outcomes.route == row.target) & outcomes.success).groupby(outcomes.schedule).mean()
        assert row.fit_success == rate.max()
    again = control(cks["slfm"], cfg, bench)
    pd.testing.assert_frame_equal(table, again)
    # a target's figure path is a held-out rollout that reached it; unreached targets have none
    for row in table.itertuples():
        assert (row.path is not None) == (row.test_success > 0)
        if row.path is not None:
            assert 100 <= row.path_episode < 104 and len(row.path) == 2 * (len(row.path_handle) + 1)


def test_schedule_paths_follow_the_rollout_and_the_schedule(cks, physics, bench):
    schedules, episodes, every = np.array([[2, 0], [1, 3]]), np.array([7, 3]), 5
    shown = schedule_paths(cks["slfm"], bench, 0, schedules, episodes, every)
    execute = cks["slfm"].cfg.data.execute_steps
    for i, got in enumerate(shown):
        per_call = np.repeat(schedules[i:i + 1], every, axis=1).T
        _, calls = run(cks["slfm"], physics, episodes[i:i + 1], OpenLoopSchedule(per_call))
        path = np.asarray(got["path"]).reshape(-1, 2)
        # the position each policy call saw is the path's point at that call's step
        np.testing.assert_allclose(path[calls.step], calls[["x", "y"]].to_numpy(), atol=1e-6)
        handle = np.asarray(got["path_handle"])
        assert len(handle) == len(path) - 1
        for slot in range(schedules.shape[1]):
            assert (handle[slot * every * execute:(slot + 1) * every * execute] == schedules[i, slot]).all()
        starts = [slot * every * execute for slot in range(schedules.shape[1])]
        assert got["path_decisions"] == [s for s in starts if s < len(handle)]  # slots the episode lived to


def test_cem_runs_and_is_repeatable(cks, physics, bench):
    cfg = ControlConfig(targets=("012",), every=5, slots=2, search="cem", fit_episodes=(0, 2),
                        test_episodes=(50, 52), population=4, elites=2, iterations=2)
    table = control(cks["slfm"], cfg, bench)
    pd.testing.assert_frame_equal(table, control(cks["slfm"], cfg, bench))
    assert table.search.iloc[0] == "cem"


def test_control_input_errors(cks, physics, bench):
    assert len(parse_targets("all", AVOIDING)) == 24 == len(set(AVOIDING.outcome_labels))
    for bad in ("013,9xx", "3aa", "", "0123"):
        with pytest.raises(ConfigError, match="--targets"):
            parse_targets(bad, AVOIDING)
    with pytest.raises(ConfigError, match="range"):
        parse_range("5-2", "--fit-episodes")
    with pytest.raises(ConfigError, match="no handles"):
        control(cks["fm"], ControlConfig(targets=("012",)), bench)


def test_control_report_counts_targets_reached_on_held_out_streams():
    from slfm_cli.report.control import control_section

    rows = pd.DataFrame({"method": "slfm", "seed": 0, "search": "exhaustive", "target": list(AVOIDING.outcome_labels),
                         "test_success": [1.0] * 22 + [0.25, 0.0], "fit_success": [1.0] * 23 + [0.4],
                         "free_success": np.linspace(0.2, 0.0, 24), "backend": "d3il", "l3_radius": 0.025,
                         "preset": "cpu", "slots": 4, "every": 5, "source_noise": "stream", "fit_episodes": 16})
    text = control_section(rows, Path("unused"), AVOIDING)
    line = next(x for x in text.splitlines() if x.startswith("| SL-FM |"))
    # 22 of 24 reached; the two failures are the least frequent free routes, so breadth 10 and 15 are full
    assert "| 22/24 |" in line and "| 1.000 / 1.000 / 0.917 |" in line and "| 4 x 5 | stream | 16 |" in line
    assert "| 22/24 | 23/24 |" in line  # in-sample: the fit streams' success at the same bar
    assert "control_routes.png" not in text  # tables without paths draw no figure
    # a form not measured (fit_success missing, as the report reads a PPO table without the selector's own
    # fit score) shows no in-sample count rather than 0
    unmeasured = rows.assign(search="ppo (warm start: exhaustive)", fit_success=np.nan)
    text = control_section(unmeasured, Path("unused"), AVOIDING)
    line = next(x for x in text.splitlines() if x.startswith("| SL-FM |"))
    assert "| 22/24 | — |" in line


def test_control_report_draws_one_path_per_reached_route(tmp_path):
    from slfm_cli.report.control import control_section

    path = np.stack([np.full(11, 0.5), np.linspace(-0.28, 0.4, 11)], axis=1).reshape(-1).tolist()
    rows = pd.DataFrame({"method": "slfm", "seed": 0, "search": "exhaustive", "target": ["012", "101"],
                         "schedule": ["0123", "3210"], "test_success": [0.5, 0.0], "fit_success": 1.0,
                         "free_success": 0.1, "backend": "d3il", "l3_radius": 0.025, "preset": "cpu",
                         "slots": 4, "every": 5, "path": [path, None], "path_handle": [[0] * 5 + [1] * 5, None],
                         "path_decisions": [[0, 5], None], "source_noise": "stream", "fit_episodes": 16})
    text = control_section(rows, tmp_path, AVOIDING)
    assert (tmp_path / "control_routes.png").stat().st_size > 0
    assert "(1 of 2 targets)" in text
    # a noise-steered run with more paths is not drawn: the figure colours each path by its handle
    noise = rows.assign(interface="noise", noise_space="continuous", atoms=0, search="cem",
                        path=[path, path], path_handle=[[0] * 10, [0] * 10], path_decisions=[[0, 5], [0, 5]])
    handle = rows.assign(interface="handle", noise_space="", atoms=0)
    text = control_section(pd.concat([handle, noise], ignore_index=True), tmp_path, AVOIDING)
    assert "exhaustive search" in text and "(1 of 2 targets)" in text


@pytest.mark.parametrize("args,needle", [
    (["--targets", "013,9xx"], "unknown route"), (["--every", "0"], "--every"),
    (["--fit-episodes", "0-40", "--test-episodes", "30-70"], "overlap"), (["--search", "bfs"], "--search"),
    (["--elites", "9", "--population", "4"], "--elites"), (["--source-noise", "half"], "--source-noise")])
def test_cli_control_errors(runs, tmp_path, args, needle):
    from cli_errors import single_error
    from typer.testing import CliRunner

    from slfm_cli.cli import app

    result = CliRunner().invoke(app, ["control", "--checkpoint", str(runs["slfm"]), "--out", str(tmp_path / "o"),
                                      *args])
    single_error(result, needle)
    assert not (tmp_path / "o").exists()


def test_cli_control_writes_one_row_per_target_and_fm_gets_the_free_row(runs, tmp_path):
    from cli_errors import single_error
    from typer.testing import CliRunner

    from slfm_cli.cli import app

    base = ["--out", str(tmp_path), "--targets", "012,123", "--slots", "1", "--fit-episodes", "0-1",
            "--test-episodes", "10-41"]  # the 32 held-out streams control asks for at least
    result = CliRunner().invoke(app, ["control", "--checkpoint", str(runs["slfm"]), *base])
    assert result.exit_code == 0, result.output
    table = pd.read_parquet(tmp_path / "avoiding_control-slfm-s0-slots1-fit0-1.parquet")  # 2 fit streams
    assert list(table.target) == ["012", "123"] and (table.backend == "pointmass").all()
    # the fixed-start form (one fit stream) is its own table and its own report row
    result = CliRunner().invoke(app, ["control", "--checkpoint", str(runs["slfm"]), *base, "--fit-episodes", "0-0"])
    assert result.exit_code == 0, result.output
    one = pd.read_parquet(tmp_path / "avoiding_control-slfm-s0-slots1-fit0-0.parquet")
    assert (one.fit_episodes == 1).all() and (table.fit_episodes == 2).all()
    single_error(CliRunner().invoke(app, ["control", "--checkpoint", str(runs["fm"]), "--search", "cem", *base]),
                 "no handles")
    result = CliRunner().invoke(app, ["control", "--checkpoint", str(runs["fm"]), *base])
    assert result.exit_code == 0, result.output
    free = pd.read_parquet(tmp_path / "avoiding_control-fm-s0-slots1.parquet")
    assert (free.search == "none").all() and free.test_success.isna().all() and free.free_success.notna().all()
    report = CliRunner().invoke(app, ["report", str(tmp_path)])
    assert report.exit_code == 0, report.output
    rows = [line for line in report.output.splitlines() if line.startswith("| SL-FM | handle | exhaustive | 1 x 5 |")]
    assert sorted(line.split(" | ")[5] for line in rows) == ["1", "2"]  # the Fit streams column


def test_control_figure_shows_one_whole_run_even_when_another_setting_comes_first(tmp_path):
    from slfm_cli.report.control import control_section

    path = np.stack([np.full(3, 0.5), np.linspace(-0.28, 0.4, 3)], axis=1).reshape(-1).tolist()
    common = {"search": "exhaustive", "test_success": 0.5, "fit_success": 1.0, "free_success": 0.1, "slots": 4,
              "every": 5, "l3_radius": 0.025, "preset": "cpu", "path_handle": [[0, 1]], "path_decisions": [[0]],
              "source_noise": "stream", "fit_episodes": 16}
    rows = pd.concat([pd.DataFrame({**common, "method": "z-field", "seed": 0, "backend": "pointmass",
                                    "target": "012", "schedule": "0", "path": [path]}),
                      pd.DataFrame({**common, "method": "slfm", "seed": 0, "backend": "d3il",
                                    "target": "101", "schedule": "1", "path": [path]})], ignore_index=True)
    text = control_section(rows, tmp_path, AVOIDING)
    assert "for SL-FM seed 0 (preset `cpu`, exhaustive search, source noise stream, 16 fit streams)" in text
    assert "(1 of 1 targets)" in text


def test_zero_source_noise_makes_a_fully_scheduled_rollout_the_same_on_every_stream(cks, physics, bench):
    """The handle's mean at every scheduled call: nothing is drawn, so two streams give one rollout."""
    whole = np.array([[0, 1, 2, 3] * 13], dtype=np.int64)  # 52 slots x 5 calls: past any episode's end
    streams = np.array([0, 7])
    zero = schedule_paths(cks["slfm"], bench, 0, np.repeat(whole, 2, axis=0), streams, 5, zero_noise=True)
    assert zero[0]["path"] == zero[1]["path"] and zero[0]["path_handle"] == zero[1]["path_handle"]
    drawn = schedule_paths(cks["slfm"], bench, 0, np.repeat(whole, 2, axis=0), streams, 5)
    assert drawn[0]["path"] != drawn[1]["path"]  # the same schedule on the streams' noise differs
    outcomes = rollout_schedules(cks["slfm"], bench, 0, whole, streams, 5, zero_noise=True)
    assert outcomes.route.nunique() == 1 and outcomes.success.nunique() == 1


def test_with_zero_source_noise_the_in_sample_score_is_the_held_out_score(cks, physics, bench):
    cfg = ControlConfig(targets=("012", "101", "123"), slots=52, every=5, search="cem", population=4, elites=2,
                        iterations=1, fit_episodes=(0, 1), test_episodes=(1000, 1032), source_noise="zero")
    table = control(cks["slfm"], cfg, bench)
    assert (table.fit_success == table.test_success).all() and (table.source_noise == "zero").all()
    assert set(table.test_success) <= {0.0, 1.0}  # one deterministic rollout per schedule
    with pytest.raises(ConfigError, match="--source-noise"):
        control(cks["slfm"], ControlConfig(targets=("012",), source_noise="small"), bench)


# --- what the selector sets: the handle, the source noise, or both (issue 38) ---------------------------

def _noise(search="exhaustive", **kw):
    base = dict(targets=("012", "101", "123"), every=5, slots=2, fit_episodes=(0, 3), test_episodes=(100, 104),
                interface="noise", noise_space="codebook", atoms=3, search=search)
    return ControlConfig(**{**base, **kw})


def test_codebook_atoms_come_from_the_named_stream_and_are_stored(cks, physics, bench):
    from slfm_cli.core import rng

    cfg = _noise()
    table = control(cks["fm"], cfg, bench)
    pd.testing.assert_frame_equal(table, control(cks["fm"], cfg, bench))  # every draw on the keyed streams
    d = cks["fm"].policy.initial_noise_dim
    atoms = rng.normal(cfg.seed, np.arange(3), 0, "control/noise-atoms", d)
    for row in table.itertuples():
        assert np.array_equal(np.asarray(row.noise_atoms).reshape(3, d), atoms)
        picked = [int(c) for c in row.schedule]
        assert np.array_equal(np.asarray(row.noise_schedule).reshape(2, d), atoms[picked])
        assert row.handle_schedule == [-1, -1] and row.interface == "noise" and row.atoms == 3
    other_seed = control(cks["fm"], ControlConfig(**{**cfg.to_dict(), "seed": 5}), bench)
    assert not np.array_equal(np.asarray(other_seed.noise_atoms.iloc[0]), atoms.reshape(-1))


def test_noise_codebook_exhaustive_evaluates_exactly_m_to_the_slots_schedules(cks, physics, monkeypatch, bench):
    import protocols.control as control_mod

    seen = []
    real = control_mod.rollout_schedules

    def counting(ck, bench_, seed, schedules, episodes, every, *args):
        seen.append((len(schedules), tuple(episodes)))
        return real(ck, bench_, seed, schedules, episodes, every, *args)

    monkeypatch.setattr(control_mod, "rollout_schedules", counting)
    table = control(cks["fm"], _noise(), bench)
    assert seen[0] == (3 ** 2, (0, 1, 2))  # the search: every schedule on every fit stream, once
    assert all(row.budget_candidates[-1] == 9 for row in table.itertuples())
    # the chosen schedule is the best of the nine on the fit streams
    monkeypatch.setattr(control_mod, "rollout_schedules", real)
    steering = control_mod.steering_for(cks["fm"], _noise())
    options = np.array([[a, b] for a in range(3) for b in range(3)])
    outcomes = real(cks["fm"], bench, 0, steering.option_plans(options), np.arange(3), 5)
    for row in table.itertuples():
        rate = ((outcomes.route == row.target) & outcomes.success).groupby(outcomes.schedule).mean()
        assert row.fit_success == rate.max()


def test_best_of_n_curve_ends_at_the_chosen_schedule(cks, physics, bench):
    for ck, cfg in ((cks["fm"], _noise()), (cks["slfm"], _noise(interface="both", search="cem", population=4,
                                                                 elites=2, iterations=2))):
        table = control(ck, cfg, bench)
        for row in table.itertuples():
            n = row.budget_candidates
            assert n == sorted(n) and n[0] == 1 and len(set(n)) == len(n)
            assert row.budget_test_success[-1] == row.test_success and row.budget_fit_success[-1] == row.fit_success
            assert list(row.budget_fit_success) == sorted(row.budget_fit_success)  # more candidates never fit worse
            assert row.test_success == np.mean(row.test_hits) and row.free_success == np.mean(row.free_hits)
    assert table.schedule.str.fullmatch(r"\d:\d,\d:\d").all()  # (handle, atom) per slot


def test_continuous_noise_is_searched_by_cem_within_the_bound(cks, physics, bench):
    from protocols.control import NOISE_BOUND

    cfg = _noise(noise_space="continuous", atoms=0, search="cem", population=4, elites=2, iterations=2)
    table = control(cks["fm"], cfg, bench)
    pd.testing.assert_frame_equal(table, control(cks["fm"], cfg, bench))
    noise = np.stack([np.asarray(v) for v in table.noise_schedule])
    assert noise.shape[1] == 2 * cks["fm"].policy.initial_noise_dim and (np.abs(noise) <= NOISE_BOUND).all()
    assert (table.schedule == "continuous noise").all() and table.noise_atoms.isna().all()
    with pytest.raises(ConfigError, match="continuous noise needs --search cem"):
        ControlConfig(targets=("012",), interface="noise", noise_space="continuous")


@pytest.mark.parametrize("method,interface,source_noise", [("fm", "noise", "stream"), ("slfm", "noise", "zero"),
                                                           ("slfm", "both", "stream")])
def test_deterministic_form_scores_in_sample_what_it_scores_held_out(cks, bench, method, interface, source_noise):
    """Slots past every episode's end and nothing left to draw at a scheduled call: one rollout per schedule."""
    cfg = _noise(interface=interface, slots=52, search="cem", population=4, elites=2, iterations=1,
                 fit_episodes=(0, 1), test_episodes=(1000, 1032), source_noise=source_noise)
    table = control(cks[method], cfg, bench)
    assert (table.fit_success == table.test_success).all() and set(table.test_success) <= {0.0, 1.0}


def test_with_zero_source_noise_the_calls_after_the_last_slot_draw_nothing_either(cks, physics, bench):
    """A schedule shorter than the episodes: with the tail fixed (the handle at the uniform 0.5, source noise 0)
    every stream gives one rollout, through the handle and through the noise; with the tail drawn they differ."""
    from protocols.control import Plans

    short = np.array([[0, 1]], dtype=np.int64)  # 2 slots x 1 call
    streams = np.arange(8)
    _, calls = run(cks["slfm"], physics, streams, OpenLoopSchedule(short.T.repeat(8, 1)))
    assert (calls.groupby("episode").call.max() >= 2).all()  # every episode makes calls after the last slot
    fixed = rollout_schedules(cks["slfm"], bench, 0, short, streams, 1, zero_noise=True, fixed_tail=True)
    drawn = rollout_schedules(cks["slfm"], bench, 0, short, streams, 1, zero_noise=True)
    assert fixed.route.nunique() == 1 and drawn.route.nunique() > 1
    noise = Plans(np.full((1, 2), -1), np.zeros((1, 2, cks["slfm"].policy.initial_noise_dim)))
    assert rollout_schedules(cks["slfm"], bench, 0, noise, streams, 1, fixed_handle_draw=True,
                             fixed_tail=True).route.nunique() == 1
    fm_noise = Plans(np.full((1, 2), -1), np.zeros((1, 2, cks["fm"].policy.initial_noise_dim)))
    assert rollout_schedules(cks["fm"], bench, 0, fm_noise, streams, 1, fixed_tail=True).route.nunique() == 1
    assert rollout_schedules(cks["fm"], bench, 0, fm_noise, streams, 1).route.nunique() > 1


@pytest.mark.parametrize("interface", ["handle", "noise"])
def test_a_short_schedule_with_zero_source_noise_scores_alike_in_sample_and_held_out(cks, bench, interface):
    """The deterministic form on a schedule that ends before the episodes do (the issue's acceptance)."""
    cfg = ControlConfig(targets=AVOIDING.outcome_labels, slots=2, every=1, search="cem", population=4, elites=2,
                        iterations=1, fit_episodes=(0, 1), test_episodes=(1000, 1032), source_noise="zero",
                        interface=interface, noise_space="" if interface == "handle" else "continuous")
    import json

    table = control(cks["slfm"], cfg, bench)
    assert (table.fit_success == table.test_success).all() and set(table.test_success) <= {0.0, 1.0}
    # every chosen schedule ends on one route on all 32 held-out streams
    assert (table.tail_noise == "zero").all() and all(len(json.loads(h)) == 1 for h in table.test_routes)
    # the calls after the slots drawn from the streams: the same schedules spread over routes
    drawn_tail = control(cks["slfm"], ControlConfig(**{**cfg.to_dict(), "source_noise": "stream"}), bench)
    assert (drawn_tail.tail_noise == "stream").all() and any(len(json.loads(h)) > 1 for h in drawn_tail.test_routes)


def test_with_the_stream_handle_draw_the_noise_interface_is_not_deterministic_on_slfm(cks, physics, bench):
    whole = np.full((1, 52), -1)
    noise = np.zeros((1, 52, cks["slfm"].policy.initial_noise_dim))
    from protocols.control import Plans

    streams = np.arange(8)
    drawn = rollout_schedules(cks["slfm"], bench, 0, Plans(whole, noise), streams, 5)
    fixed = rollout_schedules(cks["slfm"], bench, 0, Plans(whole, noise), streams, 5, fixed_handle_draw=True)
    assert fixed.route.nunique() == 1 and drawn.route.nunique() > 1


def test_a_method_without_handles_refuses_handle_and_both(cks, bench, runs, tmp_path):
    from typer.testing import CliRunner

    from slfm_cli.cli import app

    for interface in ("handle", "both"):
        with pytest.raises(ConfigError, match="no handles"):
            control(cks["fm"], _noise(interface=interface) if interface == "both"
                    else ControlConfig(targets=("012",)), bench)
        result = CliRunner().invoke(app, ["control", "--checkpoint", str(runs["fm"]), "--out", str(tmp_path),
                                          "--interface", interface, "--targets", "012", "--slots", "1"])
        assert result.exit_code == 1 and result.output.count("error:") == 1 and "no handles" in result.output
    result = CliRunner().invoke(app, ["control", "--checkpoint", str(runs["fm"]), "--out", str(tmp_path),
                                      "--source-noise", "zero", "--targets", "012", "--slots", "1"])
    assert result.exit_code == 1 and "free-sampling baseline only" in result.output
    assert not list(tmp_path.glob("*.parquet"))


def test_cli_noise_interface_names_its_table_and_the_report_compares_interfaces(runs, tmp_path):
    from typer.testing import CliRunner

    from slfm_cli.cli import app
    from slfm_cli.report import build_report

    base = ["--targets", "012,123", "--slots", "1", "--fit-episodes", "0-1", "--test-episodes", "1000-1031",
            "--out", str(tmp_path)]
    runner = CliRunner()
    for args in (["--checkpoint", str(runs["slfm"])], ["--checkpoint", str(runs["fm"]), "--interface", "noise"],
                 ["--checkpoint", str(runs["slfm"]), "--interface", "noise", "--noise-space", "continuous",
                  "--population", "4", "--elites", "2", "--iterations", "1"]):
        result = runner.invoke(app, ["control", *args, *base])
        assert result.exit_code == 0, result.output
    names = sorted(p.name for p in tmp_path.glob("*.parquet"))
    assert names == ["avoiding_control-fm-s0-slots1-via-noise-codebook-fit0-1.parquet",
                     "avoiding_control-slfm-s0-slots1-fit0-1.parquet",
                     "avoiding_control-slfm-s0-slots1-via-noise-continuous-fit0-1.parquet"]
    text = build_report([tmp_path], tmp_path)
    assert "What the selector sets, at equal budget" in text
    assert "| FM | noise (codebook, M = 4) | exhaustive 1 x 5, held out (2 fit streams) |" in text
    assert len(list(tmp_path.glob("control_interfaces_pointmass_r0.025_custom_*.png"))) == 1
    assert len(list(tmp_path.glob("control_budget_pointmass_r0.025_custom_*.png"))) == 1


def test_planted_tables_give_the_expected_gap_and_best_of_n_curve():
    from slfm_cli.report.control import _budget_curve, controllability_gap

    rows = []
    for seed, (hit, free) in enumerate((([1, 1, 0, 0], [0, 0, 0, 0]), ([1, 1, 1, 1], [1, 0, 0, 0]))):
        for t in ("000", "012"):
            rows.append({"seed": seed, "target": t, "test_hits": [bool(h) for h in hit],
                         "free_hits": [bool(f) for f in free], "budget_candidates": [1, 2, 3],
                         "budget_fit_success": [0.0, 0.5, 1.0], "budget_test_success": [0.0, 0.25, 0.5 + seed / 2]})
    table = pd.DataFrame(rows)
    point, (lo, hi) = controllability_gap(table, "planted")
    assert point == pytest.approx(((0.5 - 0.0) + (1.0 - 0.25)) / 2)
    assert lo <= point <= hi and lo >= -1 and hi <= 1
    # identical streams within every target and seed leave only the seeds to vary
    same = table.assign(test_hits=[[True] * 4] * 4, free_hits=[[False] * 4] * 4)
    assert controllability_gap(same, "planted/same") == (1.0, (1.0, 1.0))
    curve = _budget_curve(table)
    assert curve.n.tolist() == [1, 2, 3] and curve.fit.tolist() == [0.0, 0.5, 1.0]
    assert curve.test.tolist() == pytest.approx([0.0, 0.25, 0.75])
    assert controllability_gap(table.drop(columns=["test_hits"]), "old") is None


def test_the_best_of_n_figure_puts_every_search_of_one_setting_in_one_panel():
    from slfm_cli.report.control import _panel_grid, budget_panels, setting_text

    curve = pd.DataFrame({"n": [1, 2], "test": [0.0, 0.5]})
    fixed, held = setting_text(4, 5, "zero", 1), setting_text(4, 5, "stream", 16)
    assert fixed == "4 x 5, fixed start (1 fit stream), source noise zero"
    summary = [{"setting": fixed, "search": "exhaustive", "curve": curve},
               {"setting": fixed, "search": "cem", "curve": curve},
               {"setting": held, "search": "cem", "curve": curve},
               {"setting": held, "search": "none", "curve": None}]
    panels = budget_panels(summary)
    assert list(panels) == sorted([fixed, held])
    assert [s["search"] for s in panels[fixed]] == ["exhaustive", "cem"] and len(panels[held]) == 1
    # at most four panels side by side; the interfaces figure spends two rows on each
    assert _panel_grid(10) == (3, 4) and _panel_grid(3) == (1, 3) and _panel_grid(5, rows_per_panel=2) == (4, 4)


def test_a_schedule_drawn_twice_is_rolled_out_once_with_the_same_outcomes(cks, physics, bench):
    schedules = np.array([[1, 2], [0, 3], [1, 2], [1, 2]])
    together = rollout_schedules(cks["slfm"], bench, 0, schedules, np.array([4, 9]), 5)
    for i, s in enumerate(schedules):
        alone = rollout_schedules(cks["slfm"], bench, 0, s[None], np.array([4, 9]), 5)
        mine = together[together.schedule == i].reset_index(drop=True)
        assert mine.route.tolist() == alone.route.tolist() and mine.success.tolist() == alone.success.tolist()
    assert together.schedule.tolist() == [0, 0, 1, 1, 2, 2, 3, 3] and together.episode.tolist() == [4, 9] * 4


def test_a_table_made_before_the_tail_was_fixed_is_reported_as_zero_in_the_slots():
    from slfm_cli.report.control import form_text
    from slfm_cli.report.loading import ZERO_IN_SLOTS, _label_tail

    old = pd.DataFrame({"source_noise": ["stream", "zero"]})
    assert _label_tail(old).source_noise.tolist() == ["stream", ZERO_IN_SLOTS]
    assert _label_tail(old).tail_noise.tolist() == ["stream", "stream"]
    new = old.assign(tail_noise=["stream", "zero"])
    assert _label_tail(new).source_noise.tolist() == ["stream", "zero"]
    assert form_text("cem", 4, 5, ZERO_IN_SLOTS, 1) == ("cem 4 x 5, fixed start (1 fit stream), source noise zero in "
                                                        "the slots")
