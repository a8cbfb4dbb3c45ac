"""app/acquisition/simulate.py: a simulated session is published whole or not at all."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from app.acquisition.simulate import SimOptions, simulate_session
from app.cli.main import main
from app.image_size import ImageSizeError
from app.session.store import Session
from estimation.core.rig import RigConfig
from sim.render import Renderer
from sim.scenes import get_scene

RIG = RigConfig(n_rows=16, n_cols=16)
OPTIONS = SimOptions(spp=1, bounces=0, noise="none")


def fail_on_second_capture(monkeypatch: pytest.MonkeyPatch, exc: BaseException) -> None:
    """Renderer.capture raises `exc` on its second call (the memory running out half-way)."""
    real = Renderer.capture
    calls = []

    def capture(self: Renderer, *args: object, **kw: object) -> object:
        calls.append(1)
        if len(calls) == 2:
            raise exc
        return real(self, *args, **kw)

    monkeypatch.setattr(Renderer, "capture", capture)


def test_a_complete_simulation_is_published_at_out_with_no_temp_directory_left(tmp_path: Path) -> None:
    session = simulate_session(tmp_path / "s", "sphere", [5, 29], RIG, OPTIONS)
    assert session.path == tmp_path / "s" and Session.open(tmp_path / "s", verify=True).captured_lamps() == [5, 29]
    assert [p.name for p in tmp_path.iterdir()] == ["s"]


def test_memory_running_out_half_way_is_an_image_size_error_and_leaves_nothing(tmp_path: Path,
                                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    fail_on_second_capture(monkeypatch, MemoryError())
    with pytest.raises(ImageSizeError, match="ran out of memory; nothing was written"):
        simulate_session(tmp_path / "s", "sphere", [5, 29], RIG, OPTIONS)
    assert list(tmp_path.iterdir()) == []


def test_an_interrupt_half_way_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    fail_on_second_capture(monkeypatch, KeyboardInterrupt())
    with pytest.raises(KeyboardInterrupt):
        simulate_session(tmp_path / "s", "sphere", [5, 29], RIG, OPTIONS)
    assert list(tmp_path.iterdir()) == []


def test_a_failed_simulation_keeps_the_empty_directory_that_existed_before(tmp_path: Path,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "s").mkdir()
    fail_on_second_capture(monkeypatch, MemoryError())
    with pytest.raises(ImageSizeError):
        simulate_session(tmp_path / "s", "sphere", [5, 29], RIG, OPTIONS)
    assert [p.name for p in tmp_path.iterdir()] == ["s"] and list((tmp_path / "s").iterdir()) == []


def test_cli_simulate_out_of_memory_is_one_line_exit_2_and_leaves_nothing(tmp_path: Path, capsys,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    fail_on_second_capture(monkeypatch, MemoryError())
    code = main(["simulate", "--scene", "sphere", "--lamps", "5,29", "--rows", "16", "--cols", "16", "--out",
                 str(tmp_path / "s")])
    err = capsys.readouterr().err.splitlines()
    assert code == 2 and err[-1].startswith("refscan: error: simulating 16x16 ran out of memory")
    assert list(tmp_path.iterdir()) == []


def test_range_noise_is_applied_recorded_and_repeatable(tmp_path: Path) -> None:
    noisy = dataclasses.replace(OPTIONS, range_noise=0.0002)
    a = simulate_session(tmp_path / "a", "sphere", [5], RIG, noisy)
    b = simulate_session(tmp_path / "b", "sphere", [5], RIG, noisy)
    exact = Renderer(get_scene("sphere"), RIG).range_image()
    d = a.read_range() - exact
    assert a.manifest["render"]["range_noise"] == 0.0002
    np.testing.assert_array_equal(a.read_range(), b.read_range())
    assert 0.0001 < np.nanstd(d) < 0.0003 and np.array_equal(np.isnan(d), np.isnan(exact))


def test_a_negative_range_noise_is_refused() -> None:
    with pytest.raises(ValueError, match="--range-noise"):
        SimOptions(range_noise=-0.001)
