"""app/session/exr.py: EXR round trips, the OpenEXR traps, atomic writes and errors."""

from __future__ import annotations

import numpy as np
import OpenEXR
import pytest

from app.session.exr import ExrError, read_exr, write_exr


def _rng() -> np.random.Generator:
    return np.random.default_rng(7)


def test_rgb_float32_round_trip_is_bit_exact(tmp_path):
    rgb = _rng().random((5, 7, 3), dtype=np.float32)
    rgb[0, 0] = np.nan
    write_exr(tmp_path / "a.exr", {"RGB": rgb})
    ch, _ = read_exr(tmp_path / "a.exr", separate=False)
    assert ch["RGB"].dtype == np.float32
    assert np.array_equal(ch["RGB"].view(np.uint32), rgb.view(np.uint32))


def test_rgb_is_stored_as_r_g_b_channels(tmp_path):
    rgb = _rng().random((4, 3, 3), dtype=np.float32)
    write_exr(tmp_path / "a.exr", {"RGB": rgb})
    ch, _ = read_exr(tmp_path / "a.exr")
    assert sorted(ch) == ["B", "G", "R"]
    assert np.array_equal(ch["G"], rgb[..., 1])


def test_named_rgb_is_stored_as_dotted_channels(tmp_path):
    rho = _rng().random((4, 3, 3), dtype=np.float32)
    write_exr(tmp_path / "a.exr", {"rho_d": rho, "sigma": rho[..., 0].copy()})
    ch, _ = read_exr(tmp_path / "a.exr")
    assert sorted(ch) == ["rho_d.B", "rho_d.G", "rho_d.R", "sigma"]
    grouped, _ = read_exr(tmp_path / "a.exr", separate=False)
    assert np.array_equal(grouped["rho_d"], rho)


def test_single_channel_round_trip_is_bit_exact(tmp_path):
    r = _rng().random((6, 9), dtype=np.float32)
    write_exr(tmp_path / "r.exr", {"r": r})
    ch, _ = read_exr(tmp_path / "r.exr")
    assert ch["r"].shape == (6, 9)
    assert np.array_equal(ch["r"], r)


def test_uint32_flags_round_trip_as_uint(tmp_path):
    flags = np.array([[0, 1, 2**32 - 1], [7, 8, 2**31]], dtype=np.uint32)
    write_exr(tmp_path / "f.exr", {"flags": flags})
    ch, _ = read_exr(tmp_path / "f.exr")
    assert ch["flags"].dtype == np.uint32
    assert np.array_equal(ch["flags"], flags)


def test_row_zero_is_the_first_scanline(tmp_path):
    r = np.arange(12, dtype=np.float32).reshape(4, 3)
    write_exr(tmp_path / "r.exr", {"r": r})
    with OpenEXR.File(str(tmp_path / "r.exr"), separate_channels=True) as f:
        assert np.array_equal(f.channels()["r"].pixels[0], [0, 1, 2])


def test_non_contiguous_input_is_written_correctly(tmp_path):
    base = _rng().random((8, 10, 3), dtype=np.float32)
    flipped = base[::-1, ::2]
    write_exr(tmp_path / "v.exr", {"RGB": flipped, "r": base[..., 1].T[:8, :5]})
    ch, _ = read_exr(tmp_path / "v.exr", separate=False)
    assert np.array_equal(ch["RGB"], flipped)
    assert np.array_equal(ch["r"], base[..., 1].T[:8, :5])


def test_float64_input_is_converted_to_float32(tmp_path):
    r = _rng().random((3, 4))
    write_exr(tmp_path / "d.exr", {"r": r})
    ch, _ = read_exr(tmp_path / "d.exr")
    assert ch["r"].dtype == np.float32
    assert np.array_equal(ch["r"], r.astype(np.float32))


def test_caller_channels_dict_is_not_mutated(tmp_path):
    r = np.ones((2, 3), dtype=np.float32)
    channels = {"r": r}
    write_exr(tmp_path / "c.exr", channels)
    assert channels["r"] is r


def test_header_attributes_round_trip(tmp_path):
    write_exr(tmp_path / "h.exr", {"r": np.zeros((2, 2))}, {"lamp": 17, "units": "m", "meta": '{"a": 1}'})
    _, header = read_exr(tmp_path / "h.exr")
    assert header == {"lamp": 17, "units": "m", "meta": '{"a": 1}'}


def test_header_int_too_large_is_refused(tmp_path):
    with pytest.raises(ExrError, match="32-bit"):
        write_exr(tmp_path / "h.exr", {"r": np.zeros((2, 2))}, {"n": 2**40})


def test_header_dict_value_is_refused(tmp_path):
    with pytest.raises(ExrError, match="JSON string"):
        write_exr(tmp_path / "h.exr", {"r": np.zeros((2, 2))}, {"meta": {"a": 1}})


def test_failed_write_keeps_old_file_and_leaves_no_temp(tmp_path):
    path = tmp_path / "a.exr"
    old = np.full((3, 3), 5.0, dtype=np.float32)
    write_exr(path, {"r": old})
    before = path.read_bytes()
    with pytest.raises(ExrError, match="complex"):
        write_exr(path, {"r": np.zeros((3, 3), dtype=complex)})
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["a.exr"]


def test_write_failing_inside_openexr_removes_temp_and_keeps_old_file(tmp_path, monkeypatch):
    path = tmp_path / "a.exr"
    write_exr(path, {"r": np.zeros((3, 3), dtype=np.float32)})
    before = path.read_bytes()

    def broken_write(self, filename):
        with open(filename, "wb") as f:
            f.write(b"partial")
        raise RuntimeError("disk full")

    monkeypatch.setattr(OpenEXR.File, "write", broken_write)
    with pytest.raises(ExrError, match="disk full"):
        write_exr(path, {"r": np.ones((3, 3), dtype=np.float32)})
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["a.exr"]


def test_successful_write_leaves_no_temp_file(tmp_path):
    write_exr(tmp_path / "a.exr", {"r": np.zeros((2, 2))})
    write_exr(tmp_path / "a.exr", {"r": np.ones((2, 2))})
    assert [p.name for p in tmp_path.iterdir()] == ["a.exr"]


def test_channels_of_different_shapes_are_refused(tmp_path):
    with pytest.raises(ExrError, match="differ in shape"):
        write_exr(tmp_path / "a.exr", {"a": np.zeros((2, 2)), "b": np.zeros((3, 2))})


def test_missing_file_error_names_the_file(tmp_path):
    path = tmp_path / "nope.exr"
    with pytest.raises(ExrError, match="nope.exr: no such file"):
        read_exr(path)


def test_corrupt_file_error_is_one_line_and_names_the_file(tmp_path):
    path = tmp_path / "bad.exr"
    path.write_bytes(b"not an exr file at all")
    with pytest.raises(ExrError) as e:
        read_exr(path)
    assert str(path) in str(e.value)
    assert "\n" not in str(e.value)


def test_truncated_file_is_an_exr_error(tmp_path):
    path = tmp_path / "t.exr"
    write_exr(path, {"RGB": _rng().random((64, 64, 3))})
    path.write_bytes(path.read_bytes()[:300])
    with pytest.raises(ExrError, match="t.exr"):
        read_exr(path)


def test_exr_error_is_a_value_error():
    assert issubclass(ExrError, ValueError)
