"""The operator's main window: the abort button and messages on top, devices and session left, views as tabs."""

from __future__ import annotations

from PySide6.QtCore import Qt
from PySide6.QtGui import QCloseEvent, QFont, QKeySequence, QShortcut
from PySide6.QtWidgets import (
    QHBoxLayout,
    QLabel,
    QMainWindow,
    QPushButton,
    QSplitter,
    QTabWidget,
    QVBoxLayout,
    QWidget,
)

from app.configs import configs_dir
from app.gui.controller import Controller, Views
from app.gui.devices import DevicesPanel
from app.gui.message_bar import MessageBar
from app.gui.session_panel import SessionPanel
from app.gui.views.capture_view import CaptureView
from app.gui.views.estimate_view import EstimateView
from app.gui.views.plan_view import PlanView
from app.gui.views.range_view import RangeView
from app.gui.views.relight_view import RelightView
from app.gui.views.results_view import ResultsView
from app.methods.pipeline import METHODS, load_estimation_config

VIEW_NAMES = ("range", "plan", "capture", "estimate", "results", "relight")
ABORT_STYLE = ("QPushButton { background:#c62828; color:white; font-weight:bold; border-radius:4px; padding:6px 18px; }"
               "QPushButton:pressed { background:#8e0000; }")


def abort_button() -> QPushButton:
    """The large, always-visible emergency action."""
    b = QPushButton("ALL LAMPS OFF / ABORT")
    b.setToolTip("stop every running task and switch every lamp off (read back over the bus)  [Esc]")
    b.setMinimumHeight(46)
    font = QFont(b.font())
    font.setPointSizeF(font.pointSizeF() * 1.3)
    b.setFont(font)
    b.setStyleSheet(ABORT_STYLE)
    return b


class MainWindow(QMainWindow):
    """Builds the panels and views and hands them to the Controller."""

    def __init__(self, lab_path: str | None = None, rig_path: str | None = None) -> None:
        super().__init__()
        self.setWindowTitle("refscan: operator")
        lab = lab_path or str(configs_dir() / "lab-sim.toml")
        rig = rig_path or str(configs_dir() / "rig.toml")
        self.views = Views(
            messages=MessageBar(), devices=DevicesPanel(lab), session=SessionPanel(rig), range=RangeView(),
            plan=PlanView(), capture=CaptureView(),
            estimate=EstimateView(load_estimation_config(), list(METHODS)), results=ResultsView(),
            relight=RelightView())
        self.abort_button = abort_button()
        self.tabs = QTabWidget()
        v = self.views
        for title, view in (("Range", v.range), ("Plan", v.plan), ("Capture", v.capture),
                            ("Estimate", v.estimate), ("Results", v.results), ("Re-light", v.relight)):
            self.tabs.addTab(view, title)
        self.setCentralWidget(self._central())
        self.controller = Controller(self.views, self)
        self.abort_button.clicked.connect(self.controller.all_off_abort)
        QShortcut(QKeySequence(Qt.Key.Key_Escape), self, activated=self.controller.all_off_abort)
        self.shortcuts = self._shortcuts()
        self.resize(1480, 940)

    def _shortcuts(self) -> dict[str, QPushButton]:
        """Keys for the common actions (each presses its button, so a disabled action stays disabled) and Ctrl+1..6
        for the views; each button's tooltip says its key."""
        v = self.views
        keys = {"Ctrl+L": v.devices.connect_button, "Ctrl+R": v.range.scan_button, "Ctrl+P": v.plan.plan_button,
                "Ctrl+K": v.capture.capture_button, "Ctrl+E": v.estimate.run_button, "Ctrl+O": v.session.open_button}
        for key, button in keys.items():
            QShortcut(QKeySequence(key), self, activated=button.click)
            button.setToolTip(f"{button.toolTip() + '  ' if button.toolTip() else ''}[{key}]")
        for k, name in enumerate(VIEW_NAMES, start=1):
            QShortcut(QKeySequence(f"Ctrl+{k}"), self, activated=lambda name=name: self.show_view(name))
        return keys

    def _central(self) -> QWidget:
        """Top bar, message bar, and the left panels beside the tabs."""
        title = QLabel("<b>refscan</b> operator: connect → session → range scan → plan → capture → estimate → "
                       "re-light")
        top = QHBoxLayout()
        top.addWidget(title, 1)
        top.addWidget(self.abort_button)
        left = QWidget()
        lv = QVBoxLayout(left)
        lv.setContentsMargins(0, 0, 0, 0)
        lv.addWidget(self.views.devices)
        lv.addWidget(self.views.session, 1)
        split = QSplitter(Qt.Orientation.Horizontal)
        split.addWidget(left)
        split.addWidget(self.tabs)
        split.setSizes([430, 1050])
        central = QWidget()
        box = QVBoxLayout(central)
        box.addLayout(top)
        box.addWidget(self.views.messages)
        box.addWidget(split, 1)
        return central

    def show_view(self, name: str) -> None:
        """Bring one view's tab to the front (range, plan, capture, estimate, results, relight)."""
        if name not in VIEW_NAMES:
            raise ValueError(f"unknown view {name!r}; choose one of: {', '.join(VIEW_NAMES)}")
        self.tabs.setCurrentIndex(VIEW_NAMES.index(name))

    def closeEvent(self, event: QCloseEvent) -> None:  # noqa: N802 (Qt's name)
        """Closing aborts what runs, switches every lamp off and closes the lab."""
        self.controller.close()
        event.accept()
