"""D3IL's Avoiding environment: the Franka Panda with its rod, driven by D3IL's Cartesian IK.

Written from the facts in `shared/research/d3il-avoiding.md` (equation numbers E1-E24 below
refer to it); D3IL's own model files (MJCF and meshes) are read from the data root, never
copied. Batched: N episodes advance together, the IK runs vectorised in numpy over the N
episodes and MuJoCo steps them on `mujoco.batch` threads.

What one env step does (the order matters for agreement with D3IL, spec section 6.2):
1. the *check* instant: the TCP and the rod contacts that the previous physics step left
   in MjData (they describe the state before that step) decide success and collision, and
   the observation is that TCP as float32;
2. the IK (E6-E13) computes the 35 joint targets of the step from its own joint vector
   `q_ik` and the setpoint alone, so it runs before any physics;
3. 35 physics steps, each with the joint PD plus bias torques (E14) and the gripper law
   (E15) evaluated from the joint state and the bias force of the previous physics step;
4. the TCP after the step labels the route.

State of one episode, one float64 row: the mjSTATE_INTEGRATION vector that `mujoco.batch`
keeps per simulation, then `q_ik` (7), and what the last physics step left behind and the
next one reads: the TCP position (3), `qfrc_bias` of the arm joints (7) and the rod-obstacle
contact flag (1). A restored row therefore continues bit for bit.
"""

from __future__ import annotations

import hashlib
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
from mujoco import batch as mj_batch

from slfm_cli.core.data import DataError
from slfm_cli.core.files import FileRefused, read_regular_file
from tasks.avoiding_scene import BackendStep, obstacle_table, reset_by_mujoco, warnings_held
from tasks.d3il_ik import joint_targets

# Model files below the data root's d3il/models/ and the SHA-256 of D3IL's released bytes
# (ALRhub/d3il 0046bec): a different file is a different benchmark.
MODEL_FILES = {
    "mj/surroundings/base.xml": "979df1124c656fd0549ceac2ae7b7d9d9ec782388a85de6a9d65e895b4c5fb0a",
    "mujoco/surroundings/lab_surrounding.xml": "24dce1bd9866e50816561d348854aec23b8ecb76244d9274c83607e229d3a7bf",
    "mj/robot/panda_rod_invisible.xml": "e1647838437f478735ef435a62c9c4f615298883f2f4e3c123fa5649f58c5fcf",
    "mj/robot/assets/link0v.stl": "e9ac6325d6052a757209027d31ae24b8b38765e3e299fde12817ee829fa75614",
    "mj/robot/assets/link1v.stl": "979fce9c9b8a75b0db08e5c495f107ce9ffa6fb74868a104f988caba27b27b68",
    "mj/robot/assets/link2v.stl": "ab70e8dabfc8fe962490deece99f47c68cb3b163140b7cd039d74eb0d30505fb",
    "mj/robot/assets/link3v.stl": "cf116c18989e7407ac6165d4075bce3c29aef56cca20dcb47c4d5fc381b093f6",
    "mj/robot/assets/link4v.stl": "0a964c8e60f0ad03e8ef9247cbc1576363efe15c4745b890b340efd64b87df25",
    "mj/robot/assets/link5v.stl": "66a78db0ada316588a470e2f4b234bec25edc35f14af13f171ec2c968dc1105c",
    "mj/robot/assets/link6v.stl": "d2b7100932ff0f53eb0abc0161297207b9abe66297e097b89bf12e41b9c356bd",
    "mj/robot/assets/link7v.stl": "95d018ad4606d95142775fdfd45998bbc2d0169dc50538cc5701ec76ff85000d",
    "mj/robot/assets/handv.stl": "796cb25ecb5ce394fb2e1e88d2812ff976be2d9baf3f56b48f4b815f00d1b821",
    "mj/robot/assets/fingerv.stl": "c3c0488ed5dd7fb02de501730dd29eee9c66644c7ce04aec5909009510499578",
}

CONTROL_SUBSTEPS = 35
TIMESTEP = 0.001

