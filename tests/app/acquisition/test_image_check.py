"""What a delivered image must pass before it is stored, and the [acquisition] limits that say so."""

from __future__ import annotations

import io

import numpy as np
import pytest

from app.acquisition.config import AcquisitionConfig, parse_acquisition_config
from app.acquisition.events import AcquisitionEvent, Stage
from app.acquisition.image_check import ImageRejected, check_lit_lamps, check_range, check_texture
from app.cli.scan import ProgressView
from drivers.errors import ConfigError

SHAPE = (8, 6)


def lit(value: float = 1.0) -> np.ndarray:
    """A texture image of the test size."""
    return np.full((*SHAPE, 3), value, np.float32)


def test_a_lit_image_of_the_rig_size_passes() -> None:
    check_texture(lit(), SHAPE, 0.25, 0.01)


def test_a_dark_frame_with_read_noise_is_black() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ImageRejected, match="black"):
        check_texture(np.abs(rng.normal(0, 0.02, (*SHAPE, 3))).astype(np.float32), SHAPE, 0.25, 0.01)


def test_a_non_finite_pixel_is_refused() -> None:
    image = lit()
    image[2, 3, 1] = np.nan
    with pytest.raises(ImageRejected, match="1 non-finite"):
        check_texture(image, SHAPE, 0.25, 0.01)


def test_range_image_without_surface_is_refused() -> None:
    with pytest.raises(ImageRejected, match="no surface"):
        check_range(np.full(SHAPE, np.nan, np.float32), SHAPE)


def test_header_naming_other_lamps_is_refused() -> None:
    check_lit_lamps({"lamps": "[7]"}, 7)
    check_lit_lamps({}, 7)
    with pytest.raises(ImageRejected, match=r"lamps \[7, 9\], expected only lamp 7"):
        check_lit_lamps({"lamps": "[9, 7]"}, 7)


def test_acquisition_table_refuses_unknown_keys_and_wrong_types() -> None:
    assert parse_acquisition_config({"capture_retries": 0}) == AcquisitionConfig(capture_retries=0)
    with pytest.raises(ConfigError, match="acquisition.dark_level: unknown key"):
        parse_acquisition_config({"dark_level": 0.1})
    with pytest.raises(ConfigError, match="acquisition.capture_retries: expected an integer"):
        parse_acquisition_config({"capture_retries": 1.5})


def test_progress_view_shows_stages_and_one_bar_line_per_capture_off_a_terminal() -> None:
    out = io.StringIO()
    view = ProgressView(out)
    for event in (AcquisitionEvent(Stage.RANGE, "range scan"), AcquisitionEvent(Stage.RANGE, "range 50%", percent=50),
                  AcquisitionEvent(Stage.CAPTURE, "lamp 3 on", 0, 2, 3, 0),
                  AcquisitionEvent(Stage.CAPTURE, "lamp 3 50%", 0, 2, 3, 50),
                  AcquisitionEvent(Stage.CAPTURE, "lamp 3 stored", 1, 2, 3),
                  AcquisitionEvent(Stage.DONE, "1 captured")):
        view(event)
    lines = out.getvalue().splitlines()
    assert lines[0] == "scan: range scan" and lines[-1] == "scan: 1 captured"
    assert [line for line in lines if "%" in line] == [] and any("1/2" in line for line in lines)
