"""The capture view: progress per lamp and overall with the time remaining, the last captures, the event log."""

from __future__ import annotations

import time

import numpy as np
from PySide6.QtCore import QSize, Qt, Signal
from PySide6.QtGui import QIcon, QPixmap
from PySide6.QtWidgets import (
    QHBoxLayout,
    QLabel,
    QListView,
    QListWidget,
    QListWidgetItem,
    QPlainTextEdit,
    QProgressBar,
    QPushButton,
    QVBoxLayout,
    QWidget,
)

from app.acquisition.events import AcquisitionEvent, Stage
from app.gui.imaging import to_qimage

THUMBS = 12
THUMB_SIZE = QSize(96, 96)


def remaining_seconds(seconds: float, k: int, n: int, k0: int, percent: int | None) -> float | None:
    """Time left from the elapsed time and the fraction of this run's captures done (k0 were stored before)."""
    todo = n - k0
    done = (k - k0) + (percent or 0) / 100.0
    if todo <= 0 or done <= 0:
        return None
    return max(0.0, seconds / done * (todo - done))


class CaptureView(QWidget):
    """Capture / Abort, two progress bars, the thumbnail strip and the log."""

    capture_requested = Signal()
    abort_requested = Signal()

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.capture_button = QPushButton("Capture")
        self.capture_button.setToolTip("app.acquisition.run: each planned lamp not yet stored, alone and verified by "
                                       "read-back; range scan and plan first if they are missing")
        self.capture_button.clicked.connect(self.capture_requested)
        self.abort_button = QPushButton("Abort capture")
        self.abort_button.clicked.connect(self.abort_requested)
        self.lamp_bar = QProgressBar()
        self.lamp_bar.setFormat("no lamp")
        self.overall_bar = QProgressBar()
        self.overall_bar.setFormat("%v of %m lamps")
        self.overall_bar.setMaximum(1)
        self.overall_bar.setValue(0)
        self.eta_label = QLabel("")
        self.thumbs = QListWidget()
        self.thumbs.setViewMode(QListView.ViewMode.IconMode)
        self.thumbs.setFlow(QListView.Flow.LeftToRight)
        self.thumbs.setWrapping(False)
        self.thumbs.setIconSize(THUMB_SIZE)
        self.thumbs.setFixedHeight(THUMB_SIZE.height() + 44)
        self.log_view = QPlainTextEdit()
        self.log_view.setReadOnly(True)
        self.log_view.setMaximumBlockCount(5000)
        self._k0: int | None = None
        self._layout()
        self.set_state(False, False)

    def _layout(self) -> None:
        """Arrange the widgets."""
        top = QHBoxLayout()
        top.addWidget(self.capture_button)
        top.addWidget(self.abort_button)
        top.addWidget(self.eta_label, 1)
        bars = QVBoxLayout()
        for text, bar in (("this lamp", self.lamp_bar), ("overall", self.overall_bar)):
            row = QHBoxLayout()
            label = QLabel(text)
            label.setMinimumWidth(70)
            row.addWidget(label)
            row.addWidget(bar, 1)
            bars.addLayout(row)
        box = QVBoxLayout(self)
        box.addLayout(top)
        box.addLayout(bars)
        box.addWidget(QLabel("last captures (newest first, each exposed on its own)"))
        box.addWidget(self.thumbs)
        box.addWidget(QLabel("events and faults"))
        box.addWidget(self.log_view, 1)

    def set_state(self, running: bool, can_capture: bool) -> None:
        """Capture while idle (and connected with a session), Abort while running."""
        self.capture_button.setEnabled(can_capture and not running)
        self.abort_button.setEnabled(running)

    def begin(self) -> None:
        """A new acquisition run starts."""
        self._k0 = None
        self.lamp_bar.setValue(0)
        self.eta_label.setText("starting…")

    def on_event(self, ev: AcquisitionEvent) -> None:
        """Show one acquisition event."""
        if ev.n:
            self.overall_bar.setMaximum(ev.n)
            self.overall_bar.setValue(ev.k)
        if ev.stage in (Stage.CAPTURE, Stage.RANGE) and ev.percent is not None:
            what = "range scan" if ev.stage == Stage.RANGE else f"lamp {ev.lamp}"
            self.lamp_bar.setValue(ev.percent)
            self.lamp_bar.setFormat(f"{what}: %p%")
        if ev.stage == Stage.CAPTURE:
            if self._k0 is None:
                self._k0 = ev.k
            left = remaining_seconds(ev.seconds, ev.k, ev.n, self._k0, ev.percent)
            eta = f" · about {left:.0f} s remaining" if left is not None else ""
            self.eta_label.setText(f"{ev.k} of {ev.n} stored · {ev.seconds:.1f} s elapsed{eta}")
        if ev.final:
            self.eta_label.setText(f"{ev.stage.value}: {ev.message} ({ev.seconds:.1f} s)")
        if ev.percent is None or ev.final:
            self.log_line(f"{ev.stage.value}: {ev.message}", fault=ev.stage == Stage.FAILED)

    def show_counts(self, k: int, n: int) -> None:
        """Overall progress of a recorded session."""
        self.overall_bar.setMaximum(max(n, 1))
        self.overall_bar.setValue(k)

    def add_thumbnail(self, lamp: int, rgb: np.ndarray) -> None:
        """Put a capture (uint8 [H, W, 3], row 0 at the bottom) at the front of the strip."""
        pix = QPixmap.fromImage(to_qimage(rgb)).scaled(THUMB_SIZE, Qt.AspectRatioMode.KeepAspectRatio,
                                                       Qt.TransformationMode.SmoothTransformation)
        item = QListWidgetItem(QIcon(pix), f"lamp {lamp}")
        self.thumbs.insertItem(0, item)
        while self.thumbs.count() > THUMBS:
            self.thumbs.takeItem(self.thumbs.count() - 1)

    def clear(self) -> None:
        """A new session."""
        self.thumbs.clear()
        self.lamp_bar.setValue(0)
        self.lamp_bar.setFormat("no lamp")
        self.overall_bar.setValue(0)
        self.eta_label.setText("")

    def log_line(self, text: str, fault: bool = False, stamp: bool = True) -> None:
        """Append a line, time-stamped unless it carries its own time (faults in red)."""
        stamp = time.strftime("%H:%M:%S") if stamp else ""
        if fault:
            self.log_view.appendHtml(f'<span style="color:#b00020">{stamp} FAULT {_escape(text)}</span>')
        else:
            self.log_view.appendHtml(f"{stamp} {_escape(text)}".strip())


def _escape(text: str) -> str:
    """HTML-escape a log line."""
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
