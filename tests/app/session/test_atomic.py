"""app/session/atomic.py: appended lines never glue onto a torn one; a directory is published whole."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.session.atomic import append_line, atomic_dir, unterminated_tail


def test_append_line_finishes_a_torn_last_line_before_the_new_one(tmp_path: Path) -> None:
    log = tmp_path / "log.jsonl"
    log.write_bytes(b'{"a": 1}\n{"b": ')
    append_line(log, '{"c": 3}')
    assert log.read_bytes() == b'{"a": 1}\n{"b": \n{"c": 3}\n'


def test_unterminated_tail_is_the_bytes_after_the_last_newline(tmp_path: Path) -> None:
    log = tmp_path / "log.jsonl"
    log.write_bytes(b'{"a": 1}\n{"b": ')
    assert unterminated_tail(log) == b'{"b": '


@pytest.mark.parametrize("content", [None, b"", b'{"a": 1}\n'])
def test_unterminated_tail_of_a_missing_empty_or_terminated_file_is_empty(tmp_path: Path,
                                                                         content: bytes | None) -> None:
    log = tmp_path / "log.jsonl"
    if content is not None:
        log.write_bytes(content)
    assert unterminated_tail(log) == b""


def test_atomic_dir_publishes_the_directory_whole(tmp_path: Path) -> None:
    with atomic_dir(tmp_path / "s") as tmp:
        (tmp / "a.txt").write_text("a")
        assert not (tmp_path / "s").exists()
    assert (tmp_path / "s" / "a.txt").read_text() == "a" and [p.name for p in tmp_path.iterdir()] == ["s"]


def test_atomic_dir_removes_only_its_own_temp_directory_on_failure(tmp_path: Path) -> None:
    with pytest.raises(RuntimeError), atomic_dir(tmp_path / "s") as tmp:
        (tmp / "a.txt").write_text("a")
        raise RuntimeError("half-way")
    assert list(tmp_path.iterdir()) == []


def test_atomic_dir_refuses_a_non_empty_directory_and_leaves_it(tmp_path: Path) -> None:
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "keep.txt").write_text("k")
    with pytest.raises(FileExistsError), atomic_dir(tmp_path / "s"):
        pass
    assert (tmp_path / "s" / "keep.txt").read_text() == "k"
