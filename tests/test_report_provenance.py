"""The report names the rows whose tables were made with other pinned versions or on other machines."""

import numpy as np
import pandas as pd

from slfm_cli.core.provenance import PINNED, stamp
from slfm_cli.core.tables import write_table
from slfm_cli.report import build_report, collect

CONFIG = {"task": "avoiding", "method": "fm", "seed": 0, "data": {"execute_steps": 4},
          "model": {"depth": 3}, "loss": {}, "train": {"epochs": 10}}


def episodes(seed: int, n: int = 16) -> pd.DataFrame:
    return pd.DataFrame({"method": "fm", "seed": seed, "eval_seed": seed, "backend": "pointmass",
                         "l3_radius": 0.025, "episode": np.arange(n), "success": np.arange(n) % 2 == 0,
                         "collision": False, "steps": 80, "route": ["000"] * n})


def plant(d, seed: int, mujoco: str | None = None, cpu: str | None = None) -> None:
    made = stamp()
    extra = {"eval_seed": seed, "backend": "pointmass", "l3_radius": 0.025}
    if mujoco is not None:
        extra["versions"] = {**made["versions"], "mujoco": mujoco}
    if cpu is not None:
        extra["machine"] = {**made["machine"], "cpu": cpu}
    write_table(episodes(seed), d / f"avoiding_episodes-fm-s{seed}.parquet", "avoiding_episodes",
                {**CONFIG, "seed": seed}, extra)


def test_rows_label_the_pinned_versions_and_the_machine(tmp_path):
    plant(tmp_path, 0)
    rows = collect([tmp_path])["avoiding_episodes"]
    versions = stamp()["versions"]
    assert rows.made_with.iloc[0] == ", ".join(f"{name} {versions[name]}" for name in PINNED)
    assert stamp()["machine"]["cpu"] in rows.machine.iloc[0]


def test_a_row_pooling_other_versions_or_machines_is_named(tmp_path):
    plant(tmp_path, 0, mujoco="4.0.1")
    plant(tmp_path, 1)
    plant(tmp_path, 2, cpu="AMD EPYC 9B14")
    text = build_report([tmp_path], tmp_path)
    section = text[text.index("## Provenance of pooled rows"):]
    row = next(line for line in section.splitlines() if line.startswith("| avoiding_episodes |"))
    # the planted config lacks most keys: they read as their defaults, as loading it would
    assert "FM (backend pointmass, l3_radius 0.025, preset default + model.depth=3, train.epochs=10)" in row
    assert "0: " in row and "mujoco 4.0.1" in row and "AMD EPYC 9B14" in row
    assert row.count("; ") == 2  # three distinct (versions, machine): seeds 0, 1 and 2 apart


def test_no_section_when_every_table_of_a_row_was_made_alike(tmp_path):
    plant(tmp_path, 0)
    plant(tmp_path, 1)
    assert "Provenance of pooled rows" not in build_report([tmp_path], tmp_path)


def test_tables_made_before_a_config_key_existed_share_a_row_with_newer_ones(tmp_path):
    """An older table's config lacks a key added since (at its old-behaviour default): one setting still."""
    from slfm_cli.core.config import RunConfig

    full = {**RunConfig().to_dict(), "task": "avoiding", "method": "fm"}
    for seed, config in ((0, full), (1, {**full, "train": {k: v for k, v in full["train"].items()
                                                           if k != "ema_decay"}})):
        write_table(episodes(seed), tmp_path / f"avoiding_episodes-fm-s{seed}.parquet", "avoiding_episodes",
                    {**config, "seed": seed}, {"eval_seed": seed, "backend": "pointmass", "l3_radius": 0.025})
    rows = collect([tmp_path])["avoiding_episodes"]
    assert sorted(rows.seed.unique()) == [0, 1] and rows.preset.nunique() == 1


def test_each_route_control_form_is_its_own_row():
    """The held-out and the fixed-start form of one schedule are two rows of the control table: a seed whose
    two forms ran on two machines is named once in each, never twice in one."""
    from slfm_cli.report.provenance import mixed_rows

    form = {"method": "slfm", "backend": "d3il", "l3_radius": 0.025, "preset": "paper", "search": "exhaustive",
            "slots": 4, "every": 5, "source_noise": "stream", "made_with": "torch 2.13.0+cpu"}
    rows = pd.DataFrame([{**form, "seed": 0, "fit_episodes": 16, "machine": "AVX2"},
                         {**form, "seed": 1, "fit_episodes": 16, "machine": "AVX2"},
                         {**form, "seed": 0, "fit_episodes": 1, "machine": "AVX2"},
                         {**form, "seed": 1, "fit_episodes": 1, "machine": "AVX512"}])
    found = mixed_rows({"avoiding_control": rows})
    assert len(found) == 1 and found[0]["row"]["fit_episodes"] == 1
    assert found[0]["made"] == {("torch 2.13.0+cpu", "AVX2"): [0], ("torch 2.13.0+cpu", "AVX512"): [1]}


