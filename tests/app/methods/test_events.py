"""Typed estimation events and the cancel token: the emitter, and the pipeline's events on a concave session."""

import shutil
import threading

import pytest

from app.acquisition.simulate import SimOptions, simulate_session
from app.methods.events import EstimationCancelled, Stage, emitter
from app.methods.pipeline import EstimationConfig, PipelineError, estimate_session
from app.session.store import RESULTS_DIR, Session
from estimation.core.rig import RigConfig
from estimation.local import LocalConfig
from estimation.photon.inverse import PhotonConfig

LAMPS = [53, 41, 1, 0, 59, 47]


def fast(**photon) -> EstimationConfig:
    """Methods I and II robust, method III with few photons and iterations (the events, not the accuracy)."""
    return EstimationConfig(local=LocalConfig(variant="robust"),
                            photon=PhotonConfig(**{"photons": 20_000, "joint_iterations": 2, **photon}))


@pytest.fixture(scope="module")
def duck(tmp_path_factory):
    """A small concave session (the duck, interreflection), recorded once for the module."""
    return simulate_session(tmp_path_factory.mktemp("events") / "duck", "duck", LAMPS, RigConfig(n_rows=48, n_cols=48),
                            SimOptions(spp=4, bounces=1, noise="default", seed=5))


@pytest.fixture
def fresh(duck, tmp_path):
    """A copy of the session without results."""
    path = shutil.copytree(duck.path, tmp_path / "duck")
    shutil.rmtree(path / RESULTS_DIR, ignore_errors=True)
    return Session.open(path)


@pytest.fixture(scope="module")
def full_run(duck, tmp_path_factory):
    """Every event and the reports of methods I, II and III on (a copy of) the duck."""
    path = shutil.copytree(duck.path, tmp_path_factory.mktemp("run") / "duck")
    seen = []
    reports = estimate_session(Session.open(path), ["local", "radiosity", "photon"], fast(), events=seen.append)
    return seen, reports


def test_a_part_maps_its_share_into_its_parent_s_part():
    seen = []
    em = emitter(seen.append)
    em.part(0.5, 1.0, "photon").part(0.0, 0.5).emit(Stage.METHOD, "m", at=0.5)
    assert seen[0].fraction == pytest.approx(0.625) and seen[0].method == "photon"


def test_the_fraction_never_goes_back():
    seen = []
    em = emitter(seen.append)
    em.emit(Stage.METHOD, "late", at=0.7)
    em.emit(Stage.METHOD, "early", at=0.2)
    assert [e.fraction for e in seen] == [0.7, 0.7]


def test_an_event_after_the_token_is_set_raises_and_is_not_sent():
    seen, cancel = [], threading.Event()
    em = emitter(seen.append, cancel)
    cancel.set()
    with pytest.raises(EstimationCancelled, match="^estimation cancelled$"):
        em.emit(Stage.METHOD, "m")
    assert seen == []


def test_cancelled_is_a_pipeline_error():
    assert issubclass(EstimationCancelled, PipelineError)


def test_the_done_event_is_sent_whatever_the_token_says():
    seen, cancel = [], threading.Event()
    cancel.set()
    emitter(seen.append, cancel).done("finished")
    assert seen[0].final and seen[0].fraction == 1.0


def test_events_arrive_stage_by_stage_in_the_order_run(full_run):
    seen, _ = full_run
    stages = [e.stage for e in seen if e.stage != Stage.ITERATION]
    assert stages == [Stage.GEOMETRY, Stage.METHOD, Stage.METHOD, Stage.FORM_FACTORS, Stage.INTERREFLECTION,
                      Stage.FORWARD, Stage.METHOD, Stage.TRACING, Stage.DONE]
    assert [e.method for e in seen if e.stage == Stage.METHOD] == ["local", "radiosity", "photon"]


def test_the_fraction_rises_monotonically_to_one(full_run):
    seen, _ = full_run
    fractions = [e.fraction for e in seen]
    assert all(0.0 <= f <= 1.0 for f in fractions)
    assert all(b >= a for a, b in zip(fractions, fractions[1:], strict=False))
    assert fractions[-1] == 1.0 and fractions[-2] < 1.0 and seen[-1].final


def test_elapsed_time_counts_up_from_the_run_s_start(full_run):
    seen, _ = full_run
    elapsed = [e.elapsed_s for e in seen]
    assert elapsed[0] >= 0 and all(b >= a for a, b in zip(elapsed, elapsed[1:], strict=False))


def test_method_iii_sends_one_event_per_iteration_with_the_reported_error(full_run):
    seen, reports = full_run
    its = [e for e in seen if e.stage == Stage.ITERATION]
    recorded = reports["photon"].extra["iterations"]
    assert len(recorded) >= 2
    assert [e.iteration for e in its] == [it["iteration"] for it in recorded]
    assert [e.error for e in its] == [it["error"] for it in recorded]
    assert {e.method for e in its} == {"photon"}


def test_the_initial_method_run_inside_method_iii_reports_as_itself(fresh):
    seen = []
    estimate_session(fresh, ["photon"], fast(initial="radiosity"), events=seen.append, savings=False)
    inner = [e for e in seen if e.stage == Stage.FORM_FACTORS]
    assert [e.method for e in inner] == ["radiosity"]
    photon = [e.fraction for e in seen if e.stage == Stage.METHOD]
    assert inner[0].fraction > photon[0]


def test_cancelling_mid_run_stops_and_the_running_method_writes_nothing(fresh):
    cancel = threading.Event()
    seen = []

    def sink(event):
        seen.append(event)
        if event.stage == Stage.ITERATION:
            cancel.set()

    with pytest.raises(EstimationCancelled):
        estimate_session(fresh, ["local", "photon"], fast(initial="local"), events=sink, cancel=cancel,
                         savings=False)
    results = fresh.path / RESULTS_DIR
    assert (results / "local" / "report.json").is_file()            # finished before the cancel: kept
    assert not (results / "photon").exists()
    assert [e.iteration for e in seen if e.stage == Stage.ITERATION] == [0]
    assert not any(e.final for e in seen)
