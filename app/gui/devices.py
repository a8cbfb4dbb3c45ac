"""The devices panel: which lab config, connect or disconnect, and each device's identity and state."""

from __future__ import annotations

from PySide6.QtCore import Qt, Signal
from PySide6.QtWidgets import (
    QAbstractItemView,
    QComboBox,
    QFileDialog,
    QGroupBox,
    QHBoxLayout,
    QHeaderView,
    QLabel,
    QLineEdit,
    QPushButton,
    QTableWidget,
    QTableWidgetItem,
    QVBoxLayout,
    QWidget,
)

from app.acquisition.turntable import scene_names
from app.gui.lab_link import DeviceRow
from app.gui.recent import LABS, RecentBox, recent


class DevicesPanel(QGroupBox):
    """Lab config path, the scene on a simulated turntable, Connect / Disconnect, and the device table."""

    connect_requested = Signal(str, str)      # lab config path, scene
    disconnect_requested = Signal()
    refresh_requested = Signal()

    def __init__(self, lab_path: str, parent: QWidget | None = None) -> None:
        super().__init__("Devices", parent)
        self.lab_edit = QLineEdit(lab_path)
        self.lab_edit.setToolTip("lab TOML: with a [sim] table and no digitizer port, the simulated lab is started "
                                 "in this process; otherwise the ports it names are opened")
        browse = QPushButton("…")
        browse.setMaximumWidth(28)
        browse.clicked.connect(self._browse)
        self.recent_labs = RecentBox("recent ...", "no recent labs",
                                     "lab files connected to before (remembered between runs)", recent(LABS))
        self.recent_labs.picked.connect(self.lab_edit.setText)
        self.scene_combo = QComboBox()
        self.scene_combo.addItems(list(scene_names()))
        self.scene_combo.setCurrentText("duck")
        self.scene_combo.setToolTip("what the simulated digitizer has on its turntable (a recorded session's own "
                                    "scene wins)")
        self.connect_button = QPushButton("Connect")
        self.connect_button.clicked.connect(self._connect)
        self.disconnect_button = QPushButton("Disconnect")
        self.disconnect_button.clicked.connect(self.disconnect_requested)
        self.refresh_button = QPushButton("Refresh")
        self.refresh_button.clicked.connect(self.refresh_requested)
        self.state_label = QLabel("not connected")
        self.table = QTableWidget(0, 3)
        self.table.setHorizontalHeaderLabels(["device", "identity / endpoint", "state"])
        header = self.table.horizontalHeader()
        header.setSectionResizeMode(0, QHeaderView.ResizeMode.ResizeToContents)
        header.setSectionResizeMode(1, QHeaderView.ResizeMode.Stretch)
        header.setSectionResizeMode(2, QHeaderView.ResizeMode.Interactive)
        header.resizeSection(2, 130)
        self.table.setWordWrap(True)
        self.table.setHorizontalScrollBarPolicy(Qt.ScrollBarPolicy.ScrollBarAlwaysOff)
        self.table.verticalHeader().setVisible(False)
        self.table.setEditTriggers(QAbstractItemView.EditTrigger.NoEditTriggers)
        self.table.setFixedHeight(160)
        self._layout(browse)
        self.set_connected(False)

    def show_recent(self, paths: list[str]) -> None:
        """The remembered lab files, newest first."""
        self.recent_labs.show_paths(paths)

    def _layout(self, browse: QPushButton) -> None:
        """Arrange the widgets."""
        row1 = QHBoxLayout()
        row1.addWidget(QLabel("lab config"))
        row1.addWidget(self.lab_edit, 1)
        row1.addWidget(browse)
        row1.addWidget(self.recent_labs)
        row2 = QHBoxLayout()
        row2.addWidget(QLabel("simulated scene"))
        row2.addWidget(self.scene_combo)
        row2.addStretch(1)
        row2.addWidget(self.connect_button)
        row2.addWidget(self.disconnect_button)
        row2.addWidget(self.refresh_button)
        box = QVBoxLayout(self)
        box.addLayout(row1)
        box.addLayout(row2)
        box.addWidget(self.state_label)
        box.addWidget(self.table)

    def _browse(self) -> None:
        """Pick a lab TOML."""
        path, _ = QFileDialog.getOpenFileName(self, "Lab config", self.lab_edit.text(), "TOML (*.toml)")
        if path:
            self.lab_edit.setText(path)

    def _connect(self) -> None:
        """Ask to connect with the current settings."""
        self.connect_requested.emit(self.lab_edit.text().strip(), self.scene_combo.currentText())

    def set_connected(self, connected: bool, busy: bool = False) -> None:
        """Enable the buttons that make sense now."""
        self.connect_button.setEnabled(not connected and not busy)
        self.disconnect_button.setEnabled(connected and not busy)
        self.refresh_button.setEnabled(connected)
        self.lab_edit.setEnabled(not connected)
        self.scene_combo.setEnabled(not connected)
        if not connected:
            self.state_label.setText("connecting…" if busy else "not connected")

    def show_rows(self, rows: list[DeviceRow], summary: str) -> None:
        """Fill the device table."""
        self.state_label.setText(summary)
        self.table.setRowCount(len(rows))
        for i, r in enumerate(rows):
            for j, text in enumerate((r.name, f"{r.identity}\n{r.endpoint}", r.state)):
                self.table.setItem(i, j, QTableWidgetItem(text))
        self.table.resizeRowsToContents()

    def set_state(self, device: str, text: str) -> None:
        """Update one device's state cell (from acquisition events, without asking the device)."""
        for i in range(self.table.rowCount()):
            item = self.table.item(i, 0)
            if item is not None and item.text() == device:
                self.table.setItem(i, 2, QTableWidgetItem(text))

    def clear_rows(self) -> None:
        """Empty the device table."""
        self.table.setRowCount(0)
