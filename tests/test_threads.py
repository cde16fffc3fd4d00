"""Thread defaults (slfm_cli/core/threads.py): one thread for a small network, the core share of a job for a
larger one, a number given in train.threads always; the sweep's workers divide the cores; a training run and
a loaded checkpoint use what the rule chose, and the choice changes no table."""

from __future__ import annotations

import os

import pytest
import torch

from slfm_cli.core import threads
from slfm_cli.core.threads import SMALL_NETWORK_WEIGHTS, choose_threads


@pytest.fixture(autouse=True)
def keep_torch_threads():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


@pytest.fixture
def eight_cores(monkeypatch):
    monkeypatch.setattr(threads, "available_cores", lambda: 8)
    monkeypatch.delenv(threads.JOBS_ENV, raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)


def test_a_number_given_is_used_whatever_the_network(eight_cores):
    assert choose_threads(3, 10) == 3 and choose_threads(3, 10 * SMALL_NETWORK_WEIGHTS) == 3


def test_a_small_network_gets_one_thread_and_a_large_one_its_share_of_the_cores(eight_cores, monkeypatch):
    assert choose_threads(0, SMALL_NETWORK_WEIGHTS - 1) == 1
    assert choose_threads(0, SMALL_NETWORK_WEIGHTS) == 8
    monkeypatch.setenv(threads.JOBS_ENV, "3")  # three jobs started together: 8 // 3 cores each
    assert choose_threads(0, SMALL_NETWORK_WEIGHTS) == 2
    monkeypatch.setenv(threads.JOBS_ENV, "16")  # more jobs than cores: still one thread each
    assert choose_threads(0, SMALL_NETWORK_WEIGHTS) == 1
    monkeypatch.setenv(threads.JOBS_ENV, "two")  # not a number: one job
    assert choose_threads(0, SMALL_NETWORK_WEIGHTS) == 8


def test_a_schedulers_omp_num_threads_caps_the_share(eight_cores, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "2")
    assert choose_threads(0, SMALL_NETWORK_WEIGHTS) == 2
    monkeypatch.setenv("OMP_NUM_THREADS", "32")  # a cap above the share is no reason for more threads
    assert choose_threads(0, SMALL_NETWORK_WEIGHTS) == 8


def test_the_available_cores_are_the_affinity_of_the_process():
    assert threads.available_cores() <= len(os.sched_getaffinity(0))


def test_the_sweeps_workers_divide_the_cores(monkeypatch):
    from slfm_cli import sweep

    monkeypatch.delenv(threads.JOBS_ENV, raising=False)
    sweep._share_cores(4)  # what each pool worker runs first
    assert os.environ[threads.JOBS_ENV] == "4"
    monkeypatch.delenv(threads.JOBS_ENV)


def test_training_and_loading_a_small_network_run_on_one_thread(tmp_path):
    from tiny import train_avoiding

    from tasks.registry import load_checkpoint

    torch.set_num_threads(2)
    run = train_avoiding(tmp_path, methods=("slfm",))["slfm"]  # train.threads = 0: the rule's choice
    assert torch.get_num_threads() == 1
    torch.set_num_threads(2)
    load_checkpoint(run)
    assert torch.get_num_threads() == 1
