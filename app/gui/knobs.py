"""A form over one frozen config dataclass (a method's knobs): one editor per field, read back with replace()."""

from __future__ import annotations

import dataclasses
import typing
from typing import Any

from PySide6.QtWidgets import QCheckBox, QComboBox, QFormLayout, QLineEdit, QSpinBox, QWidget

# Fields with a fixed set of values (the configs validate them; these are shown as drop-downs).
CHOICES = {"variant": ("paper", "robust", "joint"), "init": ("radiosity", "local"),
           "initial": ("radiosity", "local")}


def _editor(value: Any, choices: tuple[str, ...] | None) -> QWidget:
    """An editor widget for one value."""
    if isinstance(value, bool):
        w = QCheckBox()
        w.setChecked(value)
        return w
    if isinstance(value, int):
        w = QSpinBox()
        w.setRange(-1_000_000_000, 1_000_000_000)
        w.setValue(value)
        return w
    if isinstance(value, float):
        w = QLineEdit(repr(value))
        w.setProperty("float", True)
        return w
    if choices and value in choices:
        w = QComboBox()
        w.addItems(list(choices))
        w.setCurrentText(value)
        return w
    w = QLineEdit(str(value))
    return w


def _read(name: str, w: QWidget) -> Any:
    """The value an editor holds (a float field's text must be a number)."""
    if isinstance(w, QCheckBox):
        return w.isChecked()
    if isinstance(w, QSpinBox):
        return w.value()
    if w.property("float"):
        try:
            return float(w.text())
        except ValueError:
            raise ValueError(f"{name} = {w.text()!r} is not a number") from None
    if isinstance(w, QComboBox):
        return w.currentText()
    return w.text()


class KnobForm(QWidget):
    """Editors for the scalar fields of a config dataclass; `value()` is the edited copy (validated by it)."""

    def __init__(self, config: Any, valid_choices: dict[str, tuple[str, ...]] | None = None,
                 parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self._config = config
        self._editors: dict[str, QWidget] = {}
        layout = QFormLayout(self)
        layout.setContentsMargins(4, 2, 4, 2)
        choices = {**CHOICES, **(valid_choices or {})}
        hints = typing.get_type_hints(type(config))
        for f in dataclasses.fields(config):
            value = getattr(config, f.name)
            if not isinstance(value, (bool, int, float, str)) or hints.get(f.name) not in (bool, int, float, str):
                continue
            self._editors[f.name] = _editor(value, choices.get(f.name))
            layout.addRow(f.name.replace("_", " "), self._editors[f.name])

    def editor(self, name: str) -> QWidget:
        """The editor of one field (tests set values through it)."""
        return self._editors[name]

    def value(self) -> Any:
        """The config with the edited values (the dataclass checks them: ValueError if one is invalid)."""
        return dataclasses.replace(self._config, **{k: _read(k, w) for k, w in self._editors.items()})