# The start pose: D3IL's offline IK result for p = (0.525, -0.28, 0.12), rod down (spec 6.1).
INIT_QPOS = np.array([
    float.fromhex("-0x1.6cf665f384331p-2"), float.fromhex("0x1.b7c08c920441cp-2"),
    float.fromhex("-0x1.14806f5b714b6p-3"), float.fromhex("-0x1.06fed54e981cfp+1"),
    float.fromhex("0x1.7f4be0f0a7e65p-4"), float.fromhex("0x1.3d882a5cf4d3dp+1"),
    float.fromhex("0x1.dc2c80eadbcdfp-3"),
])
SETPOINT_QUAT = np.array([0.0, 1.0, 0.0, 0.0])  # rod pointing down, held by D3IL's evaluation

# joint PD (E14) and gripper (E15)
KP = np.array([120.0, 120.0, 120.0, 120.0, 50.0, 30.0, 10.0])
KD = np.array([10.0, 10.0, 10.0, 10.0, 6.0, 5.0, 3.0])
GRIPPER_RESET_WIDTH, GRIPPER_WIDTH = 0.001, 0.04


class ModelFilesError(DataError):
    """D3IL's model files are missing or are not the released ones."""


MAX_MODEL_FILE_BYTES = 64 * 2**20  # the largest released file (link6v.stl) has about 1 MiB


def _read_model_file(path: Path, digest: str) -> bytes:
    """The bytes of one model file, refused unless it is a regular file of at most MAX_MODEL_FILE_BYTES
    whose SHA-256 is digest; never blocking on a FIFO."""
    fix = "pass --data ROOT holding d3il/models/, or use --set env.backend=pointmass"
    restore = "restore it from ALRhub/d3il environments/d3il/models/"
    try:
        data = read_regular_file(path, MAX_MODEL_FILE_BYTES)
    except FileRefused as why:
        if why.reason == "missing":
            raise ModelFilesError(f"D3IL model file missing: {path} ({fix})") from None
        if why.reason == "not a regular file":
            raise ModelFilesError(f"D3IL model file {path} is not a regular file; {restore}") from None
        if why.reason == "too large" and why.size is not None:
            raise ModelFilesError(f"D3IL model file {path} is too large ({why.size:,} bytes, more than the "
                                  f"{MAX_MODEL_FILE_BYTES // 2**20} MiB a released file can have); {restore}"
                                  ) from None
        if why.reason == "too large":
            raise ModelFilesError(f"D3IL model file {path} is too large (more than "
                                  f"{MAX_MODEL_FILE_BYTES // 2**20} MiB); {restore}") from None
        raise ModelFilesError(f"D3IL model file {path} cannot be read ({why.strerror}); {restore}") from None
    if hashlib.sha256(data).hexdigest() != digest:
        raise ModelFilesError(f"D3IL model file {path} differs from D3IL's released file (SHA-256 mismatch); "
                              f"{restore}")
    return data


def read_model_files(models_dir: Path) -> dict[str, bytes]:
    """The released model files under models_dir, by relative path; refuses missing or altered ones,
    and any that is not a regular file or is larger than MAX_MODEL_FILE_BYTES, before reading it."""
    models_dir = Path(models_dir)
    return {rel: _read_model_file(models_dir / rel, digest) for rel, digest in MODEL_FILES.items()}


