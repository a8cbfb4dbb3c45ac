"""Acquisition over the simulated lab (real pty, real loopback Modbus): sessions, faults, stuck relays, abort, and
the steps (scan_range, plan, capture) alone and composed."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from labkit import lamps_on_the_wire, quick_lab_config, quick_sim_config

from app.acquisition.devices import LabDevices, connect_devices
from app.acquisition.errors import Interrupted
from app.acquisition.events import AcquisitionEvent, Stage
from app.acquisition.run import (
    AcquisitionAborted,
    AcquisitionError,
    AcquisitionResult,
    acquire,
    capture,
    plan,
    scan_range,
)
from app.acquisition.simulate import SimOptions, simulate_session
from app.acquisition.turntable import SimTurntable
from app.configs import rig_for
from app.session.store import Session
from drivers.errors import ReadbackMismatch
from sim.lab import SimLab
from sim.relay_board import Trigger

SCENE, SIZE, SEED = "sphere", 32, 3
OPTIONS = SimOptions(spp=1, bounces=0, noise="default", seed=SEED)


@dataclass
class Bench:
    """A running lab with connected devices and a fresh session to acquire into."""

    lab: SimLab
    devices: LabDevices
    session: Session
    turntable: SimTurntable

    def acquire(self, **kw: object) -> AcquisitionResult:
        """acquire() into the bench's session."""
        return acquire(self.session, self.devices, **kw)

    def events(self) -> list[str]:
        """The session log's event names."""
        return [r["event"] for r in self.session.read_log()]

    def scan_range(self, **kw: object) -> AcquisitionResult:
        """The range step alone on the bench's session."""
        return scan_range(self.session, self.devices, **kw)

    def plan(self, **kw: object) -> AcquisitionResult:
        """The plan step alone on the bench's session."""
        return plan(self.session, **kw)

    def capture(self, **kw: object) -> AcquisitionResult:
        """The capture step alone on the bench's session."""
        return capture(self.session, self.devices, **kw)


def _session(path: Path) -> tuple[Session, SimTurntable]:
    """A new sphere session and its turntable."""
    rig = rig_for(None, SIZE, SIZE)
    return Session.create(path, rig, SCENE, scene=SCENE, seed=SEED), SimTurntable(SCENE, rig, OPTIONS)


@pytest.fixture
def make_bench(tmp_path: Path) -> Iterator[Callable[..., Bench]]:
    """Start a lab (optionally with a texture hook wrapper and config changes), connect, new session."""
    stack: list[tuple[SimLab, LabDevices]] = []

    def make(wrap: Callable | None = None, name: str = "session", **sim: object) -> Bench:
        session, turntable = _session(tmp_path / name)
        config = quick_sim_config(tmp_path / "labs" / name)
        for key, value in sim.items():
            setattr(config, key, value)
        texture = wrap(turntable.texture) if wrap else turntable.texture
        lab = SimLab(config, turntable.range_image, texture)
        try:
            devices = LabDevices.connect(quick_lab_config(lab))
        except BaseException:
            lab.stop()
            raise
        stack.append((lab, devices))
        return Bench(lab, devices, session, turntable)

    yield make
    for lab, devices in stack:
        try:
            devices.close()
        except Exception:
            pass
        lab.stop()


@pytest.fixture
def bench(make_bench: Callable[..., Bench]) -> Bench:
    """A plain bench."""
    return make_bench()


def test_full_session_plans_captures_and_matches_a_direct_simulation(bench: Bench, tmp_path: Path) -> None:
    result = bench.acquire()
    session = Session.open(bench.session.path, verify=True)
    assert session.plan and session.captured_lamps() == sorted(session.plan) == sorted(result.captured)
    direct = simulate_session(tmp_path / "direct", SCENE, session.plan, session.rig, OPTIONS)
    for lamp in session.plan:
        assert session.capture_entry(lamp)["sha256"] == direct.capture_entry(lamp)["sha256"]
    assert lamps_on_the_wire(bench.lab) == []


