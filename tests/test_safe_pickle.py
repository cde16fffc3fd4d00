import os
import pickle

import numpy as np
import pytest

from slfm_cli.core.safe_pickle import UnsafePickleError, load_numpy_pickle


class _RunsShellOnLoad:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


class PlainRecord:
    def __init__(self):
        self.value = 3


def _write(path, obj, protocol=pickle.HIGHEST_PROTOCOL):
    path.write_bytes(pickle.dumps(obj, protocol=protocol))
    return path


def test_malicious_reduce_is_refused_and_never_runs(tmp_path):
    marker = tmp_path / "marker"
    path = _write(tmp_path / "evil.pkl", {"robot": _RunsShellOnLoad(marker)})
    with pytest.raises(UnsafePickleError, match=r"evil\.pkl.*(posix|os)\.system"):
        load_numpy_pickle(path)
    assert not marker.exists()


def test_custom_class_instance_is_refused(tmp_path):
    path = _write(tmp_path / "object.pkl", [PlainRecord()])
    with pytest.raises(UnsafePickleError, match="PlainRecord"):
        load_numpy_pickle(path)


def test_object_array_elements_are_checked(tmp_path):
    path = _write(tmp_path / "objects.pkl", np.array([PlainRecord()], dtype=object))
    with pytest.raises(UnsafePickleError):
        load_numpy_pickle(path)


@pytest.mark.parametrize("protocol", range(pickle.HIGHEST_PROTOCOL + 1))
def test_numpy_containers_round_trip(tmp_path, protocol):
    obj = {
        "robot": {
            "c_pos": np.arange(12.0).reshape(4, 3),
            "sim_step": np.arange(4, dtype=np.int64),
            "mask": np.array([True, False]),
            "f32": np.ones((2, 2), dtype=np.float32),
            "scalar": np.float64(1.5),
        },
        "meta": ["text", 7, (1.0, None)],
    }
    loaded = load_numpy_pickle(_write(tmp_path / "ok.pkl", obj, protocol))
    for key, value in obj["robot"].items():
        np.testing.assert_array_equal(loaded["robot"][key], value)
        assert np.asarray(loaded["robot"][key]).dtype == np.asarray(value).dtype
    assert loaded["meta"] == obj["meta"]


def test_error_is_a_value_error_with_one_line_message(tmp_path):
    path = _write(tmp_path / "evil.pkl", PlainRecord())
    with pytest.raises(ValueError) as info:
        load_numpy_pickle(path)
    assert "\n" not in str(info.value)
    assert str(path) in str(info.value)


def test_real_d3il_files_load_exactly_as_an_unrestricted_unpickler_loads_them():
    from tasks.data_root import avoiding_data_dir

    files = sorted(avoiding_data_dir().glob("env_*.pkl"))
    if not files:
        pytest.skip(f"D3IL data not found at {avoiding_data_dir()}")
    assert len(files) == 96
    for path in files:
        ours = load_numpy_pickle(path)
        with path.open("rb") as fh:
            reference = pickle.load(fh)  # the trusted dataset, to compare against
        assert ours.keys() == reference.keys() and ours["robot"].keys() == reference["robot"].keys()
        for key, value in reference["robot"].items():
            got = ours["robot"][key]
            assert type(got) is np.ndarray and got.dtype == value.dtype and got.shape == value.shape
            np.testing.assert_array_equal(got, value)


def test_numpy_scalar_and_protocol5_buffers_round_trip(tmp_path):
    obj = {"s": np.float32(2.5), "i": np.int64(-3), "a": np.arange(6, dtype=np.uint16).reshape(2, 3)}
    loaded = load_numpy_pickle(_write(tmp_path / "ok.pkl", obj, protocol=5))
    assert loaded["s"] == obj["s"] and loaded["s"].dtype == np.float32 and loaded["i"] == -3
    np.testing.assert_array_equal(loaded["a"], obj["a"])
    assert loaded["a"].flags.writeable
