"""The 5 x 12 lamp grid as the camera side of the rig sees it; chosen lamps numbered in pick order, clickable."""

from __future__ import annotations

from PySide6.QtCore import QPointF, QRectF, QSize, Qt, Signal
from PySide6.QtGui import QColor, QFont, QMouseEvent, QPainter, QPaintEvent, QPen
from PySide6.QtWidgets import QSizePolicy, QWidget

KIND_COLOURS = {"diffuse": QColor("#1f77b4"), "specular": QColor("#ff7f0e"), "given": QColor("#7b4fb0")}


class LampGrid(QWidget):
    """Lamp p = cols*a + b drawn at column b (left = -e_t side), row a (bottom = a 0), from behind the camera."""

    lamp_clicked = Signal(int)

    def __init__(self, rows: int = 5, cols: int = 12, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.rows, self.cols = rows, cols
        self.order: list[int] = []
        self.kinds: dict[int, str] = {}
        self.captured: set[int] = set()
        self.editable = True
        self.setMinimumSize(QSize(cols * 34 + 20, rows * 34 + 46))
        self.setSizePolicy(QSizePolicy.Policy.Preferred, QSizePolicy.Policy.Fixed)
        self.setMouseTracking(True)

    def set_plan(self, order: list[int], kinds: list[str], captured: set[int]) -> None:
        """Show these lamps in this pick order (kinds: which criterion chose each)."""
        self.order = list(order)
        self.kinds = dict(zip(order, kinds, strict=False))
        self.captured = set(captured)
        self.update()

    def _cell(self) -> float:
        """Side of one lamp cell in pixels."""
        return min((self.width() - 20) / self.cols, (self.height() - 46) / self.rows)

    def lamp_rect(self, lamp: int) -> QRectF:
        """Where a lamp is drawn (tests click its centre)."""
        a, b = divmod(lamp, self.cols)
        c = self._cell()
        x0 = (self.width() - c * self.cols) / 2
        return QRectF(x0 + b * c, 6 + (self.rows - 1 - a) * c, c, c)

    def lamp_at(self, x: float, y: float) -> int | None:
        """The lamp under a widget position, or None."""
        for p in range(self.rows * self.cols):
            if self.lamp_rect(p).contains(QPointF(x, y)):
                return p
        return None

    def mousePressEvent(self, event: QMouseEvent) -> None:  # noqa: N802 (Qt's name)
        """Clicking a lamp adds it to the plan or drops it."""
        lamp = self.lamp_at(event.position().x(), event.position().y())
        if lamp is not None and self.editable and event.button() == Qt.MouseButton.LeftButton:
            self.lamp_clicked.emit(lamp)

    def mouseMoveEvent(self, event: QMouseEvent) -> None:  # noqa: N802
        """A tooltip naming the lamp under the mouse."""
        lamp = self.lamp_at(event.position().x(), event.position().y())
        if lamp is None:
            self.setToolTip("")
            return
        a, b = divmod(lamp, self.cols)
        pick = (f"pick {self.order.index(lamp) + 1} ({self.kinds.get(lamp, 'given')})" if lamp in self.order
                else "not chosen")
        cap = ", captured" if lamp in self.captured else ""
        self.setToolTip(f"lamp {lamp} (row a={a}, column b={b}): {pick}{cap}")

    def paintEvent(self, event: QPaintEvent) -> None:  # noqa: N802
        """Draw the grid, the camera and the picks."""
        p = QPainter(self)
        p.setRenderHint(QPainter.RenderHint.Antialiasing)
        c = self._cell()
        font = QFont(self.font())
        font.setPointSizeF(max(7.0, c * 0.26))
        p.setFont(font)
        for lamp in range(self.rows * self.cols):
            self._draw_lamp(p, lamp, self.lamp_rect(lamp).adjusted(3, 3, -3, -3))
        cam = self.lamp_rect(2 * self.cols + self.cols // 2)
        p.setPen(QPen(QColor("#333333"), 2))
        p.drawLine(QPointF(cam.left() - 6, cam.center().y()), QPointF(cam.left() + 6, cam.center().y()))
        p.drawLine(QPointF(cam.left(), cam.center().y() - 6), QPointF(cam.left(), cam.center().y() + 6))
        p.setPen(QColor("#444444"))
        y = self.lamp_rect(0).bottom() + 16
        p.drawText(QRectF(0, y - 12, self.width(), 16), Qt.AlignmentFlag.AlignCenter,
                   "seen from behind the camera (+): b = 0 on the -e_t side (left), row a = 0 at the bottom")
        p.drawText(QRectF(0, y + 4, self.width(), 16), Qt.AlignmentFlag.AlignCenter,
                   "blue: diffuse pick, orange: specular pick, purple: chosen by hand; ring: captured")
        p.end()

    def _draw_lamp(self, p: QPainter, lamp: int, r: QRectF) -> None:
        """One lamp: grey when unused, filled and numbered with its pick when chosen."""
        chosen = lamp in self.order
        colour = KIND_COLOURS.get(self.kinds.get(lamp, "given"), KIND_COLOURS["given"]) if chosen else QColor("#e6e6e6")
        p.setBrush(colour)
        p.setPen(QPen(QColor("#2e7d32") if lamp in self.captured else QColor("#999999"),
                      3 if lamp in self.captured else 1))
        p.drawEllipse(r)
        p.setPen(QColor("white") if chosen else QColor("#777777"))
        text = str(self.order.index(lamp) + 1) if chosen else str(lamp)
        p.drawText(r, Qt.AlignmentFlag.AlignCenter, text)