def test_every_step_is_logged_in_order(bench: Bench) -> None:
    bench.acquire()
    names = bench.events()
    n = len(bench.session.plan)
    assert names[:4] == ["session_created", "acquisition_started", "range_scanned", "plan"]
    assert names[-1] == "acquisition_finished"
    per_lamp = ["lamp_on", "texture_scanned", "capture_stored", "lamp_off"]
    assert [e for e in names if e in per_lamp] == per_lamp * n


def test_events_report_stage_lamp_k_of_n_and_scan_progress(bench: Bench) -> None:
    seen: list[AcquisitionEvent] = []
    bench.acquire(events=seen.append)
    stages = list(dict.fromkeys(e.stage for e in seen))
    assert stages == [Stage.CONNECT, Stage.RANGE, Stage.PLAN, Stage.CAPTURE, Stage.DONE]
    stored = [e for e in seen if e.stage == Stage.CAPTURE and e.message.endswith("stored")]
    n = len(bench.session.plan)
    assert [(e.k, e.n, e.lamp) for e in stored] == [(k + 1, n, p) for k, p in enumerate(bench.session.plan)]
    assert any(e.percent == 100 for e in seen if e.stage == Stage.CAPTURE)
    assert all(a.seconds <= b.seconds for a, b in zip(seen, seen[1:], strict=False))


def test_second_acquire_on_a_finished_session_captures_nothing(bench: Bench) -> None:
    first = bench.acquire()
    before = {p: bench.session.capture_entry(p) for p in first.captured}
    again = bench.acquire()
    assert again.captured == [] and sorted(again.reused) == sorted(first.captured) and again.range_reused
    assert {p: bench.session.capture_entry(p) for p in first.captured} == before


# ------------------------------------------------------------------ faults

def _dig(name: str, **trigger: object) -> Callable[[SimLab], None]:
    """Inject a digitizer fault."""
    return lambda lab: setattr(lab.digitizer.faults, name, Trigger(**trigger))


def _relay(name: str, code: int = 4, **trigger: object) -> Callable[[SimLab], None]:
    """Inject a relay-board fault (exception faults answer with Modbus exception `code`)."""
    def inject(lab: SimLab) -> None:
        lab.relay_board.faults.exception_code = code
        setattr(lab.relay_board.faults, name, Trigger(**trigger))
    return inject


def _stick_off(lab: SimLab) -> None:
    """Weld the relay of the sphere's first planned lamp open."""
    lab.relay_board.stick(5, False)


SURVIVED = {
    "digitizer reply dropped": _dig("drop_reply", times=1, match="DONE"),
    "digitizer reply delayed past timeout": _dig("delay_reply", times=1, match="SCAN"),
    "digitizer reply corrupted": _dig("corrupt_reply", times=1, match="PROG"),
    "digitizer command corrupted": _dig("corrupt_command", times=1, match="SCAN"),
    "digitizer busy": _dig("busy", times=1, match="SCAN"),
    "digitizer hardware fault once": _dig("hardware_fault", times=1, match="TEXTURE"),
    "drop folder file late": _dig("file_late", times=1, match="TEXTURE"),
    "drop folder file truncated": _dig("file_truncated", times=1, match="TEXTURE"),
    "modbus busy exception": _relay("exception", code=6, times=1, match="write"),
    "modbus device failure once": _relay("exception", times=1, match="write"),
    "modbus reply delayed past timeout": _relay("delay_reply", times=1, match="write"),
    "modbus reply dropped": _relay("drop_reply", times=1, match="read"),
    "modbus connection dropped after n operations": _relay("drop_connection", times=1, after=3),
}

FAILED = {
    "digitizer disconnect mid-scan": (_dig("disconnect_mid_scan", times=1, match="TEXTURE"), "digitizer"),
    "digitizer hardware fault every time": (_dig("hardware_fault", times=-1, match="TEXTURE"), "digitizer"),
    "drop folder file never arrives": (_dig("file_late", times=-1, match="TEXTURE"), "digitizer"),
    "modbus device failure every time": (_relay("exception", times=-1, match="write"), "lamp bank"),
    "modbus busy every time": (_relay("exception", code=6, times=-1, match="write"), "lamp bank"),
    "relay stuck off": (_stick_off, "lamp bank"),
}


