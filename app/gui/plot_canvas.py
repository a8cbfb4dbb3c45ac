"""A matplotlib figure inside a Qt widget (Agg through FigureCanvasQTAgg), redrawn by a drawing function."""

from __future__ import annotations

from collections.abc import Callable

from matplotlib.backends.backend_qtagg import FigureCanvasQTAgg, NavigationToolbar2QT
from matplotlib.figure import Figure
from PySide6.QtCore import Qt
from PySide6.QtWidgets import QLabel, QSizePolicy, QVBoxLayout, QWidget


class PlotCanvas(FigureCanvasQTAgg):
    """A figure of a given size in inches; `show(draw)` clears it, lets draw(fig) fill it and repaints."""

    def __init__(self, width: float = 6.0, height: float = 3.5, parent: QWidget | None = None) -> None:
        super().__init__(Figure(figsize=(width, height), dpi=90))
        if parent is not None:
            self.setParent(parent)
        self.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Expanding)
        self.setMinimumSize(int(width * 30), int(height * 40))

    def show_figure(self, draw: Callable[[Figure], None]) -> None:
        """Redraw the figure with draw(fig)."""
        self.figure.clear()
        draw(self.figure)
        self.draw_idle()

    def message(self, text: str) -> None:
        """Show a line of text instead of a plot (e.g. "no range scan yet")."""
        def draw(fig: Figure) -> None:
            fig.text(0.5, 0.5, text, ha="center", va="center", fontsize=11, color="0.35", wrap=True)
        self.show_figure(draw)


class ReadoutCanvas(QWidget):
    """A PlotCanvas under matplotlib's navigation toolbar (zoom, pan, save a PNG) with a read-out line below: the
    text the image under the pointer gives for that point (its axes' format_coord; figures.py sets the pixel's)."""

    def __init__(self, width: float, height: float, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.canvas = PlotCanvas(width, height)
        self.toolbar = NavigationToolbar2QT(self.canvas, self)
        self.readout = QLabel("point at an image to read its pixel")
        self.readout.setWordWrap(True)
        self.readout.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
        self.canvas.mpl_connect("motion_notify_event", self._pointer)
        box = QVBoxLayout(self)
        box.setContentsMargins(0, 0, 0, 0)
        box.addWidget(self.toolbar)
        box.addWidget(self.canvas, 1)
        box.addWidget(self.readout)

    def _pointer(self, event: object) -> None:
        """The pointer moved over the canvas: the read-out of the point under it (nothing outside an image)."""
        ax = getattr(event, "inaxes", None)
        if ax is not None and ax.images and getattr(event, "xdata", None) is not None:
            text = ax.format_coord(event.xdata, event.ydata)
            if text:
                self.readout.setText(text)
