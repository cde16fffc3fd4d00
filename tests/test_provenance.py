import shutil
import subprocess

import pytest

from slfm_cli.core.provenance import git_commit

pytestmark = pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")


def _git(root, *args):
    subprocess.run(["git", *args], cwd=root, check=True, capture_output=True)


def test_dirty_means_code_not_results(tmp_path):
    (tmp_path / "results").mkdir()
    (tmp_path / "code.py").write_text("a = 1\n")
    (tmp_path / "results" / "table.txt").write_text("old\n")
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "add", ".")
    _git(tmp_path, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "x")
    head = git_commit.__wrapped__(tmp_path)
    assert len(head) == 40 and not head.endswith("-dirty")
    (tmp_path / "results" / "table.txt").write_text("new\n")
    assert git_commit.__wrapped__(tmp_path) == head
    (tmp_path / "code.py").write_text("a = 2\n")
    assert git_commit.__wrapped__(tmp_path) == head + "-dirty"


def test_outside_a_checkout(tmp_path):
    assert git_commit.__wrapped__(tmp_path) == "unknown"


def test_stamp_names_the_machine_kernels_dispatch_on():
    import torch

    from slfm_cli.core.provenance import stamp

    got = stamp()["machine"]
    assert got["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability() and got["cpu"]
