"""Demonstrations from the two dataset layouts of the field, read locally (nothing is downloaded):

- LeRobotDataset (v3.0, also v2.x): `meta/info.json` (codebase_version, fps, features) and the frames as
  Parquet files under `data/` (`data/chunk-000/file-000.parquet` in v3, `episode_000000.parquet` files in
  v2), one row per frame with `episode_index`, `frame_index`, the state feature (`observation.state`) and
  the `action` feature as fixed-size lists. Read with pyarrow only; videos and images are not needed by a
  state policy and are not read.
- Minari: a dataset's `data/` folder (`metadata.json` beside the episode storage), read with `minari`;
  an episode has T actions and T + 1 observations (the last is the state after the final action, which no
  action follows, so it is dropped). A dict observation is read at one key (Kitchen: `observation`).

Both give `Episode(obs (T, obs_dim), actions (T, act_dim))` in float64, in episode order; every malformed
input is one DataError naming the file and what is wrong.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from slfm_cli.core.data import DataError, Episode
from slfm_cli.core.files import FileRefused, read_regular_file

MAX_INFO_BYTES = 4 * 2**20  # a LeRobot info.json with every feature described is a few KiB
MAX_FRAMES = 10**7
LEROBOT_STATE = "observation.state"
LEROBOT_ACTION = "action"
MINARI_DICT_KEY = "observation"  # the state entry of a goal-aware (dict) observation


def detect_format(folder: Path) -> str:
    """'lerobot' (meta/info.json), 'minari' (metadata.json, or a dataset folder holding data/metadata.json)."""
    folder = Path(folder)
    if (folder / "meta" / "info.json").is_file():
        return "lerobot"
    if (folder / "metadata.json").is_file() or (folder / "data" / "metadata.json").is_file():
        return "minari"
    if not folder.is_dir():
        raise DataError(f"dataset folder not found: {folder}")
    raise DataError(f"{folder}: neither a LeRobotDataset (no meta/info.json) nor a Minari dataset (no metadata.json)")


def read_episodes(folder: Path, fmt: str = "auto", obs_key: str = "", action_key: str = "") -> list[Episode]:
    """The episodes of a dataset folder in either layout (`fmt` 'auto' detects it)."""
    fmt = detect_format(folder) if fmt == "auto" else fmt
    if fmt == "lerobot":
        return read_lerobot(folder, obs_key or LEROBOT_STATE, action_key or LEROBOT_ACTION)
    if fmt == "minari":
        return read_minari(folder, obs_key or MINARI_DICT_KEY)
    raise DataError(f"unknown dataset format '{fmt}' (lerobot | minari | auto)")


# -- LeRobotDataset ---------------------------------------------------------------------------------

def _json_file(path: Path, limit: int) -> dict:
    try:
        raw = read_regular_file(path, limit)
    except FileRefused as why:
        detail = {"missing": "not found", "too large": f"larger than {limit:,} bytes"}.get(why.reason, why.reason)
        raise DataError(f"{path}: {detail}") from None
    try:
        value = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"{path}: not valid JSON ({type(exc).__name__})") from None
    if not isinstance(value, dict):
        raise DataError(f"{path}: a JSON object expected")
    return value


def _feature_width(info: dict, name: str, path: Path) -> int:
    feature = info.get("features", {}).get(name) if isinstance(info.get("features"), dict) else None
    if not isinstance(feature, dict):
        raise DataError(f"{path}: no feature '{name}' (features: {', '.join(info.get('features', {})) or 'none'})")
    shape = feature.get("shape")
    if not (isinstance(shape, list) and len(shape) == 1 and isinstance(shape[0], int) and shape[0] >= 1):
        raise DataError(f"{path}: feature '{name}' must be a vector (shape [n]), got shape {shape!r}")
    return shape[0]


def _vector_column(table, name: str, width: int, path: Path) -> np.ndarray:
    import pyarrow as pa

    column = table.column(name).combine_chunks()
    if pa.types.is_fixed_size_list(column.type) or pa.types.is_list(column.type) or \
            pa.types.is_large_list(column.type):
        if column.null_count:
            raise DataError(f"{path}: column '{name}' has missing values")
        lengths = column.value_lengths().to_numpy(zero_copy_only=False) if not \
            pa.types.is_fixed_size_list(column.type) else np.full(len(column), column.type.list_size)
        if len(column) and (lengths != width).any():
            raise DataError(f"{path}: column '{name}' holds vectors of length {sorted(set(lengths.tolist()))}, "
                            f"info.json says {width}")
        values = column.flatten()
        if not (pa.types.is_floating(values.type) or pa.types.is_integer(values.type)):
            raise DataError(f"{path}: column '{name}' holds {values.type}, numbers expected")
        return values.to_numpy(zero_copy_only=False).astype(np.float64).reshape(len(column), width)
    if width == 1 and (pa.types.is_floating(column.type) or pa.types.is_integer(column.type)):
        return column.to_numpy(zero_copy_only=False).astype(np.float64)[:, None]
    raise DataError(f"{path}: column '{name}' has type {column.type}, a list of {width} numbers expected")


def read_lerobot(folder: Path, obs_key: str = LEROBOT_STATE, action_key: str = LEROBOT_ACTION) -> list[Episode]:
    """The episodes of a LeRobotDataset folder (v3.0 or v2.x layout), by episode_index."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    folder = Path(folder)
    info_path = folder / "meta" / "info.json"
    info = _json_file(info_path, MAX_INFO_BYTES)
    version = str(info.get("codebase_version", ""))
    if not version.startswith(("v2", "v3")):
        raise DataError(f"{info_path}: codebase_version {version or 'missing'}; LeRobotDataset v2.x or v3.x expected")
    obs_width, act_width = _feature_width(info, obs_key, info_path), _feature_width(info, action_key, info_path)
    files = sorted((folder / "data").glob("**/*.parquet"))
    if not files:
        raise DataError(f"{folder / 'data'}: no Parquet files")
    columns = [obs_key, action_key, "episode_index", "frame_index"]
    parts = []
    for path in files:
        if not path.is_file():
            raise DataError(f"{path}: not a regular file")
        try:
            table = pq.read_table(path, columns=columns)
        except (pa.ArrowInvalid, OSError, KeyError) as exc:
            raise DataError(f"{path}: not a LeRobot frame file with columns {', '.join(columns)} "
                            f"({str(exc).splitlines()[0]})") from None
        parts.append((path, table))
    n = sum(t.num_rows for _, t in parts)
    if n == 0:
        raise DataError(f"{folder / 'data'}: no frames")
    if n > MAX_FRAMES:
        raise DataError(f"{folder / 'data'}: {n:,} frames, more than {MAX_FRAMES:,}")
    obs, act, ep, frame = [], [], [], []
    for path, table in parts:
        obs.append(_vector_column(table, obs_key, obs_width, path))
        act.append(_vector_column(table, action_key, act_width, path))
        for name, out in (("episode_index", ep), ("frame_index", frame)):
            column = table.column(name).combine_chunks()
            if not pa.types.is_integer(column.type) or column.null_count:
                raise DataError(f"{path}: column '{name}' must hold integers without gaps")
            out.append(column.to_numpy(zero_copy_only=False).astype(np.int64))
    obs, act = np.concatenate(obs), np.concatenate(act)
    ep, frame = np.concatenate(ep), np.concatenate(frame)
    if not (np.isfinite(obs).all() and np.isfinite(act).all()):
        raise DataError(f"{folder}: '{obs_key}' or '{action_key}' holds non-finite values")
    order = np.lexsort((frame, ep))
    obs, act, ep, frame = obs[order], act[order], ep[order], frame[order]
    episodes = []
    for index in np.unique(ep):
        rows = np.flatnonzero(ep == index)
        if not np.array_equal(frame[rows], np.arange(len(rows))):
            raise DataError(f"{folder}: episode {index} has frame_index values other than 0..{len(rows) - 1} "
                            "(missing or repeated frames)")
        episodes.append(Episode(obs=obs[rows], actions=act[rows]))
    return episodes


