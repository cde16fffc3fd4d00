"""D3IL pickle loading is bounded before anything is allocated.

Every attack here is small enough that the unbounded loader survives it too (it then fails
these tests by loading what it should refuse, not by exhausting the machine).
"""

import os
import pickle
import struct
import sys

import numpy as np
import pytest
from blocking import in_thread
from cli_errors import single_error
from typer.testing import CliRunner

from slfm_cli.cli import app
from slfm_cli.core import safe_pickle
from slfm_cli.core.safe_pickle import UnsafePickleError, load_numpy_pickle
from tasks.avoiding_data import DataError, load_avoiding_demos

PROTO4 = b"\x80\x04"


def u(text: str) -> bytes:  # SHORT_BINUNICODE
    raw = text.encode()
    return b"\x8c" + bytes([len(raw)]) + raw


def robot_dict(value: bytes) -> bytes:
    """{'robot': {'c_pos': V, 'des_c_pos': V}} around the opcodes that push V (memo slot 255 holds it)."""
    return (b"}" + u("robot") + b"}" + b"(" + u("c_pos") + value + b"q\xff" + u("des_c_pos") + b"h\xff"
            + b"u" + b"s.")


def memo_nested_lists(levels: int, width: int) -> bytes:
    """A list of `width` references to a list of `width` references to ... a list [1]."""
    ops = b"]q\x00K\x01a0"  # L0 = [1], memo 0
    for j in range(1, levels + 1):
        ops += b"]q" + bytes([j]) + b"(" + (b"h" + bytes([j - 1])) * width + b"e0"
    return ops + b"h" + bytes([levels])


def write(folder, name, blob):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / name).write_bytes(blob)
    return folder / name


def test_memo_reference_bomb_is_refused(tmp_path):
    bomb = PROTO4 + robot_dict(memo_nested_lists(levels=8, width=100))  # 10^16 items, 2.5 KB
    assert len(bomb) < 3000
    path = write(tmp_path, "env_000_00.pkl", bomb)
    with pytest.raises(UnsafePickleError, match="more than 100,000 items") as e:
        load_numpy_pickle(path)
    assert str(path) in str(e.value) and "\n" not in str(e.value)


def test_memo_reference_bomb_is_refused_by_the_demo_loader(tmp_path):
    # 20^5 = 3.2 million numbers: harmless, but beyond the item bound
    write(tmp_path, "env_000_00.pkl", PROTO4 + robot_dict(memo_nested_lists(levels=5, width=20)))
    with pytest.raises(UnsafePickleError, match="more than 100,000 items"):
        load_avoiding_demos(tmp_path)


def reconstruct(shape: tuple[int, ...], typecode: bytes = b"b") -> bytes:
    """numpy.core.multiarray._reconstruct(numpy.ndarray, shape, typecode), protocol 2 opcodes."""
    dims = b"".join(b"J" + struct.pack("<i", n) for n in shape)
    return (b"\x80\x02cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\n(" + dims + b"tC"
            + bytes([len(typecode)]) + typecode + b"\x87R.")


def test_reconstruct_of_a_huge_shape_is_refused_before_allocating(tmp_path):
    path = write(tmp_path, "big.pkl", reconstruct((10**7, 3)))
    assert path.stat().st_size < 200
    with pytest.raises(UnsafePickleError, match="more than 1,000,000 elements"):
        load_numpy_pickle(path)
    path = write(tmp_path, "deep.pkl", reconstruct((2, 2, 2)))
    with pytest.raises(UnsafePickleError, match="an array of 3 dimensions"):
        load_numpy_pickle(path)
    path = write(tmp_path, "small.pkl", reconstruct((4, 3)))
    assert load_numpy_pickle(path).shape == (4, 3)  # the same opcodes within the bounds load


def test_ndarray_cannot_be_called_directly(tmp_path):
    blob = b"\x80\x02cnumpy\nndarray\nJ" + struct.pack("<i", 10**7) + b"K\x03\x86C\x01b\x86R."
    path = write(tmp_path, "call.pkl", blob)
    with pytest.raises(UnsafePickleError, match="numpy.ndarray") as e:
        load_numpy_pickle(path)
    assert str(path) in str(e.value)


