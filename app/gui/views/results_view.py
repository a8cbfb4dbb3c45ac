"""The results view: one method's parameter maps (rho_d as RGB, rho_s and sigma with colour bars) and flags."""

from __future__ import annotations

import numpy as np
from PySide6.QtCore import Signal
from PySide6.QtWidgets import QComboBox, QHBoxLayout, QLabel, QVBoxLayout, QWidget

from app.gui.figures import draw_params, pixel_readout
from app.gui.plot_canvas import ReadoutCanvas
from app.methods.method_report import MethodReport, ReportError
from app.session.store import Results
from estimation.core.rig import RigConfig
from estimation.core.states import ESTIMATED, NO_SURFACE, diffuse_state, overall_state, specular_state


def coverage_text(report: MethodReport, flags: np.ndarray) -> str:
    """How the pixels were determined, in one line: each parameter's own share, then the overall states."""
    surface = overall_state(flags) != NO_SURFACE
    n = max(int(surface.sum()), 1)
    d = int((surface & (diffuse_state(flags) == ESTIMATED)).sum()) / n
    sp = int((surface & (specular_state(flags) == ESTIMATED)).sum()) / n
    c = report.coverage
    return (f"from own observations: rho_d {100 * d:.1f}%, rho_s and sigma {100 * sp:.1f}% of {n:,} surface pixels"
            f" · overall (worse of the two): estimated {100 * c.estimated:.1f}%, window-filled "
            f"{100 * c.window_filled:.1f}%, column-interpolated {100 * c.column_interpolated:.1f}%, not "
            f"estimable {100 * c.not_estimable:.1f}% · run time {report.wall_s['total']:.2f} s")


class ResultsView(QWidget):
    """A method chooser over the four maps."""

    method_chosen = Signal(str)

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.method_combo = QComboBox()
        self.method_combo.currentTextChanged.connect(self._chosen)
        self.summary = QLabel("")
        self.summary.setWordWrap(True)
        self.plots = ReadoutCanvas(10, 6.5)          # toolbar (zoom, pan, save), the maps, the pixel read-out
        self.canvas, self.toolbar, self.readout = self.plots.canvas, self.plots.toolbar, self.plots.readout
        self.canvas.message("no results yet: run an estimation")
        top = QHBoxLayout()
        top.addWidget(QLabel("method"))
        top.addWidget(self.method_combo)
        top.addWidget(self.summary, 1)
        box = QVBoxLayout(self)
        box.addLayout(top)
        box.addWidget(self.plots, 1)
        self._quiet = False

    def _chosen(self, method: str) -> None:
        """The operator picked a method."""
        if method and not self._quiet:
            self.method_chosen.emit(method)

    def set_methods(self, methods: list[str], current: str | None) -> None:
        """The methods with results (without re-emitting a choice)."""
        self._quiet = True
        self.method_combo.clear()
        self.method_combo.addItems(methods)
        if current in methods:
            self.method_combo.setCurrentText(current)
        self._quiet = False

    def show_results(self, method: str, results: Results, rig: RigConfig,
                     captures: dict[int, np.ndarray] | None = None) -> None:
        """Draw one method's maps; the read-out names each pixel's values, flags and captured values."""
        try:
            self.summary.setText(coverage_text(MethodReport.from_json(results.report), results.flags))
        except ReportError as e:
            self.summary.setText(f"{method}: {e}")

        def readout(row: int, col: int) -> str:
            return pixel_readout(row, col, results.params, results.flags, captures)

        self.canvas.show_figure(lambda fig: draw_params(fig, results.params, results.flags, rig, method, readout))

    def clear(self) -> None:
        """No results."""
        self.set_methods([], None)
        self.summary.setText("")
        self.canvas.message("no results yet: run an estimation")
