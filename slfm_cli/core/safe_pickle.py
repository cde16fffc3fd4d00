"""Load pickles of plain containers and numpy arrays without executing anything else.

A pickle names callables by module and attribute; the unpickler below resolves only
numpy's array/scalar reconstruction functions and dtype classes, so a pickle that
names os.system, a user class or any other global is refused before anything runs.
Containers (dict, list, tuple, str, numbers) are pickle opcodes and need no globals;
the one non-numpy global admitted, _codecs.encode, only turns text into bytes.

Bounds. The file is a D3IL episode file (`env_*.pkl`, about 35 KB: a dict of about a dozen
arrays of a few hundred rows and at most 7 columns), and everything is bounded before it
is allocated, far above what such a file holds:

- the path must be a regular file (a FIFO or a device is refused before it is opened, and
  it is opened non-blocking) of at most `MAX_FILE_BYTES` (64 MiB);
- at most `MAX_OPCODES` (100,000) pickle opcodes are executed (a real file has about 250);
- an array has at most `MAX_NDIM` (2) dimensions and `MAX_ARRAY_ELEMENTS` (10^6) elements, and
  all arrays together at most `MAX_TOTAL_ARRAY_BYTES` (64 MiB); these are checked on the shape
  and dtype before numpy allocates anything;
- dtypes are plain booleans, integers, floats, complex numbers and fixed-width strings of at most
  `MAX_ITEMSIZE` (64) bytes: no object arrays (their elements would be arbitrary pickles), no
  structured, sub-array or datetime dtypes;
- containers nest at most `MAX_DEPTH` (16) deep and hold at most `MAX_CONTAINER_ITEMS` (100,000)
  items in all, counted as the loaded object is walked as a tree, so a container referenced many
  times (pickle's memo) counts every time it is reached: a few hundred bytes of memo references
  cannot expand into billions of items for the code that reads the result;
- dict keys are strings and sets are refused (no hash-collision floods).

A file over a bound raises UnsafePickleError with one line naming the file and the bound;
a malformed pickle raises pickle.UnpicklingError (or EOFError when it is cut short).
"""

from __future__ import annotations

import codecs
import io
import math
import pickle
from pathlib import Path

import numpy as np
import numpy._core.multiarray as _multiarray
import numpy._core.numeric as _numeric
import numpy.dtypes as _dtypes

from .files import FileRefused, read_regular_file

MAX_FILE_BYTES = 64 * 2**20
MAX_OPCODES = 100_000
MAX_NDIM = 2
MAX_ARRAY_ELEMENTS = 10**6
MAX_TOTAL_ARRAY_BYTES = 64 * 2**20
MAX_ITEMSIZE = 64
MAX_DEPTH = 16
MAX_CONTAINER_ITEMS = 100_000
_DTYPE_KINDS = "biufcSU"


class UnsafePickleError(ValueError):
    """A pickle refused: it names a global outside the numpy allow-list or exceeds a bound."""


class _NdarrayName:
    """What the global `numpy.ndarray` resolves to: only `_reconstruct` accepts it.

    Resolving the real class would let a pickle call `ndarray(shape, dtype)` (REDUCE, NEWOBJ)
    and allocate any shape.
    """

    def __init__(self, source: str):
        self._source = source

    def __call__(self, *args, **kwargs):
        raise UnsafePickleError(f"{self._source}: numpy.ndarray may only be named as the type of a "
                                f"reconstructed array")