@pytest.mark.parametrize("protocol", range(pickle.HIGHEST_PROTOCOL + 1))
def test_too_many_elements_refused_on_every_protocol(tmp_path, protocol):
    path = write(tmp_path, "x.pkl", pickle.dumps(np.zeros(10**6 + 1, dtype=np.int8), protocol=protocol))
    with pytest.raises(UnsafePickleError, match="more than 1,000,000 elements"):
        load_numpy_pickle(path)
    path = write(tmp_path, "ok.pkl", pickle.dumps(np.zeros(10**6, dtype=np.int8), protocol=protocol))
    assert load_numpy_pickle(path).shape == (10**6,)


def test_total_array_bytes_are_bounded(tmp_path, monkeypatch):
    monkeypatch.setattr(safe_pickle, "MAX_TOTAL_ARRAY_BYTES", 1000)
    one = write(tmp_path, "one.pkl", pickle.dumps({"a": np.zeros(100)}))
    assert load_numpy_pickle(one)["a"].shape == (100,)
    two = write(tmp_path, "two.pkl", pickle.dumps({"a": np.zeros(100), "b": np.zeros(100)}))
    with pytest.raises(UnsafePickleError, match="MiB in all"):
        load_numpy_pickle(two)


def test_file_size_is_bounded_before_reading(tmp_path):
    path = tmp_path / "env_000_00.pkl"
    with open(path, "wb") as fh:  # sparse: takes no disk space
        fh.truncate(safe_pickle.MAX_FILE_BYTES + 1)
    with pytest.raises(UnsafePickleError, match="more than the 64 MiB") as e:
        load_numpy_pickle(path)
    assert str(path) in str(e.value)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs on this platform")
@pytest.mark.parametrize("via", ["load_numpy_pickle", "load_avoiding_demos"])
def test_fifo_in_place_of_a_data_file_is_refused_without_blocking(tmp_path, via):
    fifo = tmp_path / "env_000_00.pkl"
    os.mkfifo(fifo)
    fn = (lambda: load_numpy_pickle(fifo)) if via == "load_numpy_pickle" else (lambda: load_avoiding_demos(tmp_path))
    blocked, box = in_thread(fn)
    if blocked:  # release the reader so the thread ends, then fail
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
        pytest.fail("reading a FIFO blocked")
    assert isinstance(box.get("error"), UnsafePickleError), box
    assert "not a regular file" in str(box["error"]) and str(fifo) in str(box["error"])


def test_folder_in_place_of_a_data_file_is_refused(tmp_path):
    (tmp_path / "env_000_00.pkl").mkdir()
    with pytest.raises(UnsafePickleError, match="not a regular file"):
        load_avoiding_demos(tmp_path)


