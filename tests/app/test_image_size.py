"""app/image_size.py: the image sizes a command accepts, against the memory a session needs per pixel."""

from __future__ import annotations

import pytest

from app.image_size import BYTES_PER_PIXEL, ImageSizeError, available_memory, check_fits, check_side
from estimation.core.rig import RigConfig


def test_available_memory_is_a_positive_byte_count():
    assert available_memory() > 2**20


def test_an_image_that_fits_the_memory_is_accepted():
    rig = RigConfig().with_size(16, 16)
    assert check_fits(rig, memory=16 * 16 * BYTES_PER_PIXEL) is rig


def test_an_image_one_pixel_beyond_the_memory_is_refused_naming_size_and_memory():
    rig = RigConfig().with_size(16, 16)
    with pytest.raises(ImageSizeError, match=r"image size 16x16 \(256 pixels\) needs about .* enough for 255 pixels"):
        check_fits(rig, memory=255 * BYTES_PER_PIXEL)


def test_an_image_of_100000_rows_is_refused_on_this_machine():
    with pytest.raises(ImageSizeError, match="100000x100000"):
        check_fits(RigConfig(n_rows=100_000, n_cols=100_000))


@pytest.mark.parametrize("value", [0, -1, True, 2.5])
def test_a_side_below_the_minimum_or_not_an_integer_is_refused_naming_the_flag(value):
    with pytest.raises(ImageSizeError, match=r"--rows .* is invalid; expected an integer >= 2"):
        check_side(value, "--rows", 2)


def test_a_side_not_given_is_accepted():
    check_side(None, "--rows", 2)
