"""The range view: the range image colour-mapped with a colour bar, and the mesh normals shaded."""

from __future__ import annotations

import numpy as np
from PySide6.QtCore import Signal
from PySide6.QtWidgets import QHBoxLayout, QLabel, QPushButton, QVBoxLayout, QWidget

from app.gui.figures import draw_range
from app.gui.plot_canvas import PlotCanvas
from estimation.core.rig import RigConfig


class RangeView(QWidget):
    """A Range scan button over the two plots."""

    scan_requested = Signal()

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.scan_button = QPushButton("Range scan")
        self.scan_button.setToolTip("one turn of the head with every lamp off; stores range.exr")
        self.scan_button.clicked.connect(self.scan_requested)
        self.status = QLabel("")
        self.canvas = PlotCanvas(10, 4)
        self.canvas.message("no range scan yet: connect the lab, open or create a session, then Range scan")
        top = QHBoxLayout()
        top.addWidget(self.scan_button)
        top.addWidget(self.status, 1)
        box = QVBoxLayout(self)
        box.addLayout(top)
        box.addWidget(self.canvas, 1)

    def show_range(self, range_image: np.ndarray, normals: np.ndarray, rig: RigConfig) -> None:
        """Draw a range image and its normals."""
        n = int(np.isfinite(range_image).sum())
        self.status.setText(f"{n:,} of {range_image.size:,} pixels see the object")
        self.canvas.show_figure(lambda fig: draw_range(fig, range_image, normals, rig))

    def clear(self) -> None:
        """No range image (a new session)."""
        self.status.setText("")
        self.canvas.message("no range scan yet")
