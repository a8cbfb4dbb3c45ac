"""The simulated lab's own drop folder in the system temporary folder, named for its owner process, and the sweep
that removes the ones whose owner died without cleaning up (kill -9, power loss).

A lab with `[digitizer] drop_folder = ""` makes `<tmp>/refscan-drop-<pid>-<random>` and removes it when it stops
(also on Ctrl-C, SIGTERM and SIGHUP of `refscan scan`, which unwind like Ctrl-C). After kill -9 nothing can run, so
every lab that makes its own drop folder first removes those of owners that are gone: same user, the pid in the
name no longer running. A folder whose pid has been reused by a live process is left until that process ends.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
from pathlib import Path

log = logging.getLogger(__name__)
PREFIX = "refscan-drop-"


def make_drop_folder(parent: Path | None = None) -> Path:
    """A new drop folder owned by this process, after sweeping those of dead owners."""
    where = Path(parent or tempfile.gettempdir())
    sweep_stale(where)
    return Path(tempfile.mkdtemp(prefix=f"{PREFIX}{os.getpid()}-", dir=where))


def sweep_stale(parent: Path | None = None) -> list[Path]:
    """Remove this user's drop folders whose owner process is gone; returns what was removed."""
    where = Path(parent or tempfile.gettempdir())
    removed = []
    for folder in sorted(where.glob(f"{PREFIX}*-*")):
        pid = owner_pid(folder)
        if pid is None or _alive(pid) or not _ours(folder):
            continue
        shutil.rmtree(folder, ignore_errors=True)
        if not folder.exists():
            log.warning("removed the drop folder %s left by process %d, which is gone", folder, pid)
            removed.append(folder)
    return removed


def owner_pid(folder: Path) -> int | None:
    """The pid in a drop folder's name (None if the name has none)."""
    head = folder.name.removeprefix(PREFIX).split("-", 1)[0]
    return int(head) if head.isdigit() and folder.name.startswith(PREFIX) else None


def _alive(pid: int) -> bool:
    """Whether a process with this pid exists (one of another user's counts as alive)."""
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _ours(folder: Path) -> bool:
    """A real directory (not a link) of this user."""
    try:
        st = folder.lstat()
    except OSError:
        return False
    return folder.is_dir() and not folder.is_symlink() and st.st_uid == os.getuid()
