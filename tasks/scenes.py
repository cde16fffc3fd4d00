"""Pictures of a task's state: one RGB frame (H, W, 3) uint8 per state, drawn without touching
the simulation's dynamics and without a random number.

- `D3ILScene`: D3IL's Panda Avoiding scene through MuJoCo's offscreen renderer. A state row of
  `D3ILPhysics` is written into a private MjData (`mj_setState` + `mj_forward`, which only
  recomputes positions), so drawing never steps the batch the rollouts use. Cameras: `top` (a
  fixed camera looking straight down on the obstacles, y up the image) and D3IL's own two,
  `rgbd_cage` and `bp_cam`; the arm's translucent links are drawn by D3IL's cameras and, on
  request, by the top one. The TCP trail is drawn as small spheres in the colour of the handle
  active when the TCP was there.
- `PushTScene`: gym-pusht's own drawing (the T, the goal, the agent) of a stored pose, with the
  agent's trail in handle colours.
- `TopDownScene`: a 2-D picture (matplotlib) of the Avoiding course and the trail, for the
  point-mass backend and any task without a renderer of its own.

MuJoCo picks its GL platform when the mujoco module is first imported; `choose_gl_backend`
runs before that import: EGL by default, OSMesa where only OSMesa is installed.
"""

from __future__ import annotations

import copy
import ctypes.util
import os
import sys

import numpy as np

# Handle colours (RGB 0-255): tab10, so trails match the report's 2-D figures.
HANDLE_COLOURS = np.array([
    [31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189],
    [140, 86, 75], [227, 119, 194], [127, 127, 127], [188, 189, 34], [23, 190, 207],
], dtype=np.uint8)
CAMERAS = ("top", "rgbd_cage", "bp_cam")
HIDDEN_GROUP = 3  # MuJoCo's default visual options draw geom groups 0-2 only
_BOUND = "mujoco.rendering.classic.gl_context"  # the module that reads MUJOCO_GL once, at import
GL_FIX = ("install EGL (apt-get install -y libegl1 libegl-mesa0 libgl1) or OSMesa (apt-get install -y "
          "libosmesa6) and set MUJOCO_GL=egl or MUJOCO_GL=osmesa")


class RenderError(RuntimeError):
    """A frame cannot be drawn on this machine (no usable GL platform)."""


def handle_colour(handle: int) -> np.ndarray:
    return HANDLE_COLOURS[int(handle) % len(HANDLE_COLOURS)]


def choose_gl_backend() -> str:
    """MUJOCO_GL for offscreen rendering: the user's choice if set, else EGL, else OSMesa where only
    OSMesa is installed. Takes effect only before mujoco is first imported (the CLI's entry and the
    test suite call it first); afterwards it checks that the platform mujoco bound is a headless one."""
    chosen = os.environ.get("MUJOCO_GL", "").strip().lower()
    if not chosen:
        headless_osmesa = ctypes.util.find_library("EGL") is None and ctypes.util.find_library("OSMesa") is not None
        chosen = "osmesa" if headless_osmesa else "egl"
        if _BOUND not in sys.modules:
            os.environ["MUJOCO_GL"] = chosen
    if chosen not in ("egl", "osmesa", "glfw"):
        raise RenderError(f"MUJOCO_GL={chosen} is not a GL platform MuJoCo renders with (egl, osmesa, glfw); {GL_FIX}")
    bound = getattr(sys.modules.get(_BOUND), "_MUJOCO_GL", None)
    if bound is not None and (bound or "glfw") != chosen:
        raise RenderError(f"mujoco was imported with MUJOCO_GL={bound or 'unset (glfw)'} before rendering was "
                          f"set up; set MUJOCO_GL={chosen} before starting Python")
    return chosen


