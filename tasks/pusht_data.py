"""PushT demonstrations: Diffusion Policy's human ones (zarr) and a scripted pusher.

The store (`pusht/pusht_cchi_v7_replay.zarr` under the data root) holds per frame
`data/state` (agent x, y, block x, y, block angle), `data/action` (the agent target),
`data/keypoint` (9 block keypoints) and `meta/episode_ends`; episode i was recorded from the
reset with seed i. A frame's observation is [keypoints (18), agent x, y] and its action the
target sent at that frame, as Diffusion Policy's low-dim PushT dataset builds them.

The store is read here, not through zarr: zarr fills a missing chunk with the fill value (a
damaged store would train on zeros), reads whatever a chunk path names (a FIFO blocks, /dev/zero
never ends) and decodes chunks on asyncio tasks whose failures it prints. The reader takes the
zarr v2 layout Diffusion Policy writes (`.zarray` metadata, blosc or no compressor, no filters)
and bounds everything before it is read:

- every file must be a regular file (a FIFO or a device is refused before it is opened, and it
  is opened non-blocking); metadata files hold at most `MAX_METADATA_BYTES` (64 KiB);
- dtypes are plain little- or big-endian booleans, integers and floats; at most `MAX_FRAMES`
  (10^6) frames and `MAX_CHUNK_BYTES` (64 MiB) per decoded chunk;
- the shapes of the data arrays are checked against each other and against `meta/episode_ends`
  before any of their chunks is read;
- a chunk file may hold at most what its declared chunk shape and dtype can need compressed
  (blosc: the raw size plus its 16-byte header, with a margin; none: exactly the raw size), and
  a blosc header must declare exactly that raw size and the file's length;
- every chunk must be present: a missing one is an error naming the array and the chunk.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slfm_cli.core.data import DataError
from slfm_cli.core.files import FileRefused, read_regular_file
from tasks.data_root import resolve_data_root

STORE = Path("pusht") / "pusht_cchi_v7_replay.zarr"
ARRAYS = {"data/state": (5,), "data/action": (2,), "data/keypoint": (9, 2)}
EPISODE_ENDS = "meta/episode_ends"

MAX_METADATA_BYTES = 64 * 2**10
MAX_FRAMES = 10**6
MAX_CHUNK_BYTES = 64 * 2**20
BLOSC_HEADER_BYTES = 16
CHUNK_MARGIN_BYTES = 4096  # above blosc's worst case (raw size + 16), for any blosc version's framing


@dataclass(frozen=True, eq=False)
class PushTDemo:
    reset_seed: int
    obs: np.ndarray  # (T, 20)
    actions: np.ndarray  # (T, 2) absolute agent targets
    states: np.ndarray  # (T, 5) agent x, y, block x, y, angle at every frame

    def __len__(self) -> int:
        return self.obs.shape[0]


def pusht_store(data_root=None) -> Path:
    return resolve_data_root(data_root) / STORE


def _read_file(path: Path, limit: int, what: str) -> bytes | None:
    """The bytes of path if it is a regular file of at most limit bytes, None if it does not exist;
    never blocks on a FIFO and never reads past limit."""
    try:
        return read_regular_file(path, limit)
    except FileRefused as why:
        if why.reason == "missing":
            return None
        if why.reason == "not a regular file":
            raise DataError(f"{path}: {what} is not a regular file") from None
        if why.reason == "too large" and why.size is not None:
            raise DataError(f"{path}: {what} is {why.size:,} bytes, more than the {limit:,} it can need") from None
        if why.reason == "too large":
            raise DataError(f"{path}: {what} is more than the {limit:,} bytes it can need") from None
        raise DataError(f"{path}: cannot read {what} ({why.strerror})") from None


def _read_json(path: Path, what: str) -> dict | None:
    data = _read_file(path, MAX_METADATA_BYTES, what)
    if data is None:
        return None
    try:
        meta = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"{path}: {what} is not JSON ({str(exc).splitlines()[0][:120]})") from None
    if not isinstance(meta, dict):
        raise DataError(f"{path}: {what} is not a JSON object")
    return meta


def _is_count(value, low: int) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and value >= low


@dataclass(frozen=True)
class _ArrayMeta:
    """A zarr v2 array's `.zarray`, validated."""
    name: str
    folder: Path
    shape: tuple[int, ...]
    chunks: tuple[int, ...]
    dtype: np.dtype
    order: str
    blosc: bool  # blosc-compressed chunks, else raw bytes
    separator: str

    @property
    def chunk_bytes(self) -> int:
        return math.prod(self.chunks) * self.dtype.itemsize