def test_opcode_count_is_bounded(tmp_path):
    path = write(tmp_path, "ops.pkl", b"\x80\x02" + b"N0" * (safe_pickle.MAX_OPCODES // 2 + 1) + b"N.")
    with pytest.raises(UnsafePickleError, match="more than 100,000 pickle opcodes"):
        load_numpy_pickle(path)


def test_nesting_depth_is_bounded(tmp_path):
    deep: list = [1.0]
    for _ in range(safe_pickle.MAX_DEPTH + 1):
        deep = [deep]
    with pytest.raises(UnsafePickleError, match="nested more than 16 deep"):
        load_numpy_pickle(write(tmp_path, "deep.pkl", pickle.dumps(deep)))
    shallow: list = [1.0]
    for _ in range(safe_pickle.MAX_DEPTH - 1):
        shallow = [shallow]
    assert load_numpy_pickle(write(tmp_path, "ok.pkl", pickle.dumps(shallow))) == shallow


def test_self_referencing_list_is_refused(tmp_path):
    loop: list = []
    loop.append(loop)
    with pytest.raises(UnsafePickleError):
        load_numpy_pickle(write(tmp_path, "loop.pkl", pickle.dumps({"robot": loop})))


SETS = r"sets are not admitted|global (__builtin__|builtins)\.(frozen)?set"  # protocols 0-3 call set(): a global


@pytest.mark.parametrize("obj,needle", [({1: 2.0}, "keys must be strings"), ({(1, 2): 2.0}, "keys must be strings"),
                                        ({1, 2}, SETS), (frozenset({1}), SETS)])
@pytest.mark.parametrize("protocol", [0, 2, pickle.HIGHEST_PROTOCOL])
def test_non_string_keys_and_sets_are_refused(tmp_path, obj, needle, protocol):
    with pytest.raises(UnsafePickleError, match=needle):
        load_numpy_pickle(write(tmp_path, "x.pkl", pickle.dumps(obj, protocol=protocol)))


def test_protocol_zero_memo_index_is_bounded(tmp_path):
    path = write(tmp_path, "put.pkl", b"(lp100000000000000000000\n.")
    with pytest.raises(UnsafePickleError, match="memo index"):
        load_numpy_pickle(path)


@pytest.mark.parametrize("value", [
    np.zeros(3, dtype=[("a", "f8")]),  # structured
    np.dtype(("f8", (1000, 1000))),  # a sub-array dtype of 8 MB items
    np.array(["x" * 40]),  # 160-byte unicode items
    np.zeros(2, dtype="M8[s]"),  # datetime
    np.array([None, 1], dtype=object),
])
def test_dtypes_outside_the_allow_list_are_refused(tmp_path, value):
    with pytest.raises(UnsafePickleError, match="is not admitted|-byte items"):
        load_numpy_pickle(write(tmp_path, "x.pkl", pickle.dumps(value, protocol=2)))


def test_tampered_dtype_state_is_refused(tmp_path):
    blob = pickle.dumps(np.arange(3.0), protocol=2)
    flags_zero = b"J\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00t"  # (..., elsize -1, alignment -1, flags 0)
    assert blob.count(flags_zero) == 1
    path = write(tmp_path, "x.pkl", blob.replace(flags_zero, flags_zero[:-3] + b"K\x3ft"))  # object flags
    with pytest.raises(UnsafePickleError, match="refused dtype state"):
        load_numpy_pickle(path)


def test_array_state_must_match_its_data(tmp_path):
    blob = pickle.dumps(np.arange(4.0), protocol=2)
    tampered = blob.replace(b"K\x04\x85", b"J" + struct.pack("<i", 10**6) + b"\x85")  # shape (4,) -> (10^6,)
    assert tampered != blob
    with pytest.raises(UnsafePickleError, match="must be 8000000 bytes"):
        load_numpy_pickle(write(tmp_path, "x.pkl", tampered))


@pytest.mark.parametrize("blob", [b"", b"\x80\x04", b"\x80\x02]q\x00(K\x01", b"\x80\x02\xff.", b"\x80\x02h\x07."])
def test_malformed_pickles_are_data_errors(tmp_path, blob):
    write(tmp_path, "env_000_00.pkl", blob)
    with pytest.raises(DataError, match="not a readable pickle") as e:
        load_avoiding_demos(tmp_path)
    assert "\n" not in str(e.value)


def test_cli_train_on_a_bomb_gives_one_error_line(tmp_path):
    data = tmp_path / "data" / "d3il" / "avoiding" / "data"
    write(data, "env_000_00.pkl", PROTO4 + robot_dict(memo_nested_lists(levels=5, width=20)))
    result = CliRunner().invoke(app, ["train", "--task", "avoiding", "--data", str(tmp_path / "data"),
                                      "--out", str(tmp_path / "run"), "--epochs", "1", "--no-progress"])
    single_error(result, "env_000_00.pkl", "more than 100,000 items")
    assert not (tmp_path / "run" / "model.safetensors").exists()


@pytest.mark.skipif(sys.platform != "linux", reason="RLIMIT_AS is enforced on Linux")
@pytest.mark.parametrize("case", ["memo bomb", "huge reconstruct"])
def test_bombs_are_refused_within_a_memory_and_time_bound(tmp_path, case):
    """The CLI on each bomb, in a child limited to 3 GiB of address space and 60 s: one error line."""
    import subprocess

    blob = (PROTO4 + robot_dict(memo_nested_lists(levels=8, width=100)) if case == "memo bomb"
            else reconstruct((10**7, 3)))
    data = tmp_path / "root" / "d3il" / "avoiding" / "data"
    write(data, "env_000_00.pkl", blob)
    limit = 3 * 1024**3
    code = (f"import resource, sys; resource.setrlimit(resource.RLIMIT_AS, ({limit}, {limit})); "
            "sys.argv = ['slfm'] + sys.argv[1:]; from slfm_cli.cli import main; main()")
    args = ["train", "--task", "avoiding", "--data", str(tmp_path / "root"), "--set", "env.backend=pointmass",
            "--out", str(tmp_path / "run"), "--no-progress"]
    result = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=60)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 1 and len(lines) == 1 and lines[0].startswith("error: "), result.stderr[-2000:]
    assert not (tmp_path / "run" / "model.safetensors").exists()