class D3ILScene:
    """Frames of `D3ILPhysics` state rows from one camera."""

    TOP_LOOKAT = (0.5, 0.03, 0.0)  # the middle of the course (start y -0.28, finish line 0.35)
    TOP_DISTANCE = 1.2
    TRAIL_RADIUS = 0.006

    def __init__(self, physics, width: int = 640, height: int = 480, camera: str = "top",
                 links: bool | None = None):
        if camera not in CAMERAS:
            raise ValueError(f"camera must be one of {', '.join(CAMERAS)}, got '{camera}'")
        backend = choose_gl_backend()
        import mujoco

        self._mj = mujoco
        self.physics = physics
        # A copy for drawing: D3IL's colliding link meshes (contype 1) duplicate its visual ones and
        # would double the triangles a software rasteriser draws; they move to a hidden group here.
        self.model = copy.copy(physics.model)
        mesh = self.model.geom_type == mujoco.mjtGeom.mjGEOM_MESH
        colliding = (self.model.geom_contype != 0) | (self.model.geom_conaffinity != 0)
        self.model.geom_group[mesh & colliding] = HIDDEN_GROUP
        # D3IL draws the arm's links at 10% opacity; seen from above they hide nothing and cost a software
        # rasteriser most of a frame, so the top camera leaves them out unless asked (hand, rod and
        # fingers always show).
        self.links = camera != "top" if links is None else bool(links)
        if not self.links:
            body_names = [self.model.body(int(b)).name for b in self.model.geom_bodyid]
            arm = np.array([name.startswith("panda_link") for name in body_names])
            self.model.geom_group[mesh & arm] = HIDDEN_GROUP
        self.data = mujoco.MjData(self.model)
        self.width, self.height = int(width), int(height)
        self.model.vis.global_.offwidth = max(self.model.vis.global_.offwidth, self.width)
        self.model.vis.global_.offheight = max(self.model.vis.global_.offheight, self.height)
        try:
            self.renderer = mujoco.Renderer(self.model, self.height, self.width)
        except Exception as exc:  # mujoco raises RuntimeError, PyOpenGL its own errors
            reason = str(exc).strip().splitlines()[-1][:200] if str(exc).strip() else type(exc).__name__
            raise RenderError(f"cannot open an offscreen OpenGL context with MUJOCO_GL={backend} ({reason}); "
                              f"{GL_FIX}") from None
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION):
            self.renderer.scene.flags[flag] = 0  # software rasterisers pay most for these
        if camera == "top":
            cam = mujoco.MjvCamera()
            cam.type = mujoco.mjtCamera.mjCAMERA_FREE
            cam.lookat[:] = self.TOP_LOOKAT
            cam.distance = self.TOP_DISTANCE
            cam.azimuth, cam.elevation = 90.0, -90.0  # straight down, y (toward the finish) up the image
            self.camera = cam
        else:
            self.camera = CAMERAS.index(camera) - 1  # D3IL's cameras are the model's cameras 0 and 1

    def close(self) -> None:
        self.renderer.close()

    def _set(self, row: np.ndarray) -> None:
        mj, lay = self._mj, self.physics.layout
        mj.mj_setState(self.model, self.data, np.asarray(row[: lay.n_mj], dtype=np.float64),
                       mj.mjtState.mjSTATE_INTEGRATION)
        mj.mj_forward(self.model, self.data)

    def frame(self, row: np.ndarray, trail_xy: np.ndarray | None = None,
              trail_handles: np.ndarray | None = None) -> np.ndarray:
        """The picture of one state row, with the TCP trail (T, 2) coloured by trail_handles (T,)."""
        self._set(row)
        self.renderer.update_scene(self.data, camera=self.camera)
        if trail_xy is not None and len(trail_xy):
            self._add_trail(np.asarray(trail_xy), np.zeros(len(trail_xy), dtype=np.int64)
                            if trail_handles is None else np.asarray(trail_handles))
        return self.renderer.render().copy()

    def _add_trail(self, xy: np.ndarray, handles: np.ndarray) -> None:
        mj, scene = self._mj, self.renderer.scene
        z = self.physics.start_z
        size = np.array([self.TRAIL_RADIUS, 0.0, 0.0])
        eye = np.eye(3).reshape(-1)
        for (x, y), h in zip(xy[-(scene.maxgeom - scene.ngeom):], handles[-(scene.maxgeom - scene.ngeom):],
                             strict=True):
            rgba = np.r_[handle_colour(h) / 255.0, 1.0].astype(np.float32)
            mj.mjv_initGeom(scene.geoms[scene.ngeom], mj.mjtGeom.mjGEOM_SPHERE, size,
                            np.array([x, y, z]), eye, rgba)
            scene.ngeom += 1

    def project(self, points: np.ndarray) -> np.ndarray:
        """(n, 2) pixel (column, row) of world points (n, 3) in the last rendered camera view."""
        scene = self.renderer.scene
        cam = self._mj.mjv_averageCamera(scene.camera[0], scene.camera[1])  # the view drawn without stereo
        pos, fwd, up = (np.asarray(v, dtype=np.float64) for v in (cam.pos, cam.forward, cam.up))
        right = np.cross(fwd, up)
        rel = np.asarray(points, dtype=np.float64) - pos
        depth = rel @ fwd
        x = (rel @ right) * cam.frustum_near / depth
        y = (rel @ up) * cam.frustum_near / depth
        half_width = 0.5 * cam.frustum_width if cam.frustum_width else \
            0.5 * (cam.frustum_top - cam.frustum_bottom) * self.width / self.height
        col = (x - (cam.frustum_center - half_width)) / (2 * half_width) * self.width
        row = (cam.frustum_top - y) / (cam.frustum_top - cam.frustum_bottom) * self.height
        return np.stack([col, row], axis=1)