WAITED_FOR = {"drop folder file late"}  # nothing to retry: the driver waits for the file within image_timeout


@pytest.mark.parametrize("name", SURVIVED)
def test_injected_fault_is_survived_completed_and_logged(make_bench: Callable[..., Bench], name: str) -> None:
    inject = SURVIVED[name]
    bench = make_bench()
    bench.lab.digitizer.faults.delay_seconds = 0.5
    bench.lab.digitizer.faults.file_delay = 0.3
    bench.lab.relay_board.faults.delay_seconds = 0.5
    inject(bench.lab)
    result = bench.acquire()
    assert sorted(result.captured) == sorted(bench.session.plan)
    assert Session.open(bench.session.path, verify=True).pending_lamps() == []
    assert lamps_on_the_wire(bench.lab) == []
    assert {"driver", "capture_retry"} & set(bench.events()) or name in WAITED_FOR


@pytest.mark.parametrize(("inject", "device"), FAILED.values(), ids=FAILED.keys())
def test_injected_fault_is_an_error_naming_device_and_step_with_lamps_off(
        make_bench: Callable[..., Bench], inject: Callable[[SimLab], None], device: str) -> None:
    bench = make_bench()
    bench.lab.digitizer.faults.file_delay = 3.0
    inject(bench.lab)
    with pytest.raises(AcquisitionError) as err:
        bench.acquire()
    assert err.value.device.startswith(device) and err.value.step.startswith("capture lamp 5 (1 of ")
    assert str(err.value).startswith(f"{device} (")
    assert lamps_on_the_wire(bench.lab) == [] and bench.session.captured_lamps() == []
    assert err.value.lamps is not None and err.value.lamps.all_off      # the read-back it carries is the wire's
    assert bench.events()[-1] == "acquisition_failed"


# ------------------------------------------------------------------ stuck relays and dark lamps

def test_relay_stuck_on_at_connect_is_refused_by_read_back(tmp_path: Path) -> None:
    config = quick_sim_config(tmp_path)
    config.relay_faults.stuck_on = {17}
    with SimLab(config) as lab, pytest.raises(ReadbackMismatch) as err:
        LabDevices.connect(quick_lab_config(lab))
    assert err.value.lamp == 17 and err.value.step == "connect: all off"


def test_relay_welding_on_mid_session_is_detected_and_not_captured(bench: Bench) -> None:
    def weld(event: AcquisitionEvent) -> None:
        if event.stage == Stage.CAPTURE and event.k == 1 and event.message.endswith("stored"):
            bench.lab.relay_board.stick(40, True)

    with pytest.raises(AcquisitionError) as err:
        bench.acquire(events=weld)
    assert "lamp 40 (unit 2 coil 10) reads on" in str(err.value)
    assert bench.session.captured_lamps() == [bench.session.plan[0]]
    bench.lab.relay_board.stick(40, None)
    assert lamps_on_the_wire(bench.lab) == [40]  # welded: only the weld stays on


def test_second_lamp_switched_on_during_the_scan_is_caught_and_the_image_retaken(bench: Bench,
                                                                               tmp_path: Path) -> None:
    def intrude(event: AcquisitionEvent) -> None:
        if event.stage == Stage.CAPTURE and event.percent == 0 and event.k == 0 and not intrude.done:
            intrude.done = True
            bench.lab.lamp_state.set_lamp(33, True)

    intrude.done = False
    bench.acquire(events=intrude)
    retry = next(r for r in bench.session.read_log() if r["event"] == "capture_retry")
    assert "read back after the texture scan" in retry["error"] and "lamp 33" in retry["error"]
    first = bench.session.plan[0]
    direct = simulate_session(tmp_path / "direct", SCENE, [first], bench.session.rig, OPTIONS)
    assert bench.session.capture_entry(first)["sha256"] == direct.capture_entry(first)["sha256"]


