"""A matplotlib figure inside a Qt widget (Agg through FigureCanvasQTAgg), redrawn by a drawing function."""

from __future__ import annotations

from collections.abc import Callable

from matplotlib.backends.backend_qtagg import FigureCanvasQTAgg
from matplotlib.figure import Figure
from PySide6.QtWidgets import QSizePolicy, QWidget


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
