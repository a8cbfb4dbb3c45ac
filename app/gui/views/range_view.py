"""The range view: the range image colour-mapped with a colour bar, and the mesh normals shaded."""

from __future__ import annotations

import numpy as np
from PySide6.QtCore import Signal
from PySide6.QtWidgets import QHBoxLayout, QLabel, QPushButton, QVBoxLayout, QWidget

from app.gui.figures import draw_range
from app.gui.plot_canvas import ReadoutCanvas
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
        self.plots = ReadoutCanvas(10, 4)            # toolbar (zoom, pan, save), the plots, the pixel read-out
        self.canvas, self.readout = self.plots.canvas, self.plots.readout
        self.canvas.message("no range scan yet: connect the lab, open or create a session, then Range scan")
        top = QHBoxLayout()
        top.addWidget(self.scan_button)
        top.addWidget(self.status, 1)
        box = QVBoxLayout(self)
        box.addLayout(top)
        box.addWidget(self.plots, 1)

    def show_range(self, range_image: np.ndarray, normals: np.ndarray, rig: RigConfig) -> None:
        """Draw a range image and its normals."""
        n = int(np.isfinite(range_image).sum())
        self.status.setText(f"{n:,} of {range_image.size:,} pixels see the object")
        def readout(row: int, col: int) -> str:
            r, n = range_image[row, col], normals[row, col]
            if not np.isfinite(r):
                return f"row {row}, col {col}: no surface (the ray missed the object)"
            return (f"row {row}, col {col}: range {abs(float(r)):.5f} m from the axis, normal ({n[0]:.3f}, "
                    f"{n[1]:.3f}, {n[2]:.3f})")

        self.canvas.show_figure(lambda fig: draw_range(fig, range_image, normals, rig, readout))

    def clear(self) -> None:
        """No range image (a new session)."""
        self.status.setText("")
        self.canvas.message("no range scan yet")
