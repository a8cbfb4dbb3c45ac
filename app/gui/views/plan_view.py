"""The plan view: the lamp grid with the picks, the Table 1 row and the Fig. 8 coverage curves; edit by clicking."""

from __future__ import annotations

from PySide6.QtCore import Signal
from PySide6.QtGui import QFont
from PySide6.QtWidgets import QComboBox, QHBoxLayout, QLabel, QPushButton, QVBoxLayout, QWidget

from app.acquisition.planning import PlanOutcome, draw_coverage
from app.gui.plot_canvas import PlotCanvas
from app.gui.views.lamp_grid import LampGrid
from estimation.planning.planner import CLASSIFICATIONS, PLANNERS


def table1_text(report: dict) -> str:
    """The Table 1 row with its column names."""
    return ("Table 1 row: lamps (for full diffuse) · diffuse · specular · specular with all 60 = "
            f"<b>{report['table1']}</b>")


class PlanView(QWidget):
    """Plan (the planner), Save plan / Reset for the operator's edits, the grid and the curves."""

    plan_requested = Signal(str, str)      # planner, classification
    lamps_edited = Signal(list)            # the operator's lamp order
    save_requested = Signal()
    reset_requested = Signal()

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.planner_combo, self.classify_combo = QComboBox(), QComboBox()
        self.planner_combo.addItems(list(PLANNERS))
        self.classify_combo.addItems(list(CLASSIFICATIONS))
        self.plan_button = QPushButton("Plan")
        self.plan_button.setToolTip("choose the lamps from the range scan (paper 2.3.2) and record them")
        self.plan_button.clicked.connect(
            lambda: self.plan_requested.emit(self.planner_combo.currentText(), self.classify_combo.currentText()))
        self.save_button = QPushButton("Save plan")
        self.save_button.setToolTip("record the edited lamps in session.toml")
        self.save_button.clicked.connect(self.save_requested)
        self.reset_button = QPushButton("Reset")
        self.reset_button.setToolTip("back to the recorded plan")
        self.reset_button.clicked.connect(self.reset_requested)
        self.table1 = QLabel("no plan yet")
        font = QFont(self.table1.font())
        font.setPointSizeF(font.pointSizeF() * 1.15)
        self.table1.setFont(font)
        self.lamps_label = QLabel("")
        self.lamps_label.setWordWrap(True)
        self.grid = LampGrid()
        self.grid.lamp_clicked.connect(self._toggle)
        self.canvas = PlotCanvas(9, 3.6)
        self.canvas.message("no plan yet: Range scan, then Plan")
        self._layout()
        self.set_edited(False)
        self.set_enabled(False, False)

    def _layout(self) -> None:
        """Arrange the widgets."""
        top = QHBoxLayout()
        for w in (QLabel("planner"), self.planner_combo, QLabel("classes"), self.classify_combo, self.plan_button,
                  self.save_button, self.reset_button):
            top.addWidget(w)
        top.addStretch(1)
        box = QVBoxLayout(self)
        box.addLayout(top)
        box.addWidget(self.table1)
        box.addWidget(self.lamps_label)
        box.addWidget(self.grid)
        box.addWidget(self.canvas, 1)

    def _toggle(self, lamp: int) -> None:
        """Add a lamp at the end of the order, or drop it."""
        order = [p for p in self.grid.order if p != lamp] if lamp in self.grid.order else [*self.grid.order, lamp]
        self.lamps_edited.emit(order)

    def set_enabled(self, can_plan: bool, can_edit: bool) -> None:
        """Plan needs a range scan; editing needs a plan and no capture running."""
        self.plan_button.setEnabled(can_plan)
        self.grid.editable = can_edit

    def set_edited(self, edited: bool) -> None:
        """Save / Reset only while the shown lamps differ from the recorded plan."""
        self.save_button.setEnabled(edited)
        self.reset_button.setEnabled(edited)

    def show_plan(self, outcome: PlanOutcome, captured: set[int], edited: bool,
                  planner_kinds: dict[int, str] | None = None) -> None:
        """Show a plan: grid (each lamp coloured by the planner's criterion, or as chosen by hand), Table 1, curves."""
        rep = outcome.report
        own = dict(zip(rep["selected"], rep["curve"]["kinds"], strict=False))
        kinds = [(planner_kinds or own).get(p, "given") for p in rep["selected"]]
        self.grid.set_plan(rep["selected"], kinds, captured)
        note = " (edited, not saved)" if edited else ""
        self.table1.setText(table1_text(rep) + note)
        cov = rep["diffuse_coverage"], rep["specular_coverage"]
        self.lamps_label.setText(f"{len(rep['selected'])} lamps in pick order: "
                                 f"{', '.join(map(str, rep['selected'])) or '-'} · diffuse {100 * cov[0]:.1f}%, "
                                 f"specular {100 * cov[1]:.2f}% of {outcome.selection.n_points:,} surface pixels")
        self.set_edited(edited)
        self.canvas.show_figure(lambda fig: draw_coverage(fig, outcome))

    def clear(self) -> None:
        """No plan."""
        self.grid.set_plan([], [], set())
        self.table1.setText("no plan yet")
        self.lamps_label.setText("")
        self.canvas.message("no plan yet: Range scan, then Plan")
        self.set_edited(False)