def scene_xml(files: dict[str, bytes], l3_radius: float) -> tuple[str, dict[str, bytes]]:
    """The assembled Avoiding scene (spec 2.1) and its asset dictionary, plus rod-contact sensors."""
    root = ET.fromstring(files["mj/surroundings/base.xml"])
    option = root.find("option")
    option.attrib.pop("collision", None)  # MuJoCo 2.x only; "all" was its default
    option.set("timestep", str(TIMESTEP))
    world = root.find("worldbody")
    for name, x, y, radius, half_height in obstacle_table(l3_radius):
        body = ET.SubElement(world, "body", name=name, pos=f"{x} {y} 0", quat="1 0 0 0")
        ET.SubElement(body, "geom", type="cylinder", name=f"{name}:geom", mass="0.1", size=f"{radius} {half_height}",
                      rgba="1 0 0 1")
    finish = ET.SubElement(world, "body", name="finish_line", pos="0.4 0.35 0", quat="1 0 0 0")
    ET.SubElement(finish, "geom", type="box", name="finish_line:geom", mass="0.1", size="0.5 0.01 0.005",
                  rgba="0 1 0 0.3", contype="0", conaffinity="0")
    for name, pos in (("rgbd_cage", "0.7 0.1 0.9"), ("bp_cam", "1.05 0 1.2")):
        cam = ET.SubElement(world, "body", name=name, pos=pos, quat="0.6830127 0.1830127 0.1830127 0.683012")
        ET.SubElement(cam, "camera", fovy="45")
    ET.SubElement(root, "include", file="lab_surrounding.xml")
    ET.SubElement(root, "include", file="panda_rod_invisible.xml")
    # contact sensors read the same contact list D3IL scans and do not change the dynamics
    sensors = ET.SubElement(root, "sensor")
    for name, *_ in obstacle_table(l3_radius):
        ET.SubElement(sensors, "contact", name=f"rod_{name}", geom1="rod:geom", geom2=f"{name}:geom", num="1",
                      data="found")
    assets = {Path(rel).name: data for rel, data in files.items() if rel != "mj/surroundings/base.xml"}
    return ET.tostring(root, encoding="unicode"), assets


def gripper_control(f: np.ndarray, v: np.ndarray, width: float) -> np.ndarray:
    """E15: finger commands (n,2) from finger positions f and velocities v (n,2)."""
    m = (f[:, 0] + f[:, 1]) / 2
    closing = (m - width > 0.005)[:, None]
    return 500.0 * (m[:, None] - f) + np.where(closing, 10.0 * (-0.2 - v),
                                               np.clip(500.0 * (width - f) - 10.0 * v, -5.0, 5.0))


@dataclass(frozen=True)
class _Layout:
    n_mj: int  # mjSTATE_INTEGRATION size
    q_ik: slice
    tcp: slice
    bias: slice
    contact: int
    size: int


