"""Choose MuJoCo's headless GL platform before any test module imports mujoco (it reads MUJOCO_GL once);
run the tests' networks (all small) on one torch thread, as the commands do (slfm_cli/core/threads.py);
the fixtures several modules share."""

import pytest
import torch

from tasks.scenes import RenderError, choose_gl_backend

try:
    choose_gl_backend()
except RenderError:
    pass  # the rendering tests report it; nothing else draws

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def physics():
    """The point-mass Avoiding physics on both cores (a module may override it)."""
    from tasks.avoiding_pointmass import PointMassPhysics

    physics = PointMassPhysics(nthread=2)
    yield physics
    physics.close()


@pytest.fixture
def sweep_jobs(monkeypatch):
    """The jobs `slfm sweep` hands to its runner, captured instead of run (each reported as finished)."""
    jobs = []

    def fake_sweep(given, workers=2, address=None, cpus_per_job=1.0):
        jobs.extend(given)
        return {str(job.run_dir): [0] for job in given}

    monkeypatch.setattr("slfm_cli.sweep.sweep", fake_sweep)
    return jobs
