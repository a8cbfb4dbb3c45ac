"""The re-lighting view: the object rendered from its estimated parameters under a point light the operator drags."""

from __future__ import annotations

import numpy as np
from PySide6.QtCore import QPointF, QRectF, QSize, Qt, Signal
from PySide6.QtGui import QColor, QImage, QMouseEvent, QPainter, QPaintEvent, QPen
from PySide6.QtWidgets import (
    QCheckBox,
    QComboBox,
    QDoubleSpinBox,
    QHBoxLayout,
    QLabel,
    QPushButton,
    QSizePolicy,
    QSlider,
    QSpinBox,
    QVBoxLayout,
    QWidget,
)

from app.methods.relight import VIEWS, ViewSpec, default_light, light_marker, light_position
from estimation.core.rig import RigConfig

DIRECT_ONLY = ("The dragged light is direct light (eq. 1) with shadow rays: no method renders "
               "interreflection for an arbitrary light.")


def forward_note(method: str, available: bool) -> str:
    """What the interreflection button can do for a method."""
    if available:
        return (f"{DIRECT_ONLY} Interreflection on request: {method}'s own forward model re-renders a captured "
                "rig lamp with all interreflections.")
    return f"{DIRECT_ONLY} {method} has no forward model with interreflection (method III has)."


class LightPane(QWidget):
    """The rendered image with the light's marker; press or drag to move the light over the image."""

    dragged = Signal(float, float)   # image fractions: u across (0 = left), v up (0 = bottom)

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.image: QImage | None = None
        self.marker: tuple[float, float] | None = None
        self.aspect = 1.0          # image width / height
        self.setMinimumSize(QSize(384, 384))
        self.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Expanding)
        self.setCursor(Qt.CursorShape.CrossCursor)

    def target(self) -> QRectF:
        """Where the image is drawn (its aspect kept, centred)."""
        h = min(self.height(), self.width() / self.aspect)
        w = h * self.aspect
        return QRectF((self.width() - w) / 2, (self.height() - h) / 2, w, h)

    def to_uv(self, x: float, y: float) -> tuple[float, float]:
        """Widget position -> image fractions, clamped to the image."""
        t = self.target()
        return (min(max((x - t.left()) / t.width(), 0.0), 1.0), min(max((t.bottom() - y) / t.height(), 0.0), 1.0))

    def to_xy(self, u: float, v: float) -> QPointF:
        """Image fractions -> widget position (tests drag through it)."""
        t = self.target()
        return QPointF(t.left() + u * t.width(), t.bottom() - v * t.height())

    def mousePressEvent(self, event: QMouseEvent) -> None:  # noqa: N802 (Qt's name)
        """A press puts the light there."""
        self.dragged.emit(*self.to_uv(event.position().x(), event.position().y()))

    def mouseMoveEvent(self, event: QMouseEvent) -> None:  # noqa: N802
        """Dragging moves the light."""
        if event.buttons() & Qt.MouseButton.LeftButton:
            self.dragged.emit(*self.to_uv(event.position().x(), event.position().y()))

    def paintEvent(self, event: QPaintEvent) -> None:  # noqa: N802
        """The image scaled to fit, and a yellow ring where the light is."""
        p = QPainter(self)
        p.fillRect(self.rect(), QColor("#202020"))
        if self.image is not None:
            p.drawImage(self.target(), self.image)
        if self.marker is not None:
            c = self.to_xy(*self.marker)
            p.setRenderHint(QPainter.RenderHint.Antialiasing)
            p.setPen(QPen(QColor("#ffd400"), 2))
            p.drawEllipse(c, 9, 9)
            p.drawLine(QPointF(c.x() - 14, c.y()), QPointF(c.x() + 14, c.y()))
            p.drawLine(QPointF(c.x(), c.y() - 14), QPointF(c.x(), c.y() + 14))
        p.end()


