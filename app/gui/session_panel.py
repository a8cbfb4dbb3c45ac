"""The session panel: start a new session or open a recorded one, and the session's steps as a checklist."""

from __future__ import annotations

from PySide6.QtCore import Qt, Signal
from PySide6.QtWidgets import (
    QFileDialog,
    QFormLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QLineEdit,
    QListWidget,
    QListWidgetItem,
    QPlainTextEdit,
    QPushButton,
    QSpinBox,
    QVBoxLayout,
    QWidget,
)

from app.gui.recent import SESSIONS, RecentBox, recent
from app.gui.steps import Step, next_step


def _browse_row(edit: QLineEdit, pick) -> QHBoxLayout:
    """A line edit with a '…' button that fills it from a dialog."""
    row = QHBoxLayout()
    row.addWidget(edit, 1)
    button = QPushButton("…")
    button.setMaximumWidth(28)
    button.clicked.connect(pick)
    row.addWidget(button)
    return row


class SessionPanel(QGroupBox):
    """New (object, rig config, size, output folder) or Open (a session folder); the checklist below."""

    # object name, rig config ("" = default), rows, cols, folder, operator, notes
    new_requested = Signal(str, str, int, int, str, str, str)
    open_requested = Signal(str)

    def __init__(self, rig_path: str, parent: QWidget | None = None) -> None:
        super().__init__("Session", parent)
        self.object_edit = QLineEdit("object")
        self.rig_edit = QLineEdit(rig_path)
        self.rows_spin, self.cols_spin = QSpinBox(), QSpinBox()
        for s in (self.rows_spin, self.cols_spin):
            s.setRange(0, 4096)
            s.setSpecialValueText("rig's")
            s.setValue(0)
        self.out_edit = QLineEdit()
        self.out_edit.setPlaceholderText("new, empty folder")
        self.operator_edit = QLineEdit()
        self.operator_edit.setPlaceholderText("who runs the session")
        self.notes_edit = QPlainTextEdit()
        self.notes_edit.setPlaceholderText("notes on the object and the session (recorded in session.toml)")
        self.notes_edit.setMaximumHeight(60)
        self.new_button = QPushButton("New session")
        self.new_button.clicked.connect(self._new)
        self.open_edit = QLineEdit()
        self.open_edit.setPlaceholderText("recorded session folder")
        self.open_button = QPushButton("Open")
        self.open_button.clicked.connect(lambda: self.open_requested.emit(self.open_edit.text().strip()))
        self.recent_combo = RecentBox("recent sessions ...", "no recent sessions",
                                      "sessions opened before (remembered between runs); choose one to open it",
                                      recent(SESSIONS))
        self.recent_combo.picked.connect(self._open_recent)
        self.path_label = QLabel("no session")
        self.path_label.setWordWrap(True)
        self.checklist = QListWidget()
        self.checklist.setWordWrap(True)
        self.checklist.setHorizontalScrollBarPolicy(Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
        self.checklist.setMinimumHeight(120)
        self.next_label = QLabel("")
        self._layout()

    def _layout(self) -> None:
        """Arrange the widgets."""
        form = QFormLayout()
        form.addRow("object name", self.object_edit)
        form.addRow("rig config", _browse_row(self.rig_edit, self._pick_rig))
        size = QHBoxLayout()
        size.addWidget(self.rows_spin)
        size.addWidget(QLabel("x"))
        size.addWidget(self.cols_spin)
        size.addStretch(1)
        form.addRow("rows x cols", size)
        form.addRow("output folder", _browse_row(self.out_edit, self._pick_out))
        form.addRow("operator", self.operator_edit)
        form.addRow("notes", self.notes_edit)
        open_row = _browse_row(self.open_edit, self._pick_open)
        open_row.addWidget(self.open_button)
        box = QVBoxLayout(self)
        box.addLayout(form)
        box.addWidget(self.new_button)
        box.addLayout(open_row)
        box.addWidget(self.recent_combo)
        box.addWidget(self.path_label)
        box.addWidget(self.checklist)
        box.addWidget(self.next_label)

    def _pick_rig(self) -> None:
        """Choose the rig TOML."""
        path, _ = QFileDialog.getOpenFileName(self, "Rig config", self.rig_edit.text(), "TOML (*.toml)")
        if path:
            self.rig_edit.setText(path)

    def _pick_out(self) -> None:
        """Choose the new session's folder."""
        path = QFileDialog.getExistingDirectory(self, "Output folder for the new session")
        if path:
            self.out_edit.setText(path)

    def _pick_open(self) -> None:
        """Choose a recorded session and open it."""
        path = QFileDialog.getExistingDirectory(self, "Recorded session")
        if path:
            self.open_edit.setText(path)
            self.open_requested.emit(path)

    def show_recent(self, paths: list[str]) -> None:
        """The remembered sessions, newest first."""
        self.recent_combo.show_paths(paths)

    def _open_recent(self, path: str) -> None:
        """Open a remembered session."""
        self.open_edit.setText(path)
        self.open_requested.emit(path)

    def _new(self) -> None:
        """Ask for a new session with the form's values."""
        self.new_requested.emit(self.object_edit.text().strip(), self.rig_edit.text().strip(),
                                self.rows_spin.value(), self.cols_spin.value(), self.out_edit.text().strip(),
                                self.operator_edit.text().strip(), self.notes_edit.toPlainText().strip())

    def show_steps(self, path: str, summary: str, steps: list[Step]) -> None:
        """Show the open session and which of its steps are done."""
        self.path_label.setText(f"<b>{summary}</b><br>{path}")
        self.checklist.clear()
        for s in steps:
            item = QListWidgetItem(f"{s.name}: {s.detail}")
            item.setFlags(Qt.ItemFlag.ItemIsEnabled)
            item.setCheckState(Qt.CheckState.Checked if s.done else Qt.CheckState.Unchecked)
            self.checklist.addItem(item)
        self.next_label.setText(next_step(steps))

    def step_done(self, name: str) -> bool:
        """Whether the checklist marks a step done (for tests and the window's title)."""
        for i in range(self.checklist.count()):
            item = self.checklist.item(i)
            if item.text().startswith(f"{name}:"):
                return item.checkState() == Qt.CheckState.Checked
        return False
