"""The estimation view: methods and their knobs, Run with progress per stage (and per iteration, live), then
the error-against-run-time table and chart of the methods run."""

from __future__ import annotations

import dataclasses

from PySide6.QtCore import Qt, Signal
from PySide6.QtWidgets import (
    QAbstractItemView,
    QCheckBox,
    QGroupBox,
    QHBoxLayout,
    QHeaderView,
    QLabel,
    QListWidget,
    QProgressBar,
    QPushButton,
    QScrollArea,
    QSplitter,
    QTableWidget,
    QTableWidgetItem,
    QTabWidget,
    QVBoxLayout,
    QWidget,
)

from app.configs import config_comments, configs_dir
from app.gui.figures import draw_estimates
from app.gui.knobs import KnobForm
from app.gui.plot_canvas import PlotCanvas
from app.methods.events import EstimationEvent
from app.methods.method_report import ImageError, MethodReport

KNOWN_METHODS = (("local", "I local (3)"), ("radiosity", "II radiosity (4)"), ("photon", "III photon mapping (5)"))
COLUMNS = ("method", "variant", "run time s", "image error mean", "image error var", "rel. RMSE", "rho_d err",
           "rho_s err", "sigma err", "estimated")


def _pct(x: float | None) -> str:
    """A fraction as a percentage, '-' when unknown."""
    return "-" if x is None else f"{100 * x:.2f}%"


def _num(x: float | None) -> str:
    """A number with 3 decimals, '-' when unknown."""
    return "-" if x is None else f"{x:.3f}"


def report_row(name: str, r: MethodReport) -> list[str]:
    """One table row of a method's report (the columns of refscan estimate's table)."""
    rel = [r.truth_rel(k) for k in ("rho_d", "rho_s", "sigma")]
    img = r.image_error or ImageError(None, None, None)         # None: no usable pixel to re-render
    return [name, str(r.extra.get("variant", "-")), f"{r.wall_s['total']:.2f}", _num(img.mean),
            _num(img.variance), _pct(img.relative_rmse), *map(_pct, rel), _pct(r.coverage.estimated)]


