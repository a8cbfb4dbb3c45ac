"""Recently opened sessions and lab files, remembered between runs of the GUI (QSettings, an INI file per user)."""

from __future__ import annotations

from PySide6.QtCore import QSettings, Signal
from PySide6.QtWidgets import QComboBox, QWidget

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


class RecentBox(QComboBox):
    """A drop-down of remembered paths under a placeholder line; choosing one emits `picked(path)`."""

    picked = Signal(str)

    def __init__(self, placeholder: str, empty: str, tooltip: str, paths: list[str],
                 parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self._placeholder, self._empty = placeholder, empty
        self.setToolTip(tooltip)
        self.textActivated.connect(self._activated)
        self.show_paths(paths)

    def show_paths(self, paths: list[str]) -> None:
        """The remembered paths, newest first, under the placeholder line."""
        self.clear()
        self.addItem(self._placeholder if paths else self._empty)
        self.addItems(paths)

    def _activated(self, path: str) -> None:
        """A path was chosen (the placeholder line does nothing)."""
        if self.currentIndex() > 0:
            self.picked.emit(path)
