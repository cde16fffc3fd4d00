"""The `slfm` command end to end on the crossing diagnostic, with tiny settings."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pyarrow.parquet as pq
import pytest
from cli_errors import single_error
from typer.testing import CliRunner

from slfm_cli.cli import app

VENV_BIN = Path(sys.executable).parent
TINY = ["--epochs", "2", "--set", "model.width=16", "--set", "model.depth=1", "--set", "data.n_samples=128",
        "--set", "train.batch_size=64", "--no-progress"]
METHODS = ("slfm", "slfm-nolift", "fm")
runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args])


def ok(result):
    assert result.exit_code == 0, result.output
    return result


def train_and_deploy(root: Path, method: str, results: Path):
    run = root / f"run-{method}"
    ok(invoke("train", "--task", "crossing", "--method", method, "--seed", 1, "--out", run, *TINY))
    ok(invoke("deploy", "--checkpoint", run, "--out", results, "--samples", 64, "--paths", 4,
              "--no-progress"))
    return run


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    results = root / "results"
    dirs = {m: train_and_deploy(root, m, results) for m in METHODS}
    return root, results, dirs


def tmp_files(*dirs):
    return [p for d in dirs if Path(d).exists() for p in Path(d).rglob("*.tmp")]


def test_train_deploy_report(runs, tmp_path):
    root, results, dirs = runs
    for method, run in dirs.items():
        assert {"model.safetensors", "train_state.pt", "train_log.parquet"} <= {p.name for p in run.iterdir()}
        for kind in ("samples", "paths"):
            assert (results / f"crossing_{kind}-{method}-s1.parquet").exists()
    out = ok(invoke("report", results)).output
    report = (results / "report.md").read_text()
    assert report.startswith("# slfm report") and "## Crossing-flow diagnostic" in report
    for method in METHODS:
        assert f"| {method} | 1 |" in report
    assert report in out
    assert (results / "crossing_paths.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # --out puts the report elsewhere; the train logs next to the results are not tables of results
    ok(invoke("report", results, root / "run-fm", "--out", tmp_path))
    assert (tmp_path / "report.md").read_text() == report
    assert (tmp_path / "crossing_paths.png").exists()
    assert not tmp_files(results, tmp_path)


def test_deployed_tables(runs):
    _, results, dirs = runs
    samples = pd.read_parquet(results / "crossing_samples-slfm-s1.parquet")
    assert set(samples.kind) == {"free", "forced", "target_a", "target_b"}
    assert len(samples[samples.kind == "forced"]) == 2 * 64 and (samples.method == "slfm").all()
    forced = samples[samples.kind == "forced"]
    assert sorted(forced.handle.unique()) == [0, 1]
    fm = pd.read_parquet(results / "crossing_samples-fm-s1.parquet")
    assert "forced" not in set(fm.kind) and (fm[fm.kind == "free"].handle == -1).all()
    paths = pd.read_parquet(results / "crossing_paths-slfm-s1.parquet")
    assert paths.step.max() == 10 and paths["sample"].max() == 3


def test_parquet_metadata(runs):
    from slfm_cli.core.checkpoint import load

    _, results, dirs = runs
    for method in METHODS:
        cfg = load(dirs[method]).cfg
        for kind in ("samples", "paths"):
            schema = pq.read_schema(results / f"crossing_{kind}-{method}-s1.parquet")
            meta = json.loads(schema.metadata[b"slfm"])
            assert meta["kind"] == f"crossing_{kind}"
            assert meta["config"] == json.loads(cfg.to_json())
            assert meta["config"]["method"] == method and meta["config"]["model"]["width"] == 16
            assert isinstance(meta["commit"], str) and meta["commit"]
            assert {"torch", "numpy", "pandas", "pyarrow"} <= set(meta["versions"])
            assert meta["eval_seed"] == 1 and meta["checkpoint"] == str(dirs[method])
        log_meta = json.loads(pq.read_schema(dirs[method] / "train_log.parquet").metadata[b"slfm"])
        assert log_meta["kind"] == "train_log" and log_meta["config"] == json.loads(cfg.to_json())


def test_rerun_gives_identical_tables(runs, tmp_path):
    _, results, _ = runs
    again = tmp_path / "results"
    for method in METHODS:
        train_and_deploy(tmp_path, method, again)
        for kind in ("samples", "paths"):
            name = f"crossing_{kind}-{method}-s1.parquet"
            pd.testing.assert_frame_equal(pd.read_parquet(results / name), pd.read_parquet(again / name))


def test_deploy_seed_changes_samples(runs, tmp_path):
    _, results, dirs = runs
    ok(invoke("deploy", "--checkpoint", dirs["slfm"], "--out", tmp_path, "--samples", 64, "--seed", 9))
    a = pd.read_parquet(results / "crossing_samples-slfm-s1.parquet")
    b = pd.read_parquet(tmp_path / "crossing_samples-slfm-s1-e9.parquet")  # the eval seed is in the name
    assert not a[a.kind == "free"].a_x.equals(b[b.kind == "free"].a_x)


@pytest.mark.parametrize("args,needle", [
    (["--task", "nosuch"], "unknown task 'nosuch'"),
    (["--method", "flow"], "unknown method 'flow'"),
    (["--preset", "gpu"], "unknown preset 'gpu'"),
    (["--config", "/nonexistent/slfm.toml"], "config file not found"),
    (["--set", "model.width"], "--set expects section.key=value"),
    (["--set", "width=3"], "--set expects section.key=value"),
    (["--set", "model.nosuch=3"], "unknown config key 'model.nosuch'"),
    (["--set", "loss.alpha=2"], "loss.alpha"),
    (["--set", "data.action_chunk=2", "--set", "data.execute_steps=3"], "execute_steps"),
])
def test_train_errors(tmp_path, args, needle):
    out = tmp_path / "run"
    single_error(invoke("train", "--out", out, *TINY, *args), needle)
    assert not out.exists() or not any(out.iterdir())


def test_bad_toml_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[model\n")
    single_error(invoke("train", "--out", tmp_path / "run", "--config", bad, *TINY), "not valid TOML")


def test_train_refuses_to_overwrite(runs):
    _, _, dirs = runs
    before = (dirs["fm"] / "model.safetensors").read_bytes()
    single_error(invoke("train", "--method", "fm", "--out", dirs["fm"], *TINY), "already holds a checkpoint")
    assert (dirs["fm"] / "model.safetensors").read_bytes() == before


def test_deploy_errors(runs, tmp_path):
    _, _, dirs = runs
    out = tmp_path / "out"
    single_error(invoke("deploy", "--checkpoint", tmp_path / "missing", "--out", out), "checkpoint not found")
    broken = tmp_path / "broken"
    broken.mkdir()
    blob = (dirs["slfm"] / "model.safetensors").read_bytes()
    (broken / "model.safetensors").write_bytes(blob[: len(blob) // 2])
    single_error(invoke("deploy", "--checkpoint", broken, "--out", out), "truncated or corrupt")
    single_error(invoke("deploy", "--checkpoint", dirs["slfm"], "--out", out, "--task", "avoiding"),
                 "'crossing'", "'avoiding'")
    single_error(invoke("deploy", "--checkpoint", dirs["slfm"], "--out", out, "--samples", 0), "--samples")
    assert not out.exists() or not any(out.iterdir())  # nothing half-written
    assert not tmp_files(out, broken, tmp_path)


def test_report_errors(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    single_error(invoke("report", empty), "no slfm result tables")
    single_error(invoke("report", tmp_path / "missing"), "folder not found")
    (empty / "junk.parquet").write_bytes(b"PAR1 not really")
    single_error(invoke("report", empty), "junk.parquet")  # an unreadable table is named, never skipped
    assert sorted(p.name for p in empty.iterdir()) == ["junk.parquet"]


def test_failed_table_write_leaves_previous_file(tmp_path, monkeypatch):
    from slfm_cli.core import tables

    target = tmp_path / "t.parquet"
    tables.write_table(pd.DataFrame({"x": [1, 2]}), target, "demo")

    def broken(table, where, **kw):
        Path(where).write_bytes(b"half")
        raise OSError("disk full")

    monkeypatch.setattr(tables.pq, "write_table", broken)
    with pytest.raises(OSError, match="disk full"):
        tables.write_table(pd.DataFrame({"x": [3]}), target, "demo")
    assert tables.read_table(target)[0].x.tolist() == [1, 2]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.parquet"]


def test_unknown_variant_is_an_error_line(tmp_path):
    single_error(invoke("train", "--out", tmp_path / "run", *TINY, "--set", "data.variant=nosuch"), "variant")


def test_wrongly_typed_set_is_an_error_line(tmp_path):
    single_error(invoke("train", "--out", tmp_path / "run", *TINY, "--set", "model.width=abc"), "width")


def test_zero_epochs_is_refused(tmp_path):
    args = [a for a in TINY if a != "--epochs" and a != "2"]
    result = invoke("train", "--out", tmp_path / "run", *args, "--set", "train.epochs=1", "--epochs", 0)
    single_error(result, "epochs")


def test_help_and_light_import():
    env = {**os.environ, "COLUMNS": "120"}
    help_ = subprocess.run([str(VENV_BIN / "slfm"), "--help"], capture_output=True, text=True, env=env,
                           timeout=60)
    assert help_.returncode == 0, help_.stderr
    for command in ("train", "deploy", "report"):
        assert command in help_.stdout
    probe = subprocess.run([sys.executable, "-c", "import sys, slfm_cli.cli; print('torch' in sys.modules)"],
                           capture_output=True, text=True, timeout=60)
    assert probe.returncode == 0 and probe.stdout.strip() == "False", probe.stderr