def test_lamp_that_does_not_light_is_caught_by_the_image_check(make_bench: Callable[..., Bench]) -> None:
    def blown(texture: Callable) -> Callable:
        return lambda lamps: texture(lamps) * (0.0 if 5 in lamps else 1.0)

    bench = make_bench(wrap=blown)
    with pytest.raises(AcquisitionError) as err:
        bench.acquire()
    assert err.value.device.startswith("digitizer") and "check image" in err.value.step
    assert "black" in err.value.detail and bench.session.captured_lamps() == []


def test_image_of_the_wrong_size_is_refused(make_bench: Callable[..., Bench]) -> None:
    bench = make_bench(wrap=lambda texture: lambda lamps: np.ones((SIZE, SIZE + 1, 3), np.float32))
    with pytest.raises(AcquisitionError) as err:
        bench.acquire()
    assert f"({SIZE}, {SIZE + 1}, 3)" in err.value.detail and bench.session.captured_lamps() == []


# ------------------------------------------------------------------ abort

def test_abort_flag_between_captures_leaves_lamps_off_and_resumes(bench: Bench) -> None:
    abort = threading.Event()

    def stop_after_first(event: AcquisitionEvent) -> None:
        if event.stage == Stage.CAPTURE and event.k == 1:
            abort.set()

    with pytest.raises(AcquisitionAborted):
        bench.acquire(events=stop_after_first, abort=abort)
    assert lamps_on_the_wire(bench.lab) == [] and bench.events()[-1] == "acquisition_aborted"
    assert Session.open(bench.session.path, verify=True).captured_lamps() == [bench.session.plan[0]]
    rest = bench.acquire()
    assert rest.reused == [bench.session.plan[0]] and rest.captured == bench.session.plan[1:]


def test_abort_flag_mid_scan_stops_the_scan_and_stores_nothing(bench: Bench) -> None:
    abort = threading.Event()

    def stop_while_turning(event: AcquisitionEvent) -> None:
        if event.stage == Stage.CAPTURE and event.percent == 50:
            abort.set()

    with pytest.raises(AcquisitionAborted):
        bench.acquire(events=stop_while_turning, abort=abort)
    assert "ABORT" in bench.lab.digitizer.commands
    assert bench.session.captured_lamps() == [] and lamps_on_the_wire(bench.lab) == []


def test_ctrl_c_during_a_scan_leaves_lamps_off_and_is_logged(bench: Bench) -> None:
    def interrupt(event: AcquisitionEvent) -> None:
        if event.stage == Stage.CAPTURE and event.percent == 50:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        bench.acquire(events=interrupt)
    assert lamps_on_the_wire(bench.lab) == [] and bench.events()[-1] == "acquisition_aborted"
    assert bench.session.captured_lamps() == []


# ------------------------------------------------------------------ the steps alone and composed

FRAME = {"session_created", "acquisition_started", "acquisition_finished"}


def _step_lines(session: Session) -> list[tuple]:
    """The session log without the lines that open and close a run: (event, lamp, k, n, sha256) per line."""
    return [(r["event"], r.get("lamp"), r.get("k"), r.get("n"), r.get("sha256"))
            for r in session.read_log() if r["event"] not in FRAME]


def test_scan_range_alone_stores_the_range_and_stops_with_lamps_off(bench: Bench) -> None:
    result = bench.scan_range()
    assert not result.range_reused and (bench.session.path / "range.exr").is_file()
    assert bench.session.plan == [] and bench.session.captured_lamps() == []
    assert bench.events() == ["session_created", "acquisition_started", "range_scanned", "acquisition_finished"]
    assert lamps_on_the_wire(bench.lab) == []


def test_scan_range_on_a_recorded_range_reuses_it_without_scanning(bench: Bench) -> None:
    bench.scan_range()
    scans = bench.lab.digitizer.commands.count("SCAN RANGE")
    again = bench.scan_range()
    assert scans == 1 and again.range_reused and bench.lab.digitizer.commands.count("SCAN RANGE") == scans
    assert bench.events()[-2:] == ["range_reused", "acquisition_finished"]