def _array_meta(store: Path, name: str) -> _ArrayMeta:
    folder = store / name
    meta = _read_json(folder / ".zarray", f"the metadata of '{name}'")
    if meta is None:
        raise DataError(f"{store} lacks the array '{name}' (not a Diffusion Policy PushT store)")

    def bad(why: str) -> DataError:
        return DataError(f"{folder / '.zarray'}: '{name}' {why}")

    if meta.get("zarr_format") != 2:
        raise bad(f"has zarr_format {meta.get('zarr_format')!r}, expected 2")
    shape, chunks = meta.get("shape"), meta.get("chunks")
    if not isinstance(shape, list) or not 1 <= len(shape) <= 3 or not all(_is_count(d, 0) for d in shape):
        raise bad(f"has shape {shape!r}, expected a list of 1 to 3 non-negative integers")
    if not isinstance(chunks, list) or len(chunks) != len(shape) or not all(_is_count(d, 1) for d in chunks):
        raise bad(f"has chunks {chunks!r}, expected {len(shape)} positive integers")
    if shape[0] > MAX_FRAMES:
        raise bad(f"has {shape[0]:,} rows, more than the {MAX_FRAMES:,} a PushT store may have")
    dtype_text = meta.get("dtype")
    try:
        dtype = np.dtype(dtype_text) if isinstance(dtype_text, str) and len(dtype_text) <= 8 else None
    except (TypeError, ValueError):
        dtype = None
    if dtype is None or dtype.kind not in "biuf" or dtype.fields is not None or dtype.subdtype is not None:
        raise bad(f"has dtype {dtype_text!r}, expected a plain boolean, integer or float dtype")
    if math.prod(chunks) * dtype.itemsize > MAX_CHUNK_BYTES:
        raise bad(f"has chunks {chunks} of {math.prod(chunks) * dtype.itemsize:,} bytes, more than "
                  f"{MAX_CHUNK_BYTES // 2**20} MiB")
    order = meta.get("order", "C")
    if order not in ("C", "F"):
        raise bad(f"has order {order!r}, expected 'C' or 'F'")
    compressor = meta.get("compressor")
    if compressor is not None and not (isinstance(compressor, dict) and compressor.get("id") == "blosc"):
        raise bad(f"has compressor {compressor!r}; this reader takes blosc or none")
    if meta.get("filters") not in (None, []):
        raise bad(f"has filters {meta.get('filters')!r}; this reader takes none")
    separator = meta.get("dimension_separator", ".")
    if separator not in (".", "/"):
        raise bad(f"has dimension_separator {separator!r}, expected '.' or '/'")
    return _ArrayMeta(name, folder, tuple(shape), tuple(chunks), dtype, order, compressor is not None, separator)


def _decode_chunk(meta: _ArrayMeta, key: str) -> np.ndarray:
    """One chunk (meta.chunks-shaped), its file bounded and its blosc header checked before decoding."""
    from numcodecs.blosc import Blosc

    path = meta.folder / key
    raw = meta.chunk_bytes
    limit = raw + BLOSC_HEADER_BYTES + CHUNK_MARGIN_BYTES if meta.blosc else raw
    data = _read_file(path, limit, f"chunk '{key}' of '{meta.name}'")
    where = f"{path}: chunk '{key}' of '{meta.name}'"
    if data is None:
        raise DataError(f"{where} is missing (a damaged or incomplete store)")
    if not meta.blosc:
        if len(data) != raw:
            raise DataError(f"{where} holds {len(data):,} bytes, expected {raw:,}")
        buffer = data
    else:
        if len(data) < BLOSC_HEADER_BYTES:
            raise DataError(f"{where} holds {len(data)} bytes, too few for a blosc chunk")
        nbytes, cbytes = int.from_bytes(data[4:8], "little"), int.from_bytes(data[12:16], "little")
        if nbytes != raw or cbytes != len(data):
            raise DataError(f"{where} has a blosc header for {nbytes:,} bytes in {cbytes:,}, expected {raw:,} "
                            f"bytes in the file's {len(data):,}")
        buffer = np.empty(raw, dtype=np.uint8)
        try:
            Blosc().decode(data, out=buffer)
        except Exception as exc:  # noqa: BLE001 - the codec reports damage as RuntimeError or ValueError
            raise DataError(f"{where} cannot be decoded ({type(exc).__name__}: "
                            f"{str(exc).splitlines()[0][:120]})") from None
    return np.frombuffer(buffer, dtype=meta.dtype).reshape(meta.chunks, order=meta.order)


def _read_array(meta: _ArrayMeta) -> np.ndarray:
    """The whole array, chunk by chunk into one buffer of its declared shape."""
    result = np.empty(meta.shape, dtype=meta.dtype)
    grid = [range(math.ceil(n / c)) for n, c in zip(meta.shape, meta.chunks, strict=True)]
    for index in np.ndindex(*(len(g) for g in grid)):
        chunk = _decode_chunk(meta, meta.separator.join(map(str, index)))
        target = tuple(slice(i * c, min((i + 1) * c, n)) for i, c, n in zip(index, meta.chunks, meta.shape,
                                                                              strict=True))
        result[target] = chunk[tuple(slice(0, s.stop - s.start) for s in target)]
    return result


