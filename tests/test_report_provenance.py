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
