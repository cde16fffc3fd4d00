"""Where the benchmark data lives: the folder given, else $SLFM_DATA, else the checkout's
../shared/data; the D3IL Avoiding pickles and model files and the PushT store lie below it."""

from __future__ import annotations

import os
from pathlib import Path


def resolve_data_root(data_root=None) -> Path:
    """data_root, else $SLFM_DATA, else <repo>/../shared/data."""
    if data_root is None:
        repo = Path(__file__).resolve().parents[1]
        data_root = os.environ.get("SLFM_DATA") or repo.parent / "shared" / "data"
    return Path(data_root)


def avoiding_data_dir(data_root=None) -> Path:
    """The folder of D3IL Avoiding pickles under the data root."""
    return resolve_data_root(data_root) / "d3il" / "avoiding" / "data"


def d3il_models_dir(data_root=None) -> Path:
    """D3IL's MuJoCo model files (its environments/d3il/models/) under the data root."""
    return resolve_data_root(data_root) / "d3il" / "models"
