"""Load pickles of plain containers and numpy arrays without executing anything else.

A pickle names callables by module and attribute; the unpickler below resolves only
numpy's array/scalar reconstruction functions and dtype classes, so a pickle that
names os.system, a user class or any other global is refused before anything runs.
Containers (dict, list, tuple, str, numbers) are pickle opcodes and need no globals;
the one non-numpy global admitted, _codecs.encode, only turns text into bytes.
"""

from __future__ import annotations

import codecs
import pickle
from pathlib import Path

import numpy as np
import numpy._core.multiarray as _multiarray
import numpy._core.numeric as _numeric
import numpy.dtypes as _dtypes

# numpy 2 moved numpy.core to numpy._core; old pickles still name the former.
_ALLOWED = {
    ("numpy.core.multiarray", "_reconstruct"): _multiarray._reconstruct,
    ("numpy._core.multiarray", "_reconstruct"): _multiarray._reconstruct,
    ("numpy.core.multiarray", "scalar"): _multiarray.scalar,
    ("numpy._core.multiarray", "scalar"): _multiarray.scalar,
    # Protocol 5 rebuilds arrays from a buffer; protocols 0-2 carry bytes as latin-1 text.
    ("numpy.core.numeric", "_frombuffer"): _numeric._frombuffer,
    ("numpy._core.numeric", "_frombuffer"): _numeric._frombuffer,
    ("_codecs", "encode"): codecs.encode,
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
}


class UnsafePickleError(ValueError):
    """A pickle named a global outside the numpy allow-list."""


class NumpyOnlyUnpickler(pickle.Unpickler):
    def __init__(self, file, source: str):
        super().__init__(file)
        self._source = source

    def find_class(self, module: str, name: str):
        allowed = _ALLOWED.get((module, name))
        if allowed is not None:
            return allowed
        if module == "numpy.dtypes":
            candidate = getattr(_dtypes, name, None)
            if isinstance(candidate, type) and issubclass(candidate, np.dtype):
                return candidate
        raise UnsafePickleError(f"{self._source}: refused to load global {module}.{name}")


def load_numpy_pickle(path) -> object:
    """Unpickle path, admitting only numpy arrays, scalars and dtypes besides plain containers."""
    path = Path(path)
    with path.open("rb") as f:
        return NumpyOnlyUnpickler(f, str(path)).load()
