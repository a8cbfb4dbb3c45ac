"""A message strip under the toolbar: errors in red, notices in grey; stays until dismissed or replaced."""

from __future__ import annotations

from PySide6.QtCore import Qt
from PySide6.QtWidgets import QFrame, QHBoxLayout, QLabel, QPushButton, QWidget

STYLES = {"error": "background:#fde7e9; color:#8a0014; border:1px solid #e8a1a9; border-radius:3px;",
          "info": "background:#eef3f8; color:#1d3557; border:1px solid #c5d3e3; border-radius:3px;"}


class MessageBar(QFrame):
    """The last error or notice, with a dismiss button."""

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.label = QLabel("")
        self.label.setWordWrap(True)
        self.label.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
        close = QPushButton("×")
        close.setFlat(True)
        close.setMaximumWidth(24)
        close.clicked.connect(self.hide)
        row = QHBoxLayout(self)
        row.setContentsMargins(8, 3, 4, 3)
        row.addWidget(self.label, 1)
        row.addWidget(close)
        self.kind = ""
        self.hide()

    @property
    def text(self) -> str:
        """The message shown (empty when hidden)."""
        return "" if self.isHidden() else self.label.text()

    def show_message(self, text: str, kind: str = "info") -> None:
        """Show a message of kind 'error' or 'info'."""
        self.kind = kind
        self.setStyleSheet(f"MessageBar {{{STYLES[kind]}}}")
        self.label.setText(("Error: " if kind == "error" else "") + text)
        self.show()