class PushTScene:
    """gym-pusht's picture of a stored PushT pose (agent xy, block x, y, angle)."""

    TRAIL_RADIUS = 3

    def __init__(self, width: int = 512, height: int = 512):
        from tasks.pusht import make_simulator

        self.width, self.height = int(width), int(height)
        self.sim = make_simulator()
        self.sim.reset(seed=0)  # builds the space; every frame then sets the pose it draws

    def close(self) -> None:
        self.sim.close()

    def frame(self, agent_xy: np.ndarray, block: np.ndarray, trail_xy: np.ndarray | None = None,
              trail_handles: np.ndarray | None = None) -> np.ndarray:
        import cv2
        import pygame
        import pymunk.pygame_util

        sim = self.sim
        sim.agent.position = tuple(float(v) for v in agent_xy)
        # the angle first: pymunk turns a body about its centre of gravity, which would move the
        # stored position (the body origin) if it were set first
        sim.block.angle = float(block[2])
        sim.block.position = (float(block[0]), float(block[1]))
        for body in (sim.agent, sim.block):  # shapes cache their world vertices until reindexed
            sim.space.reindex_shapes_for_body(body)
        screen = sim._draw()
        if trail_xy is not None and len(trail_xy):
            handles = np.zeros(len(trail_xy), dtype=np.int64) if trail_handles is None else trail_handles
            for (x, y), h in zip(np.asarray(trail_xy), np.asarray(handles), strict=True):
                centre = pymunk.pygame_util.to_pygame((float(x), float(y)), screen)
                pygame.draw.circle(screen, tuple(int(c) for c in handle_colour(h)), centre, self.TRAIL_RADIUS)
        img = np.transpose(np.array(pygame.surfarray.pixels3d(screen)), axes=(1, 0, 2))
        return np.ascontiguousarray(cv2.resize(img, (self.width, self.height), interpolation=cv2.INTER_AREA))


class TopDownScene:
    """A 2-D picture of the Avoiding course (obstacles, finish line) with the TCP and its trail."""

    def __init__(self, l3_radius: float = 0.025, width: int = 640, height: int = 480):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.patches import Circle

        from tasks.avoiding import SUCCESS_Y
        from tasks.avoiding_scene import obstacle_table

        self.width, self.height = int(width), int(height)
        dpi = 100
        self.fig = Figure(figsize=(self.width / dpi, self.height / dpi), dpi=dpi)
        FigureCanvasAgg(self.fig)  # drawn offscreen, whatever matplotlib backend the process uses
        ax = self.fig.add_axes((0.0, 0.0, 1.0, 1.0))
        ax.set_xlim(0.15, 0.85)
        ax.set_ylim(-0.33, 0.40)
        ax.set_aspect("equal", adjustable="box")
        ax.axis("off")
        ax.axhline(SUCCESS_Y, color="tab:green", lw=3, alpha=0.5)
        for _, x, y, radius, _ in obstacle_table(l3_radius):
            ax.add_patch(Circle((x, y), radius, color="tab:red"))
        self.trail = ax.scatter([], [], s=9)
        (self.tcp,) = ax.plot([], [], "o", color="black", ms=7)
        self.ax = ax
        self.fig.canvas.draw()  # the first draw lays out the axes; frames redraw only the artists

    def close(self) -> None:
        self.fig.clear()

    def frame(self, tcp_xy: np.ndarray, trail_xy: np.ndarray | None = None,
              trail_handles: np.ndarray | None = None) -> np.ndarray:
        trail = np.zeros((0, 2)) if trail_xy is None or not len(trail_xy) else np.asarray(trail_xy)
        handles = np.zeros(len(trail), dtype=np.int64) if trail_handles is None else np.asarray(trail_handles)
        self.trail.set_offsets(trail)
        self.trail.set_facecolor(HANDLE_COLOURS[handles % len(HANDLE_COLOURS)] / 255.0 if len(trail) else "none")
        self.tcp.set_data([tcp_xy[0]], [tcp_xy[1]])
        self.fig.canvas.draw()
        return np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()