def test_capture_of_one_lamp_stores_exactly_that_lamp(bench: Bench, tmp_path: Path) -> None:
    bench.scan_range()
    bench.plan()
    lamp = bench.session.plan[1]
    result = bench.capture(lamps=lamp)
    assert result.captured == [lamp] and bench.session.captured_lamps() == [lamp]
    direct = simulate_session(tmp_path / "direct", SCENE, [lamp], bench.session.rig, OPTIONS)
    assert bench.session.capture_entry(lamp)["sha256"] == direct.capture_entry(lamp)["sha256"]
    assert lamps_on_the_wire(bench.lab) == []


def test_capture_refuses_a_lamp_that_is_neither_planned_nor_held_out(bench: Bench) -> None:
    bench.scan_range()
    bench.plan()
    stray = next(p for p in range(bench.session.rig.n_lamps) if p not in bench.session.plan)
    before = bench.events()
    with pytest.raises(ValueError, match=f"\\[{stray}\\] are neither planned nor held out"):
        bench.capture(lamps=[bench.session.plan[0], stray])
    assert bench.events() == before and bench.session.captured_lamps() == []


def test_cancel_mid_capture_aborts_with_lamps_off_and_resume_captures_only_the_rest(bench: Bench) -> None:
    bench.scan_range()
    bench.plan()
    cancel = threading.Event()

    def cancel_while_second_lamp_turns(event: AcquisitionEvent) -> None:
        if event.stage == Stage.CAPTURE and event.k == 1 and event.percent == 50:
            cancel.set()

    with pytest.raises(AcquisitionAborted):
        bench.capture(events=cancel_while_second_lamp_turns, cancel=cancel)
    first, rest = bench.session.plan[0], bench.session.plan[1:]
    assert lamps_on_the_wire(bench.lab) == [] and bench.events()[-1] == "acquisition_aborted"
    assert Session.open(bench.session.path, verify=True).captured_lamps() == [first]
    resumed = bench.capture()
    assert resumed.reused == [first] and resumed.captured == rest


def test_acquire_is_scan_range_then_plan_then_capture(make_bench: Callable[..., Bench]) -> None:
    whole, steps = make_bench(name="whole"), make_bench(name="steps")
    seen_whole: list[AcquisitionEvent] = []
    seen_steps: list[AcquisitionEvent] = []
    whole.acquire(events=seen_whole.append)
    steps.scan_range(events=seen_steps.append)
    steps.plan(events=seen_steps.append)
    steps.capture(events=seen_steps.append)
    assert steps.session.plan == whole.session.plan
    assert {p: steps.session.capture_entry(p)["sha256"] for p in steps.session.captured_lamps()} == \
        {p: whole.session.capture_entry(p)["sha256"] for p in whole.session.captured_lamps()}
    assert _step_lines(steps.session) == _step_lines(whole.session)

    def inner(seen: list[AcquisitionEvent]) -> list[tuple]:
        return [(e.stage, e.message, e.k, e.n, e.lamp, e.percent) for e in seen
                if e.stage not in (Stage.CONNECT, Stage.DONE)]

    assert inner(seen_steps) == inner(seen_whole)


def test_connect_devices_raises_a_stuck_relay_as_an_acquisition_error(tmp_path: Path) -> None:
    config = quick_sim_config(tmp_path)
    config.relay_faults.stuck_on = {17}
    with SimLab(config) as lab, pytest.raises(AcquisitionError) as err:
        connect_devices(quick_lab_config(lab))
    assert err.value.device.startswith("lamp bank") and err.value.step == "connect: connect: all off"
    assert "lamp 17 (unit 1 coil 17) reads on" in err.value.detail


# ------------------------------------------------------------------ the final read-back on every exit path
# After each case the coils are read by the test's own Modbus client (labkit.lamps_on_the_wire), never the driver's.