class EstimateView(QWidget):
    """Method check boxes with knob forms, Run / Abort, the stage list, the live curve, the table and chart."""

    run_requested = Signal(list, object)     # method names, EstimationConfig
    abort_requested = Signal()
    error = Signal(str)

    def __init__(self, config: object, available: list[str], parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.config = config
        self.docs = config_comments(configs_dir() / "estimation.toml")     # each knob's documentation: its tooltip
        self.checks: dict[str, QCheckBox] = {}
        self.forms: dict[str, KnobForm] = {}
        self.knob_tabs = QTabWidget()
        methods = self._method_boxes(available)
        self.run_button = QPushButton("Run estimation")
        self.run_button.clicked.connect(self._run)
        self.abort_button = QPushButton("Abort")
        self.abort_button.clicked.connect(self.abort_requested)
        self.busy = QProgressBar()
        self.busy.setRange(0, 1)
        self.busy.setFormat("idle")
        self.stages = QListWidget()
        self.table = QTableWidget(0, len(COLUMNS))
        self.table.setHorizontalHeaderLabels(list(COLUMNS))
        self.table.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeMode.ResizeToContents)
        self.table.verticalHeader().setVisible(False)
        self.table.setEditTriggers(QAbstractItemView.EditTrigger.NoEditTriggers)
        self.canvas = PlotCanvas(12, 3.6)
        self._live: list[dict] = []
        self._reports: dict[str, MethodReport] = {}
        self._fraction: float | None = None
        self._layout(methods)
        self.canvas.show_figure(lambda fig: draw_estimates(fig, {}))
        self.set_state(False, False)

    def _method_boxes(self, available: list[str]) -> QGroupBox:
        """A check box per method (unavailable ones disabled) and a knob form per available one."""
        box = QGroupBox("methods")
        lay = QVBoxLayout(box)
        for name, label in KNOWN_METHODS:
            ok = name in available
            cb = QCheckBox(label if ok else f"{label}: not available in this build")
            cb.setEnabled(ok)
            cb.setChecked(name == "local")
            self.checks[name] = cb
            lay.addWidget(cb)
            if ok and hasattr(self.config, name):
                self.forms[name] = KnobForm(getattr(self.config, name), docs=self.docs.get(name))
                scroll = QScrollArea()
                scroll.setWidget(self.forms[name])
                scroll.setWidgetResizable(True)
                self.knob_tabs.addTab(scroll, name)
        return box

    def _layout(self, methods: QGroupBox) -> None:
        """Controls on top (methods and Run, knobs, stages), then the table and the charts across the width."""
        run = QWidget()
        rl = QVBoxLayout(run)
        rl.setContentsMargins(0, 0, 0, 0)
        rl.addWidget(methods)
        row = QHBoxLayout()
        row.addWidget(self.run_button)
        row.addWidget(self.abort_button)
        rl.addLayout(row)
        rl.addWidget(self.busy)
        rl.addStretch(1)
        knobs = QWidget()
        kl = QVBoxLayout(knobs)
        kl.setContentsMargins(0, 0, 0, 0)
        kl.addWidget(QLabel("quality knobs (configs/estimation.toml sections)"))
        kl.addWidget(self.knob_tabs, 1)
        stages = QWidget()
        sl = QVBoxLayout(stages)
        sl.setContentsMargins(0, 0, 0, 0)
        sl.addWidget(QLabel("stages (elapsed s)"))
        sl.addWidget(self.stages, 1)
        top = QSplitter(Qt.Orientation.Horizontal)
        for w in (run, knobs, stages):
            top.addWidget(w)
        top.setSizes([260, 380, 380])
        bottom = QWidget()
        bl = QVBoxLayout(bottom)
        bl.setContentsMargins(0, 0, 0, 0)
        bl.addWidget(QLabel("error against run time of the methods run (image error as in the paper's Table 3)"))
        bl.addWidget(self.table)
        bl.addWidget(self.canvas, 1)
        split = QSplitter(Qt.Orientation.Vertical)
        split.addWidget(top)
        split.addWidget(bottom)
        split.setSizes([250, 650])
        QVBoxLayout(self).addWidget(split)

    @property
    def live_points(self) -> list[dict]:
        """The iterations reported by the running (or last) estimation: iteration, error, elapsed_s."""
        return list(self._live)

    def chosen(self) -> list[str]:
        """The checked methods, in pipeline order."""
        return [m for m, _ in KNOWN_METHODS if self.checks[m].isChecked() and self.checks[m].isEnabled()]

    def edited_config(self) -> object:
        """The estimation config with the knob forms' values (ValueError if one is invalid)."""
        return dataclasses.replace(self.config, **{m: f.value() for m, f in self.forms.items()})

    def _run(self) -> None:
        """Ask to run the checked methods with the edited knobs (an invalid knob is reported, not run)."""
        try:
            cfg = self.edited_config()
        except (ValueError, TypeError) as exc:
            self.error.emit(f"estimation knobs: {' '.join(str(exc).split())}")
            return
        if not self.chosen():
            self.error.emit("estimation: check at least one method")
            return
        self.run_requested.emit(self.chosen(), cfg)

    def set_state(self, running: bool, can_run: bool) -> None:
        """Run while idle with a captured session; Abort while running."""
        self.run_button.setEnabled(can_run and not running)
        self.abort_button.setEnabled(running)
        if running and self._fraction is not None:
            self._show_fraction(self._fraction)
            return
        self.busy.setRange(0, 0 if running else 1)
        self.busy.setFormat("running…" if running else "idle")

    def _show_fraction(self, fraction: float) -> None:
        """The progress bar at a share of the run done."""
        self.busy.setRange(0, 1000)
        self.busy.setValue(round(1000 * fraction))
        self.busy.setFormat(f"{100 * fraction:.0f}%")

    def begin(self) -> None:
        """A run starts: clear the stage list, the live curve and the progress bar."""
        self.stages.clear()
        self._live = []
        self._fraction = None

    def on_progress(self, event: EstimationEvent) -> None:
        """An estimation event: a stage line, the progress bar, and a point on the live curve for an iteration."""
        self.stages.addItem(f"{event.elapsed_s:7.2f}  {event.message}")
        self.stages.scrollToBottom()
        self._fraction = event.fraction
        self._show_fraction(event.fraction)
        if event.iteration is not None and event.error is not None:
            self._live.append({"iteration": event.iteration, "error": event.error, "elapsed_s": event.elapsed_s})
            self.canvas.show_figure(lambda fig: draw_estimates(fig, self._reports, self._live))

    def show_reports(self, reports: dict[str, MethodReport]) -> None:
        """The table, the error/time chart and the per-iteration curves of these reports."""
        self.table.setRowCount(len(reports))
        for i, (name, r) in enumerate(reports.items()):
            for j, text in enumerate(report_row(name, r)):
                self.table.setItem(i, j, QTableWidgetItem(text))
        self.table.resizeRowsToContents()
        rows = sum(self.table.rowHeight(i) for i in range(len(reports)))
        self.table.setFixedHeight(self.table.horizontalHeader().height() + max(rows, 24) + 4)
        self._reports = dict(reports)
        self.canvas.show_figure(lambda fig: draw_estimates(fig, self._reports))