class CrossingScene:
    """The crossing diagnostic's integration paths (x, y per Euler step), drawn up to a flow step."""

    def __init__(self, paths, width: int = 320, height: int = 320):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        from tasks.crossing import SOURCES, TARGETS

        self.width, self.height = int(width), int(height)
        dpi = 100
        self.fig = Figure(figsize=(self.width / dpi, self.height / dpi), dpi=dpi)
        FigureCanvasAgg(self.fig)
        ax = self.fig.add_axes((0.0, 0.0, 1.0, 1.0))
        ax.set_xlim(-1.8, 1.8)
        ax.set_ylim(-1.8, 1.8)
        ax.axis("off")
        ax.scatter(SOURCES[:, 0], SOURCES[:, 1], marker="s", c="k", s=30)
        ax.scatter(TARGETS[:, 0], TARGETS[:, 1], marker="*", c="k", s=60)
        self.lines = []
        for (handle, _), p in paths.groupby(["handle", "sample"], sort=True):
            p = p.sort_values("step")
            colour = HANDLE_COLOURS[int(handle) % len(HANDLE_COLOURS)] / 255.0 if handle >= 0 else (0.4, 0.4, 0.4)
            (line,) = ax.plot([], [], color=colour, lw=0.8, alpha=0.7)
            self.lines.append((line, p.x.to_numpy(), p.y.to_numpy()))
        self.fig.canvas.draw()

    def close(self) -> None:
        self.fig.clear()

    def frame(self, step: int) -> np.ndarray:
        for line, x, y in self.lines:
            line.set_data(x[: step + 1], y[: step + 1])
        self.fig.canvas.draw()
        return np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()


class PositionScene:
    """The trail of a task's positions (the POSITION part of its observations) in fixed bounds, for a task
    without a renderer of its own; the latest position is a black dot."""

    def __init__(self, bounds, width: int = 320, height: int = 320):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        (x0, x1), (y0, y1) = bounds
        self.width, self.height = int(width), int(height)
        dpi = 100
        self.fig = Figure(figsize=(self.width / dpi, self.height / dpi), dpi=dpi)
        FigureCanvasAgg(self.fig)
        ax = self.fig.add_axes((0.0, 0.0, 1.0, 1.0))
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.axis("off")
        self.trail = ax.scatter([], [], s=9)
        (self.head,) = ax.plot([], [], "o", color="black", ms=6)
        self.fig.canvas.draw()

    def close(self) -> None:
        self.fig.clear()

    def frame(self, trail_xy: np.ndarray, trail_handles: np.ndarray | None = None) -> np.ndarray:
        trail = np.asarray(trail_xy, dtype=np.float64).reshape(-1, 2)
        handles = np.zeros(len(trail), dtype=np.int64) if trail_handles is None else np.asarray(trail_handles)
        self.trail.set_offsets(trail)
        self.trail.set_facecolor(HANDLE_COLOURS[handles % len(HANDLE_COLOURS)] / 255.0 if len(trail) else "none")
        self.head.set_data(trail[-1:, 0], trail[-1:, 1])
        self.fig.canvas.draw()
        return np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()