def test_a_checkpoint_records_the_machines_that_trained_its_epochs(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from slfm_cli.cli import app
    from slfm_cli.core import checkpoint
    from slfm_cli.core.provenance import machine

    run, out = tmp_path / "run", tmp_path / "out"
    base = ["train", "--task", "crossing", "--method", "fm", "--out", str(run), "--no-progress",
            "--set", "model.width=16", "--set", "model.depth=1", "--set", "train.checkpoint_every=1"]
    assert CliRunner().invoke(app, [*base, "--epochs", "2"]).exit_code == 0
    here = machine()
    assert checkpoint.load(run).meta["training_machines"] == [
        {"machine": here, "first_epoch": 1, "last_epoch": 2, "recorded": True}]
    other = {"cpu": "Intel(R) Xeon(R) Platinum 8480+", "torch_cpu_capability": "AVX512"}
    monkeypatch.setattr(checkpoint, "machine", lambda: other)  # the run resumed on another kind of machine
    assert CliRunner().invoke(app, [*base, "--epochs", "4", "--resume"]).exit_code == 0
    trained = checkpoint.load(run).meta["training_machines"]
    assert trained == [{"machine": here, "first_epoch": 1, "last_epoch": 2, "recorded": True},
                       {"machine": other, "first_epoch": 3, "last_epoch": 4, "recorded": True}]
    monkeypatch.undo()
    result = CliRunner().invoke(app, ["deploy", "--checkpoint", str(run), "--out", str(out), "--samples", "20"])
    assert result.exit_code == 0, result.output
    from slfm_cli.core.tables import read_table_meta

    assert read_table_meta(out / "crossing_samples-fm-s0.parquet")["training_machines"] == trained


def test_a_table_deployed_from_a_checkpoint_trained_elsewhere_names_both_machines(tmp_path):
    from slfm_cli.report.provenance import provenance_section

    made = stamp()
    trained_elsewhere = [{"machine": {"cpu": "Intel Xeon", "torch_cpu_capability": "AVX512"}, "first_epoch": 1,
                          "last_epoch": 10, "recorded": True}]
    for seed, extra in ((0, {}), (1, {"training_machines": trained_elsewhere})):
        write_table(episodes(seed), tmp_path / f"avoiding_episodes-fm-s{seed}.parquet", "avoiding_episodes",
                    {**CONFIG, "seed": seed}, {"eval_seed": seed, "backend": "pointmass", "l3_radius": 0.025,
                                               **extra})
    tables = collect([tmp_path])
    rows = tables["avoiding_episodes"]
    assert rows[rows.seed == 1].trained_on.iloc[0] == "Intel Xeon (AVX512)"
    assert rows[rows.seed == 1].cpu_kind.iloc[0] == "Intel Xeon (AVX512)"
    assert rows[rows.seed == 0].cpu_kind.iloc[0] == rows[rows.seed == 0].machine.iloc[0]  # unrecorded: as deployed
    text = provenance_section(tables)
    deployed = f"{made['machine']['cpu']} ({made['machine']['torch_cpu_capability']})"
    assert f"1: {rows.made_with.iloc[0]}, deployed on {deployed}, trained on Intel Xeon (AVX512)" in text


def test_a_machine_known_from_the_last_save_is_one_cpu_kind_with_the_machine_that_deployed_it(tmp_path):
    """A checkpoint saved before training machines were recorded names its last save's machine ('its last
    save'): the same kind as an unrecorded table deployed there, so a contrast does not split one kind in two."""
    here = stamp()["machine"]
    last_save = [{"machine": here, "first_epoch": 1, "last_epoch": 10, "recorded": False}]
    for seed, extra in ((0, {}), (1, {"training_machines": last_save})):
        write_table(episodes(seed), tmp_path / f"avoiding_episodes-fm-s{seed}.parquet", "avoiding_episodes",
                    {**CONFIG, "seed": seed}, {"eval_seed": seed, "backend": "pointmass", "l3_radius": 0.025,
                                               **extra})
    rows = collect([tmp_path])["avoiding_episodes"]
    kind = f"{here['cpu']} ({here['torch_cpu_capability']})"
    assert rows[rows.seed == 1].trained_on.iloc[0] == f"{kind} (its last save)"
    assert rows.cpu_kind.unique().tolist() == [kind]
