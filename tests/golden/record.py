"""Record the golden tables of tiny seeded runs: every evaluation command on every built-in task, on the
built-in data (no data files). tests/test_golden_tables.py regenerates them and compares the rows.

    .venv/bin/python tests/golden/record.py      # rewrites tests/golden/*.parquet and machine.json

Re-record only when a change to the tables is intended, and say so in the commit."""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
TINY = {"avoiding": ["--set", "data.source=scripted", "--set", "data.n_demos=24", "--set", "env.backend=pointmass",
                     "--set", "model.width=16", "--set", "model.depth=1", "--set", "model.head_depth=0",
                     "--set", "model.n_steps=2", "--set", "train.batch_size=256", "--epochs", "2"],
        "pusht": ["--set", "data.source=scripted", "--set", "data.n_demos=6", "--set", "model.width=32",
                  "--set", "model.depth=1", "--set", "model.head_depth=0", "--set", "train.batch_size=128",
                  "--epochs", "2"],
        "crossing": ["--set", "model.width=16", "--set", "model.depth=1", "--set", "data.n_samples=256",
                     "--epochs", "3"]}
# (name of the golden table, the command after `slfm`) per task; {run} is the run folder, {out} the output
COMMANDS = {
    "avoiding": [
        ("avoiding_episodes-slfm-s0.parquet", "deploy --checkpoint {run}/slfm --out {out} --episodes 24"),
        ("avoiding_steps-slfm-s0.parquet", None),
        ("avoiding_episodes-fm-s0.parquet", "deploy --checkpoint {run}/fm --out {out} --episodes 24"),
        ("avoiding_interventions-slfm-s0.parquet", "intervene --checkpoint {run}/slfm --out {out} --states 4"),
        ("avoiding_interventions-fm-s0-depth.parquet",
         "intervene --checkpoint {run}/fm --out {out} --states 4 --decision depth --depths=-0.15,0.03"),
        ("avoiding_interventions-slfm-s0-depth.parquet",
         "intervene --checkpoint {run}/slfm --out {out} --states 4 --decision depth --depths=-0.15,0.03"),
        ("avoiding_control-slfm-s0-slots2-fit0-1.parquet",
         "control --checkpoint {run}/slfm --out {out} --targets 000,012,101 --slots 2 --fit-episodes 0-1"),
        ("avoiding_control-fm-s0-slots2-via-noise-codebook-fit0-1.parquet",
         "control --checkpoint {run}/fm --out {out} --targets 000,012,101 --slots 2 --fit-episodes 0-1 "
         "--interface noise"),
    ],
    "pusht": [
        ("pusht_episodes-slfm-s0.parquet", "deploy --checkpoint {run}/slfm --out {out} --episodes 4"),
        ("pusht_steps-slfm-s0.parquet", None),
        ("pusht_interventions-slfm-s0.parquet",
         "intervene --checkpoint {run}/slfm --out {out} --states 2 --near 150 --window 2"),
        ("pusht_interventions-fm-s0.parquet",
         "intervene --checkpoint {run}/fm --out {out} --states 2 --near 150 --window 2"),
    ],
    "crossing": [
        ("crossing_samples-slfm-s0.parquet", "deploy --checkpoint {run}/slfm --out {out} --samples 64 --paths 4"),
        ("crossing_paths-slfm-s0.parquet", None),
    ],
}


def train_runs(root: Path, task: str, runner, app) -> None:
    for method in ("slfm", "fm"):
        result = runner.invoke(app, ["train", "--task", task, "--method", method, *TINY[task], "--out",
                                     str(root / method), "--no-progress"])
        assert result.exit_code == 0, result.output


def run_commands(root: Path, out: Path, task: str, runner, app) -> None:
    for _, command in COMMANDS[task]:
        if command is None:
            continue
        args = command.format(run=root, out=out).split()
        if args[0] in ("deploy", "intervene"):
            args.append("--no-progress")
        result = runner.invoke(app, args)
        assert result.exit_code == 0, (command, result.output)


def main() -> None:
    sys.path.insert(0, str(HERE.parents[1]))
    from typer.testing import CliRunner

    from slfm_cli.cli import app
    from slfm_cli.core.provenance import machine

    runner = CliRunner()
    with tempfile.TemporaryDirectory() as tmp:
        for task in COMMANDS:
            root, out = Path(tmp) / task / "runs", Path(tmp) / task / "out"
            train_runs(root, task, runner, app)
            run_commands(root, out, task, runner, app)
            for name, _ in COMMANDS[task]:
                shutil.copy(out / name, HERE / name)
    (HERE / "machine.json").write_text(json.dumps(machine(), sort_keys=True) + "\n")


if __name__ == "__main__":
    main()