# -- Minari ----------------------------------------------------------------------------------------------

def minari_data_dir(folder: Path) -> Path:
    """A Minari dataset's data folder: `folder` itself or its `data/` (where `minari download` puts it)."""
    folder = Path(folder)
    return folder if (folder / "metadata.json").is_file() else folder / "data"


def open_minari(folder: Path):
    """minari.MinariDataset of a dataset folder, or one DataError."""
    data_dir = minari_data_dir(folder)
    if not (data_dir / "metadata.json").is_file():
        raise DataError(f"{data_dir}: not a Minari dataset (no metadata.json)")
    try:
        import minari
    except ImportError:
        raise DataError("reading a Minari dataset needs the minari package: pip install 'slfm[kitchen]'") from None
    try:
        return minari.MinariDataset(data_dir)
    except ImportError as exc:  # the storage backend (h5py for hdf5) is missing
        raise DataError(f"{data_dir}: {exc}; pip install 'slfm[kitchen]'") from None
    except Exception as exc:  # noqa: BLE001 - minari raises whatever its storage backend raises on a damaged file
        raise DataError(f"{data_dir}: cannot read the Minari dataset ({type(exc).__name__}: "
                        f"{str(exc).splitlines()[0] if str(exc) else 'no detail'})") from None


def read_minari(folder: Path, obs_key: str = MINARI_DICT_KEY, dataset=None) -> list[Episode]:
    """The episodes of a Minari dataset folder, in episode order; a dict observation read at `obs_key`."""
    dataset = open_minari(folder) if dataset is None else dataset
    data_dir = minari_data_dir(folder)
    episodes = []
    try:
        for data in dataset.iterate_episodes():
            observations = data.observations
            if isinstance(observations, dict):
                if obs_key not in observations:
                    raise DataError(f"{data_dir}: episode {data.id}'s observations have no '{obs_key}' "
                                    f"(keys: {', '.join(observations)})")
                observations = observations[obs_key]
            obs, act = np.asarray(observations), np.asarray(data.actions)
            if obs.ndim != 2 or act.ndim != 2 or len(obs) != len(act) + 1 or len(act) == 0:
                raise DataError(f"{data_dir}: episode {data.id} has observations of shape {obs.shape} and actions "
                                f"of shape {act.shape}; (T + 1, obs_dim) and (T >= 1, act_dim) expected")
            if not (np.issubdtype(obs.dtype, np.number) and np.issubdtype(act.dtype, np.number)):
                raise DataError(f"{data_dir}: episode {data.id} holds non-numeric observations or actions")
            obs, act = obs[:-1].astype(np.float64), act.astype(np.float64)
            if not (np.isfinite(obs).all() and np.isfinite(act).all()):
                raise DataError(f"{data_dir}: episode {data.id} holds non-finite observations or actions")
            episodes.append(Episode(obs=obs, actions=act))
    except DataError:
        raise
    except Exception as exc:  # noqa: BLE001 - a damaged episode surfaces as its backend's error
        raise DataError(f"{data_dir}: cannot read an episode ({type(exc).__name__}: "
                        f"{str(exc).splitlines()[0] if str(exc) else 'no detail'})") from None
    if not episodes:
        raise DataError(f"{data_dir}: the dataset holds no episodes")
    widths = {(e.obs.shape[1], e.actions.shape[1]) for e in episodes}
    if len(widths) != 1:
        raise DataError(f"{data_dir}: episodes of different observation/action sizes {sorted(widths)}")
    return episodes


def minari_env_id(dataset) -> str | None:
    """The gymnasium id of the env a Minari dataset was recorded on (None where it records none)."""
    spec = getattr(dataset, "env_spec", None)
    return None if spec is None else spec.id


def minari_id_ok(name: str) -> bool:
    """Whether `name` has the form of a Minari dataset id: (namespace/)name-vN."""
    import re

    return re.fullmatch(r"(?:[-_\w][-_\w/]*[-_\w]+/)?[-_\w]+?-v\d+", name) is not None