class RelightView(QWidget):
    """Method, view, light radius, exposure, shadows; the drag pane; frame time and light position."""

    light_changed = Signal(object)      # world position (3,)
    settings_changed = Signal()
    method_chosen = Signal(str)
    interreflection_requested = Signal(str, int)   # method, captured lamp

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.rig: RigConfig | None = None
        self.light: np.ndarray | None = None
        self.method_combo = QComboBox()
        self.method_combo.currentTextChanged.connect(lambda m: m and self.method_chosen.emit(m))
        self.view_combo = QComboBox()
        self.view_combo.addItems(list(VIEWS))
        self.view_combo.setToolTip("front: an orthographic camera at the azimuth below; unwrapped: the scan's "
                                   "own layout, every column seen from its camera")
        self.view_combo.currentTextChanged.connect(self._view_changed)
        self.azimuth_spin = QSpinBox()
        self.azimuth_spin.setRange(0, 359)
        self.azimuth_spin.setWrapping(True)
        self.azimuth_spin.setSingleStep(15)
        self.azimuth_spin.setSuffix(" deg")
        self.azimuth_spin.setToolTip("the front view's camera azimuth (scan angle phi it looks from)")
        self.azimuth_spin.valueChanged.connect(self._view_changed)
        self.radius_spin = QDoubleSpinBox()
        self.radius_spin.setRange(0.16, 5.0)
        self.radius_spin.setSingleStep(0.05)
        self.radius_spin.setValue(0.40)
        self.radius_spin.setSuffix(" m")
        self.radius_spin.setToolTip("distance of the light from the rotation axis")
        self.radius_spin.valueChanged.connect(self._radius_changed)
        self.exposure_slider = QSlider(Qt.Orientation.Horizontal)
        self.exposure_slider.setRange(-40, 40)
        self.exposure_slider.setValue(0)
        self.exposure_slider.setToolTip("exposure in 1/10 stops relative to the automatic exposure")
        self.exposure_slider.valueChanged.connect(self.settings_changed)
        self.shadows_check = QCheckBox("shadows")
        self.shadows_check.setToolTip("a shadow ray per point and frame")
        self.shadows_check.setChecked(True)
        self.shadows_check.toggled.connect(self.settings_changed)
        self.inter_lamp = QComboBox()
        self.inter_lamp.setToolTip("a captured rig lamp (the forward models render the rig's own lamps)")
        self.inter_button = QPushButton("Render lamp with interreflection")
        self.inter_button.clicked.connect(self._interreflection)
        self.inter_note = QLabel(DIRECT_ONLY)
        self.inter_note.setWordWrap(True)
        self.set_forward("-", False, [])
        self.pane = LightPane()
        self.pane.dragged.connect(self._dragged)
        self.info = QLabel("no results yet: run an estimation, then drag the light over the image")
        self.info.setWordWrap(True)
        self._layout()

    def _layout(self) -> None:
        """Arrange the widgets."""
        top = QHBoxLayout()
        for w in (QLabel("method"), self.method_combo, QLabel("view"), self.view_combo, self.azimuth_spin,
                  QLabel("light radius"), self.radius_spin, QLabel("exposure"), self.exposure_slider,
                  self.shadows_check):
            top.addWidget(w)
        top.addStretch(1)
        inter = QHBoxLayout()
        inter.addWidget(self.inter_note, 1)
        inter.addWidget(QLabel("rig lamp"))
        inter.addWidget(self.inter_lamp)
        inter.addWidget(self.inter_button)
        box = QVBoxLayout(self)
        box.addLayout(top)
        box.addLayout(inter)
        box.addWidget(self.pane, 1)
        box.addWidget(self.info)

    @property
    def stops(self) -> float:
        """Exposure offset in stops."""
        return self.exposure_slider.value() / 10.0

    @property
    def spec(self) -> ViewSpec:
        """The view chosen."""
        return ViewSpec(self.view_combo.currentText(), float(self.azimuth_spin.value()))

    def set_methods(self, methods: list[str], current: str | None) -> None:
        """The methods with results."""
        self.method_combo.blockSignals(True)
        self.method_combo.clear()
        self.method_combo.addItems(methods)
        if current in methods:
            self.method_combo.setCurrentText(current)
        self.method_combo.blockSignals(False)

    def set_rig(self, rig: RigConfig) -> None:
        """A new surface: its rig, and the light at its default place for the view."""
        self.rig = rig
        self._place(default_light(rig, self.spec))

    def _aspect(self) -> float:
        """Image width / height of the view."""
        if self.rig is None or self.spec.mode == "front":
            return 1.0 if self.rig is None else 2 * self.rig.object_radius / (self.rig.z_max - self.rig.z_min)
        return self.rig.n_cols / self.rig.n_rows

    def _place(self, light: np.ndarray) -> None:
        """Put the light somewhere and ask for a frame."""
        self.light = np.asarray(light, float)
        if self.rig is not None:
            self.pane.aspect = self._aspect()
            self.pane.marker = light_marker(self.rig, self.spec, self.light)
        self.pane.update()
        self.light_changed.emit(self.light)

    def _view_changed(self, *_args: object) -> None:
        """Another view: the light stays where it is in the room."""
        self.azimuth_spin.setEnabled(self.spec.mode == "front")
        if self.light is not None:
            self._place(self.light)

    def _dragged(self, u: float, v: float) -> None:
        """The operator moved the light over the image."""
        if self.rig is not None:
            self._place(light_position(self.rig, self.spec, u, v, self.radius_spin.value()))

    def _radius_changed(self, radius: float) -> None:
        """Same azimuth and height, new distance from the axis."""
        if self.light is not None:
            xy = self.light[:2] / max(float(np.hypot(*self.light[:2])), 1e-9) * radius
            self._place(np.array([xy[0], xy[1], self.light[2]]))

    def show_frame(self, image: QImage, ms: float, light: np.ndarray, median_ms: float | None, points: int) -> None:
        """Show a rendered frame and its timing."""
        self.pane.image = image
        self.pane.update()
        x, y, z = (float(c) for c in light)
        phi = np.degrees(np.arctan2(y, x)) % 360
        med = f", median {median_ms:.2f} ms" if median_ms is not None else ""
        self.info.setText(f"light at azimuth {phi:.0f} deg, height z = {z:.3f} m, {np.hypot(x, y):.2f} m from the "
                          f"axis · frame {ms:.2f} ms{med} ({points:,} points, {image.width()} x {image.height()} px)"
                          " · drag over the image: across = around the object, up/down = height")

    def set_forward(self, method: str, available: bool, lamps: list[int]) -> None:
        """Whether the method can render interreflection, and the captured lamps it can render."""
        self.inter_note.setText(forward_note(method, available))
        self.inter_lamp.clear()
        self.inter_lamp.addItems([str(p) for p in lamps])
        self.inter_button.setEnabled(available and bool(lamps))

    def _interreflection(self) -> None:
        """Ask for a rig lamp rendered with the method's own forward model."""
        if self.inter_lamp.currentText():
            self.interreflection_requested.emit(self.method_combo.currentText(), int(self.inter_lamp.currentText()))

    def show_still(self, image: QImage, text: str) -> None:
        """A rendered rig lamp (unwrapped scan layout) until the light is dragged again."""
        self.pane.image = image
        self.pane.marker = None
        if self.rig is not None:
            self.pane.aspect = self.rig.n_cols / self.rig.n_rows
        self.pane.update()
        self.info.setText(text)

    def clear(self, text: str = "no results yet: run an estimation, then drag the light over the image") -> None:
        """No scene."""
        self.rig = None
        self.pane.image = None
        self.pane.marker = None
        self.pane.update()
        self.info.setText(text)