def load_pusht_demos(path: Path | None = None) -> list[PushTDemo]:
    """The episodes of a PushT zarr store, validated: every array and chunk present, shapes consistent,
    values finite, episode ends strictly increasing up to the frame count (bounds: module docstring)."""
    path = Path(path) if path is not None else pusht_store()
    if not path.is_dir():
        raise DataError(f"PushT data not found at {path} (give --data ROOT holding {STORE}, or use "
                        "--set data.source=scripted)")
    group = _read_json(path / ".zgroup", "the group metadata")
    if group is None or group.get("zarr_format") != 2:
        raise DataError(f"{path} is not a readable zarr store (no zarr v2 '.zgroup' with zarr_format 2)")
    metas = {name: _array_meta(path, name) for name in (*ARRAYS, EPISODE_ENDS)}
    n = metas["data/state"].shape[0]
    for name, tail in ARRAYS.items():
        meta = metas[name]
        if meta.shape != (n, *tail):
            raise DataError(f"{path}: '{name}' has shape {meta.shape}, expected ({n}, {', '.join(map(str, tail))})")
        if meta.dtype.kind != "f":
            raise DataError(f"{path}: '{name}' holds non-finite or non-float values (dtype {meta.dtype})")
    ends_meta = metas[EPISODE_ENDS]
    if len(ends_meta.shape) != 1 or ends_meta.dtype.kind not in "iu" or not 0 < ends_meta.shape[0] <= max(n, 1):
        raise DataError(f"{path}: '{EPISODE_ENDS}' must be a non-empty 1-d integer array of at most one end per "
                        f"frame (has shape {ends_meta.shape}, dtype {ends_meta.dtype})")
    ends = _read_array(ends_meta).astype(np.int64)  # the data arrays are read only once it fits them
    if ends[0] <= 0 or (np.diff(ends) <= 0).any() or ends[-1] != n:
        raise DataError(f"{path}: '{EPISODE_ENDS}' must increase strictly and end at the frame count {n} "
                        f"(ends at {int(ends[-1])})")
    arrays = {}
    for name in ARRAYS:
        arrays[name] = _read_array(metas[name])
        if not np.isfinite(arrays[name]).all():
            raise DataError(f"{path}: '{name}' holds non-finite or non-float values")
    state, action, kp = (arrays[k].astype(np.float64) for k in ARRAYS)
    starts = np.concatenate([[0], ends[:-1]])
    return [PushTDemo(reset_seed=i, obs=np.concatenate([kp[a:b].reshape(b - a, -1), state[a:b, :2]], axis=1),
                      actions=action[a:b], states=state[a:b])
            for i, (a, b) in enumerate(zip(starts, ends, strict=True))]


def scripted_pusht_demos(n: int, seed: int, steps: int = 80) -> list[PushTDemo]:
    """n episodes of a scripted pusher on the simulator (for tests and the demo without data).

    From the reset of seed 10_000 * (seed + 1) + i the agent heads for a point 70 px behind the
    block (seen from the goal), then pushes the block toward the goal; the commanded target
    moves at most 12 px per step."""
    from tasks.pusht import PushTEnv

    goal = np.array([256.0, 256.0])
    env = PushTEnv(first_seed=10_000 * (seed + 1), max_steps=steps)
    env.restore(env.initial_state(np.arange(n)))
    obs, acts, poses = [env.observation()], [], []
    for _ in range(steps):
        s = env.state()
        poses.append(np.concatenate([s.agent, s.block], axis=1))
        away = s.block[:, :2] - goal
        away /= np.maximum(np.linalg.norm(away, axis=1, keepdims=True), 1e-9)
        behind = s.block[:, :2] + 70.0 * away
        gap = behind - s.agent
        far = np.linalg.norm(gap, axis=1) > 20.0
        heading = np.where(far[:, None], gap, -away)
        heading /= np.maximum(np.linalg.norm(heading, axis=1, keepdims=True), 1e-9)
        target = np.clip(s.agent + 12.0 * heading, 20.0, 492.0)
        acts.append(target)
        obs.append(env.step(target).obs)
    final = env.state()  # an episode that succeeded early ends at its last applied step
    obs_arr, act_arr, pose_arr = (np.stack(x, axis=1) for x in (obs[:-1], acts, poses))
    return [PushTDemo(reset_seed=int(final.reset_seed[i]), obs=obs_arr[i, :t], actions=act_arr[i, :t],
                      states=pose_arr[i, :t]) for i, t in enumerate(final.steps)]
