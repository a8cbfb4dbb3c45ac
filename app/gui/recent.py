"""Recently opened sessions and lab files, remembered between runs of the GUI (QSettings, an INI file per user)."""

from __future__ import annotations

from PySide6.QtCore import QSettings

ORGANIZATION, APPLICATION = "refscan", "gui"
SESSIONS, LABS = "recent/sessions", "recent/labs"
KEEP = 8        # entries per list: what fits a drop-down without scrolling


def settings() -> QSettings:
    """The GUI's settings store (~/.config/refscan/gui.ini on Linux; tests point QSettings at a temp folder)."""
    return QSettings(QSettings.Format.IniFormat, QSettings.Scope.UserScope, ORGANIZATION, APPLICATION)


def recent(key: str) -> list[str]:
    """The remembered paths under key (SESSIONS or LABS), newest first."""
    value = settings().value(key, [])
    items = [value] if isinstance(value, str) else list(value or [])
    return [str(v) for v in items if v]


def remember(key: str, path: str) -> list[str]:
    """Put path first in the list under key (once, at most KEEP entries) and return the list."""
    items = [path, *[p for p in recent(key) if p != path]][:KEEP]
    store = settings()
    store.setValue(key, items)
    store.sync()
    return items
