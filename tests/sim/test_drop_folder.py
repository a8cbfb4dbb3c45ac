"""The simulated lab's own drop folders: named for their owner process, swept once the owner is gone."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from sim.drop_folder import PREFIX, make_drop_folder, owner_pid, sweep_stale


def dead_pid() -> int:
    """The pid of a process that has ended (and been reaped)."""
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_a_new_drop_folder_is_named_for_this_process(tmp_path: Path) -> None:
    folder = make_drop_folder(tmp_path)
    assert folder.parent == tmp_path and owner_pid(folder) == os.getpid()


def test_sweep_removes_the_folder_of_a_dead_owner_with_its_images(tmp_path: Path) -> None:
    stale = tmp_path / f"{PREFIX}{dead_pid()}-abc"
    stale.mkdir()
    (stale / "scan_000001.exr").write_bytes(b"v/1\x01")
    assert sweep_stale(tmp_path) == [stale] and not stale.exists()


def test_sweep_keeps_the_folders_of_live_owners_and_names_without_a_pid(tmp_path: Path) -> None:
    mine = make_drop_folder(tmp_path)
    parent = tmp_path / f"{PREFIX}{os.getppid()}-xyz"
    old_style = tmp_path / f"{PREFIX}k2j4h5"
    for folder in (parent, old_style):
        folder.mkdir()
    assert sweep_stale(tmp_path) == [] and mine.is_dir() and parent.is_dir() and old_style.is_dir()


def test_making_a_drop_folder_sweeps_the_stale_ones_first(tmp_path: Path) -> None:
    stale = tmp_path / f"{PREFIX}{dead_pid()}-abc"
    stale.mkdir()
    make_drop_folder(tmp_path)
    assert not stale.exists()


def test_sweep_leaves_a_symlink_with_a_dead_pid_alone(tmp_path: Path) -> None:
    target = tmp_path / "elsewhere"
    target.mkdir()
    (target / "keep.txt").write_text("x")
    link = tmp_path / f"{PREFIX}{dead_pid()}-lnk"
    link.symlink_to(target)
    assert sweep_stale(tmp_path) == [] and (target / "keep.txt").is_file()