class NumpyOnlyUnpickler(pickle._Unpickler):
    """The reference (pure-Python) unpickler with an allow-list of globals and bounded results.

    The pure-Python unpickler is used because its opcode table can be checked: it counts the
    opcodes, inspects the state every BUILD sets before numpy sees it, keeps its memo in a dict
    (the C unpickler preallocates a memo list as long as the largest index a PUT names) and
    checks dict keys before they are hashed.
    """

    dispatch = dict(pickle._Unpickler.dispatch)

    def __init__(self, file, source: str):
        super().__init__(file)
        self._source = source
        self._opcodes = 0
        self._array_bytes = 0
        self._ndarray = _NdarrayName(source)

    def refuse(self, why: str) -> UnsafePickleError:
        return UnsafePickleError(f"{self._source}: {why}")

    def find_class(self, module: str, name: str):
        if (module, name) == ("numpy", "ndarray"):
            return self._ndarray
        allowed = self._allowed.get((module, name))
        if allowed is not None:
            return allowed.__get__(self)
        if module == "numpy.dtypes":
            candidate = getattr(_dtypes, name, None)
            if isinstance(candidate, type) and issubclass(candidate, np.dtype):
                return candidate
        raise self.refuse(f"refused to load global {module}.{name}")

    # -- the admitted callables, each checking its arguments before numpy allocates ---------

    def _check_dtype(self, dtype) -> np.dtype:
        if isinstance(dtype, str | bytes) and len(dtype) <= 16:
            try:
                dtype = np.dtype(dtype)
            except TypeError as exc:
                raise self.refuse(f"unknown dtype {dtype!r}") from exc
        if not isinstance(dtype, np.dtype):
            raise self.refuse(f"an array dtype must be a numpy dtype, not {type(dtype).__name__}")
        if dtype.kind not in _DTYPE_KINDS or dtype.fields is not None or dtype.subdtype is not None \
                or dtype.hasobject:
            raise self.refuse(f"dtype {dtype} is not admitted (only plain numbers and short strings)")
        if dtype.itemsize > MAX_ITEMSIZE:
            raise self.refuse(f"dtype {dtype} has {dtype.itemsize}-byte items, more than {MAX_ITEMSIZE}")
        return dtype

    def _check_shape(self, shape, dtype: np.dtype) -> int:
        """The byte size of an array of this shape and dtype, after checking both bounds."""
        if isinstance(shape, int) and not isinstance(shape, bool):
            shape = (shape,)
        if not isinstance(shape, tuple) or not all(isinstance(n, int) and not isinstance(n, bool) for n in shape):
            raise self.refuse(f"an array shape must be a tuple of integers, not {shape!r:.80}")
        if len(shape) > MAX_NDIM:
            raise self.refuse(f"an array of {len(shape)} dimensions, more than {MAX_NDIM}")
        if any(n < 0 or n > MAX_ARRAY_ELEMENTS for n in shape) or math.prod(shape) > MAX_ARRAY_ELEMENTS:
            raise self.refuse(f"an array of shape {shape}, more than {MAX_ARRAY_ELEMENTS:,} elements")
        nbytes = math.prod(shape) * dtype.itemsize
        if self._array_bytes + nbytes > MAX_TOTAL_ARRAY_BYTES:
            raise self.refuse(f"arrays of more than {MAX_TOTAL_ARRAY_BYTES // 2**20} MiB in all")
        return nbytes

    def _reconstruct(self, subtype, shape, dtype):
        if subtype is not self._ndarray:
            raise self.refuse("_reconstruct may only rebuild a numpy.ndarray")
        dtype = self._check_dtype(dtype)
        self._array_bytes += self._check_shape(shape, dtype)
        return _multiarray._reconstruct(np.ndarray, shape, dtype)

    def _frombuffer(self, buf, dtype, shape, order):
        dtype = self._check_dtype(dtype)
        nbytes = self._check_shape(shape, dtype)
        if not isinstance(buf, bytes | bytearray | pickle.PickleBuffer) or memoryview(buf).nbytes != nbytes:
            raise self.refuse(f"an array buffer does not hold {nbytes} bytes for shape {shape}")
        self._array_bytes += nbytes
        return _numeric._frombuffer(buf, dtype, shape, order)

    def _scalar(self, dtype, data=None):
        dtype = self._check_dtype(dtype)
        if not isinstance(data, bytes) or len(data) != dtype.itemsize:
            raise self.refuse(f"a {dtype} scalar needs {dtype.itemsize} bytes")
        return _multiarray.scalar(dtype, data)

    def _dtype(self, obj, align=False, copy=False):
        if not isinstance(obj, str) or len(obj) > 16:
            raise self.refuse(f"a dtype must be named by a short type string, not {obj!r:.80}")
        return self._check_dtype(np.dtype(obj, bool(align), bool(copy)))

    def _encode(self, text, encoding="utf-8", errors="strict"):
        if not isinstance(text, str) or encoding not in ("latin1", "latin-1") or errors != "strict":
            raise self.refuse("_codecs.encode is admitted only to turn text into latin-1 bytes")
        return codecs.encode(text, encoding)

    # numpy 2 moved numpy.core to numpy._core; old pickles still name the former.
    _allowed = {
        ("numpy.core.multiarray", "_reconstruct"): _reconstruct,
        ("numpy._core.multiarray", "_reconstruct"): _reconstruct,
        ("numpy.core.multiarray", "scalar"): _scalar,
        ("numpy._core.multiarray", "scalar"): _scalar,
        # Protocol 5 rebuilds arrays from a buffer; protocols 0-2 carry bytes as latin-1 text.
        ("numpy.core.numeric", "_frombuffer"): _frombuffer,
        ("numpy._core.numeric", "_frombuffer"): _frombuffer,
        ("_codecs", "encode"): _encode,
        ("numpy", "dtype"): _dtype,
    }

    # -- opcodes -------------------------------------------------------------------------------

    def load_build(self):
        state = self.stack.pop()
        inst = self.stack[-1]
        if type(inst) is np.ndarray:
            self._set_array_state(inst, state)
        elif isinstance(inst, np.dtype):
            self._set_dtype_state(inst, state)
        else:
            raise self.refuse(f"refused to set the state of a {type(inst).__name__}")

    def _set_array_state(self, array: np.ndarray, state) -> None:
        if not isinstance(state, tuple) or len(state) not in (4, 5):
            raise self.refuse("malformed array state")
        shape, dtype, _fortran, raw = state[-4:]
        dtype = self._check_dtype(dtype)
        nbytes = self._check_shape(shape, dtype)
        if not isinstance(raw, bytes) or len(raw) != nbytes:
            raise self.refuse(f"array data of shape {shape} and dtype {dtype} must be {nbytes} bytes")
        # the array from _reconstruct was counted with its first shape; count the final one
        self._array_bytes += nbytes - array.nbytes
        array.__setstate__(state)

    def _set_dtype_state(self, dtype: np.dtype, state) -> None:
        # (version, byte order, subarray, names, fields, elsize, alignment, flags[, metadata])
        if not isinstance(state, tuple) or len(state) not in (8, 9) or state[2:5] != (None, None, None) \
                or state[7] != dtype.flags or (len(state) == 9 and state[8] is not None):
            raise self.refuse(f"refused dtype state {state!r:.120}")
        dtype.__setstate__(state)
        self._check_dtype(dtype)

    def _no_sets(self):
        raise self.refuse("sets are not admitted")

    def _check_keys(self, keys) -> None:
        for key in keys:
            if type(key) is not str:
                raise self.refuse(f"dict keys must be strings, not {type(key).__name__}")

    def load_setitem(self):
        self._check_keys(self.stack[-2:-1])
        super().load_setitem()

    def load_setitems(self):
        self._check_keys(self.stack[0::2])  # MARK started a fresh stack: it holds just the items
        super().load_setitems()

    def load_dict(self):
        self._check_keys(self.stack[0::2])
        super().load_dict()

    def load_put(self):
        # protocol 0 names memo slots in decimal: any integer, so colliding hashes are possible;
        # a pickler numbers its slots 0, 1, 2, ..., never beyond its opcode count
        line = self.readline()
        try:
            index = int(line[:-1])
        except ValueError:
            raise pickle.UnpicklingError("malformed PUT index") from None
        if not 0 <= index <= MAX_OPCODES:
            raise self.refuse(f"memo index {index} is beyond {MAX_OPCODES:,}")
        self.memo[index] = self.stack[-1]

    dispatch[pickle.BUILD[0]] = load_build
    dispatch[pickle.SETITEM[0]] = load_setitem
    dispatch[pickle.SETITEMS[0]] = load_setitems
    dispatch[pickle.DICT[0]] = load_dict
    dispatch[pickle.PUT[0]] = load_put
    for _op in (pickle.EMPTY_SET, pickle.ADDITEMS, pickle.FROZENSET):
        dispatch[_op[0]] = _no_sets
    del _op


