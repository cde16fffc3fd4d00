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