LASTING = {  # faults from the 2nd lamp's switch-off on, lasting: the lamp being captured cannot be switched off
    "connection dropped on every write": _relay("drop_connection", times=-1, after=6, match="write"),
    "modbus exception on every write": _relay("exception", times=-1, after=6, match="write"),
}


def test_finished_run_reads_every_lamp_back_off_into_the_result_and_the_log(bench: Bench) -> None:
    result = bench.acquire()
    assert result.lamps is not None and result.lamps.all_off and lamps_on_the_wire(bench.lab) == []
    assert bench.session.read_log()[-1]["lamps_read_back"] == {"known": True, "on": [], "error": ""}


@pytest.mark.parametrize("name", LASTING)
def test_lasting_modbus_fault_mid_capture_names_the_lamp_left_on(make_bench: Callable[..., Bench], name: str) -> None:
    bench = make_bench()
    LASTING[name](bench.lab)
    with pytest.raises(AcquisitionError) as err:
        bench.acquire()
    on = lamps_on_the_wire(bench.lab)
    assert on == [bench.session.plan[1]]  # the fault really left the lamp being captured lit
    assert err.value.lamps.known and err.value.lamps.lamps_on == tuple(on)
    last = bench.session.read_log()[-1]
    assert last["event"] == "acquisition_failed" and last["lamps_read_back"]["on"] == on
    assert f"LAMPS STILL ON: lamp {on[0]} " in last["error"]
    bench.lab.relay_board.faults.drop_connection = bench.lab.relay_board.faults.exception = Trigger()


def test_welded_relay_is_named_by_the_final_read_back(bench: Bench) -> None:
    def weld(event: AcquisitionEvent) -> None:
        if event.stage == Stage.CAPTURE and event.k == 1 and event.message.endswith("stored"):
            bench.lab.relay_board.stick(40, True)

    with pytest.raises(AcquisitionError) as err:
        bench.acquire(events=weld)
    assert err.value.lamps.lamps_on == (40,) == tuple(lamps_on_the_wire(bench.lab))
    bench.lab.relay_board.stick(40, None)


def test_relay_stuck_on_at_connect_is_named_by_the_read_back_of_the_failed_connect(tmp_path: Path) -> None:
    config = quick_sim_config(tmp_path)
    config.relay_faults.stuck_on = {17}
    with SimLab(config) as lab:
        with pytest.raises(AcquisitionError) as err:
            connect_devices(quick_lab_config(lab))
        assert err.value.lamps.lamps_on == (17,) == tuple(lamps_on_the_wire(lab))


def test_board_that_stops_answering_mid_capture_leaves_the_lamp_state_unknown(
        make_bench: Callable[..., Bench]) -> None:
    bench = make_bench()
    bench.lab.relay_board.faults.drop_reply = Trigger(times=-1, after=8)
    with pytest.raises(AcquisitionError) as err:
        bench.acquire()
    assert not err.value.lamps.known and "no valid reply" in err.value.lamps.error
    assert bench.session.read_log()[-1]["lamps_read_back"]["known"] is False
    bench.lab.relay_board.faults.drop_reply = Trigger()


def test_ctrl_c_is_raised_as_interrupted_with_an_all_off_read_back(bench: Bench) -> None:
    def interrupt(event: AcquisitionEvent) -> None:
        if event.stage == Stage.CAPTURE and event.percent == 50:
            raise KeyboardInterrupt

    with pytest.raises(Interrupted) as err:
        bench.acquire(events=interrupt)
    assert err.value.signal_name == "SIGINT" and err.value.lamps.all_off and lamps_on_the_wire(bench.lab) == []


def test_close_that_finds_a_lamp_still_on_is_an_error_naming_it(bench: Bench) -> None:
    bench.acquire()
    bench.lab.relay_board.stick(22, True)
    with pytest.raises(AcquisitionError) as err:
        bench.devices.close()
    assert err.value.step == "close: close" and err.value.lamps.lamps_on == (22,) == tuple(lamps_on_the_wire(bench.lab))
    bench.lab.relay_board.stick(22, None)