def _counted(handler):
    def run(self):
        self._opcodes += 1
        if self._opcodes > MAX_OPCODES:
            raise self.refuse(f"more than {MAX_OPCODES:,} pickle opcodes")
        return handler(self)

    return run


NumpyOnlyUnpickler.dispatch = {op: _counted(h) for op, h in NumpyOnlyUnpickler.dispatch.items()}


def _read_bounded(path: Path) -> bytes:
    """The bytes of path if it is a regular file of at most MAX_FILE_BYTES; never blocks on a FIFO."""
    try:
        return read_regular_file(path, MAX_FILE_BYTES)
    except FileRefused as why:
        if why.reason == "not a regular file":
            raise UnsafePickleError(f"{path}: not a regular file") from None
        if why.reason == "too large" and why.size is not None:
            raise UnsafePickleError(f"{path}: {why.size:,} bytes, more than the {MAX_FILE_BYTES // 2**20} MiB "
                                    f"a D3IL episode file may have") from None
        if why.reason == "too large":
            raise UnsafePickleError(f"{path}: more than the {MAX_FILE_BYTES // 2**20} MiB a D3IL episode file "
                                    "may have") from None
        raise pickle.UnpicklingError(f"cannot read the file ({why.strerror})") from None


def _check_tree(obj, source: str) -> None:
    """Walk the loaded object as a tree, refusing it past MAX_DEPTH or MAX_CONTAINER_ITEMS."""
    items = 0
    stack = [(obj, 0)]
    while stack:
        value, depth = stack.pop()
        if isinstance(value, dict):
            children = [*value.keys(), *value.values()]
        elif isinstance(value, list | tuple):
            children = value
        elif value is None or isinstance(value, bool | int | float | complex | str | bytes | bytearray
                                         | np.ndarray | np.generic | np.dtype):
            continue
        elif isinstance(value, type) and issubclass(value, np.dtype):
            continue
        else:
            raise UnsafePickleError(f"{source}: holds a {type(value).__name__}, which is not admitted")
        if depth >= MAX_DEPTH:
            raise UnsafePickleError(f"{source}: containers nested more than {MAX_DEPTH} deep")
        items += len(children)
        if items > MAX_CONTAINER_ITEMS:
            raise UnsafePickleError(f"{source}: containers hold more than {MAX_CONTAINER_ITEMS:,} items "
                                    f"(counting every reference)")
        stack.extend((child, depth + 1) for child in children)


def load_numpy_pickle(path) -> object:
    """Unpickle path, admitting only numpy arrays, scalars and dtypes besides plain containers,
    within the bounds in the module docstring."""
    path = Path(path)
    data = _read_bounded(path)
    try:
        obj = NumpyOnlyUnpickler(io.BytesIO(data), str(path)).load()
    except (UnsafePickleError, pickle.UnpicklingError, EOFError):
        raise
    except Exception as exc:  # noqa: BLE001 - a malformed stream can fail in many ways
        text = str(exc).strip()
        reason = text.splitlines()[0][:200] if text else type(exc).__name__
        raise pickle.UnpicklingError(f"malformed pickle ({type(exc).__name__}: {reason})") from None
    _check_tree(obj, str(path))
    return obj
