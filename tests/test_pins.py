"""The packages a benchmark number depends on are pinned exactly, installed at the pin, and stamped."""

from __future__ import annotations

import re
import tomllib
from importlib import metadata
from pathlib import Path

import pytest

from slfm_cli.core.provenance import PACKAGES, PINNED, stamp

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


def pins() -> dict[str, str]:
    found = {}
    for requirement in tomllib.loads(PYPROJECT.read_text())["project"]["dependencies"]:
        match = re.fullmatch(r"([A-Za-z0-9_.-]+)==([0-9][A-Za-z0-9.]*)", requirement.replace(" ", ""))
        if match:
            found[match.group(1).lower()] = match.group(2)
    return found


@pytest.mark.parametrize("name", PINNED)
def test_every_simulator_and_torch_is_pinned_and_installed_at_its_pin(name):
    assert name in pins(), f"{name} is not pinned with == in pyproject.toml"
    installed = metadata.version(name).split("+")[0]  # torch's CPU wheel says 2.13.0+cpu
    assert installed == pins()[name]


def test_every_table_records_the_pinned_versions():
    versions = stamp()["versions"]
    assert set(PINNED) <= set(PACKAGES) == set(versions)
    assert all(versions[name] != "absent" for name in PINNED)
