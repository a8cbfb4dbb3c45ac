"""A form over one frozen config dataclass (a method's knobs): one editor per field, read back with replace()."""

from __future__ import annotations

import dataclasses
import html
import re
import typing
from typing import Any

from PySide6.QtWidgets import QCheckBox, QComboBox, QFormLayout, QLabel, QLineEdit, QSpinBox, QWidget

# Words for the abbreviations of config key names, so a knob reads as words ("min_dtheta2_deg2" ->
# "minimum Δθ_r² (deg²)"); a key's unit comes from its suffix or from a "(unit)" in its documentation.
WORDS = {"min": "minimum", "max": "maximum", "cos": "cosine", "rel": "relative", "sd": "s.d.", "k": "factor k",
         "chi2": "χ²", "dtheta2": "Δθ_r²", "rho_d": "ρ_d", "rho_s": "ρ_s", "rho": "ρ", "sigma": "σ",
         "iter": "iterations", "tol": "tolerance", "compat": "compatibility"}
SUFFIX_UNITS = {"deg2": "deg²", "deg": "deg", "s": "s"}
DOC_UNIT = re.compile(r"\((m|rad|deg|deg\^2|s|px)\)")

# Fields with a fixed set of values (the configs validate them; these are shown as drop-downs).
CHOICES = {"variant": ("paper", "robust", "joint"), "init": ("radiosity", "local"),
           "initial": ("radiosity", "local")}


def knob_label(name: str, doc: str = "") -> str:
    """A config key in words with its unit: 'cos_min' -> 'minimum cosine', 'detect_theta_deg' -> 'detect θ (deg)'."""
    text = name.replace("rho_d", "rho-d").replace("rho_s", "rho-s")
    words = text.split("_")
    unit = SUFFIX_UNITS.get(words[-1]) if len(words) > 1 else None
    if unit:
        words = words[:-1]
    elif (found := DOC_UNIT.search(doc)) is not None:
        unit = found.group(1).replace("^2", "²")
    if len(words) > 1 and words[-1] in ("min", "max"):           # "cos_min" reads "minimum cosine"
        words = [words[-1], *words[:-1]]
    said = " ".join(WORDS.get(w.replace("-", "_"), w.replace("theta", "θ")) for w in words)
    return f"{said} ({unit})" if unit else said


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
                 parent: QWidget | None = None, *, docs: dict[str, str] | None = None) -> None:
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
            doc = (docs or {}).get(f.name, "")
            label = QLabel(knob_label(f.name, doc))
            tip = f"<b>{f.name}</b>: {html.escape(doc)}" if doc else f"<b>{f.name}</b>"
            for w in (label, self._editors[f.name]):
                w.setToolTip(tip)
            layout.addRow(label, self._editors[f.name])

    def editor(self, name: str) -> QWidget:
        """The editor of one field (tests set values through it)."""
        return self._editors[name]

    def value(self) -> Any:
        """The config with the edited values (the dataclass checks them: ValueError if one is invalid)."""
        return dataclasses.replace(self._config, **{k: _read(k, w) for k, w in self._editors.items()})