class D3ILPhysics:
    """D3IL's Panda Avoiding scene stepped in batches; one float64 state row per episode."""

    name = "d3il"

    def __init__(self, models_dir: Path, l3_radius: float = 0.025, nthread: int = 2):
        xml, assets = scene_xml(read_model_files(models_dir), l3_radius)
        self.model = mujoco.MjModel.from_xml_string(xml, assets)
        self.l3_radius = float(l3_radius)
        self.nthread = int(nthread)
        n_mj = mujoco.mj_stateSize(self.model, mujoco.mjtState.mjSTATE_INTEGRATION)
        self.layout = _Layout(n_mj=n_mj, q_ik=slice(n_mj, n_mj + 7), tcp=slice(n_mj + 7, n_mj + 10),
                              bias=slice(n_mj + 10, n_mj + 17), contact=n_mj + 17, size=n_mj + 18)
        self.state_size = self.layout.size
        self._tcp_body = self.model.body("tcp").id
        # each contact sensor has one value (`found`) at its address
        self._contact_cols = np.array([self.model.sensor(f"rod_{name}").adr[0]
                                       for name, *_ in obstacle_table(l3_radius)])
        self._batch = None
        self.ik_s = self.mujoco_s = 0.0  # time in the IK and in the physics steps (benchmarks read them)
        self._reset_row = self._reset_state()
        self.start_xy = self._reset_row[self.layout.tcp][:2].copy()
        self.start_z = float(self._reset_row[self.layout.tcp][2])

    def close(self) -> None:
        self._batch = None

    def _ensure_batch(self, n: int) -> mj_batch.Batch:
        if self._batch is None or self._batch.nsim < n:
            b = mj_batch.Batch(self.model, max(n, 1), nthread=self.nthread)
            self._bound = {name: b.bind(name) for name in ("qpos", "qvel", "ctrl", "qfrc_bias", "xpos", "sensordata")}
            self._batch = b
        return self._batch

    def _reset_state(self) -> np.ndarray:
        """E16, one episode: the reset is deterministic, so every episode starts from this row."""
        m, d = self.model, mujoco.MjData(self.model)
        mujoco.mj_resetData(m, d)
        d.qpos[:7] = INIT_QPOS
        d.qpos[7:] = 0.0
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        d.ctrl[:7] = KP * (INIT_QPOS - d.qpos[:7]) + KD * (0.0 - d.qvel[:7]) + d.qfrc_bias[:7]
        d.ctrl[7:9] = gripper_control(d.qpos[None, 7:9], d.qvel[None, 7:9], GRIPPER_RESET_WIDTH)[0]
        mujoco.mj_step(m, d)
        row = np.zeros(self.layout.size)
        mujoco.mj_getState(m, d, row[: self.layout.n_mj], mujoco.mjtState.mjSTATE_INTEGRATION)
        row[self.layout.q_ik] = d.qpos[:7]
        row[self.layout.tcp] = d.xpos[self._tcp_body]
        row[self.layout.bias] = d.qfrc_bias[:7]
        row[self.layout.contact] = float((d.sensordata[self._contact_cols] > 0).any())
        return row

    def initial_states(self, n: int) -> np.ndarray:
        return np.tile(self._reset_row, (n, 1))

    def observed_xy(self, states: np.ndarray) -> np.ndarray:
        """What D3IL's step returns: the check-instant TCP as float32 (held as float64)."""
        return states[:, self.layout.tcp][:, :2].astype(np.float32).astype(np.float64)

    def setpoints(self, commanded: np.ndarray) -> np.ndarray:
        """Absolute TCP setpoints (n,3) from commanded (x, y), z held as D3IL's evaluation holds it."""
        return np.concatenate([commanded, np.full((len(commanded), 1), self.start_z)], axis=1)

    def step(self, states: np.ndarray, commanded: np.ndarray) -> BackendStep:
        """One env step (35 physics steps) of every row toward its commanded (x, y)."""
        lay = self.layout
        n = states.shape[0]
        check_xy = states[:, lay.tcp][:, :2].copy()
        contact = states[:, lay.contact] > 0
        if n == 0:
            return BackendStep(states.copy(), check_xy, contact, check_xy.copy(), check_xy.copy(),
                               np.zeros(0, dtype=bool))
        target = self.setpoints(np.asarray(commanded, dtype=np.float64))
        quat = np.broadcast_to(SETPOINT_QUAT / np.linalg.norm(SETPOINT_QUAT), (n, 4))
        t0 = time.perf_counter()
        q_des, qd_des, q_ik = joint_targets(states[:, lay.q_ik], target, quat, CONTROL_SUBSTEPS, TIMESTEP)
        t1 = time.perf_counter()
        batch = self._ensure_batch(n)
        ids = np.arange(n)
        batch.state[:n] = states[:, : lay.n_mj]
        qpos, qvel, ctrl = self._bound["qpos"], self._bound["qvel"], self._bound["ctrl"]
        bias = states[:, lay.bias]
        with warnings_held():
            for j in range(CONTROL_SUBSTEPS):
                ctrl[:n, :7] = KP * (q_des[j] - qpos[:n, :7]) + KD * (qd_des[j] - qvel[:n, :7]) + bias
                ctrl[:n, 7:9] = gripper_control(qpos[:n, 7:9], qvel[:n, 7:9], GRIPPER_WIDTH)
                batch.step(ids)
                bias = self._bound["qfrc_bias"][:n, :7]
        self.ik_s += t1 - t0
        self.mujoco_s += time.perf_counter() - t1
        new = np.empty_like(states)
        new[:, : lay.n_mj] = batch.state[:n]
        new[:, lay.q_ik] = q_ik
        new[:, lay.tcp] = self._bound["xpos"][:n, self._tcp_body]
        new[:, lay.bias] = bias
        new[:, lay.contact] = (self._bound["sensordata"][:n][:, self._contact_cols] > 0).any(axis=1)
        after_xy = new[:, lay.tcp][:, :2].copy()
        unstable = reset_by_mujoco(states, new, CONTROL_SUBSTEPS, TIMESTEP)
        return BackendStep(new, check_xy, contact, after_xy, self.observed_xy(states), unstable)
