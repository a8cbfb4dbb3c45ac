"""drivers/closing.py: leaving a device's `with` block."""

import logging

import pytest

from drivers.closing import ClosesOnExit


class FailingClose(ClosesOnExit):
    device = "test device"

    def __init__(self) -> None:
        self.closed = 0

    def close(self) -> None:
        self.closed += 1
        raise OSError("port gone")


def test_a_failing_close_does_not_hide_the_error_already_raised(caplog):
    dev = FailingClose()
    with caplog.at_level(logging.ERROR), pytest.raises(ValueError, match="scan failed"):
        with dev:
            raise ValueError("scan failed")
    assert dev.closed == 1
    assert "test device: close after ValueError('scan failed') failed: port gone" in caplog.text


def test_a_failing_close_after_a_clean_block_raises():
    dev = FailingClose()
    with pytest.raises(OSError, match="port gone"):
        with dev:
            pass
    assert dev.closed == 1
