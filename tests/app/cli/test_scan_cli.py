"""`refscan scan` and `refscan sim-lab` as processes: kill -9 and --resume, bad input, a separately running lab."""

from __future__ import annotations

import hashlib
import json
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest
from labkit import CONFIGS, quick_lab_toml, sim_lab_process, with_line

from app.cli.main import main
from app.session.store import Session

ROOT = Path(__file__).resolve().parents[3]
SCAN_ARGS = ["--scene", "vase", "--rows", "32", "--cols", "32", "--seed", "7", "--spp", "2", "--bounces", "1",
             "--held-out", "29", "--range-noise", "0.0002"]
KILL_POINTS = [("session_created", 1), ("range_scanned", 1), ("lamp_on", 2), ("capture_stored", 4)]


def refscan(*args: object) -> list[str]:
    """The command line of one refscan run in a fresh interpreter."""
    return [sys.executable, "-m", "app.cli.main", *map(str, args)]


def run_to_end(*args: object) -> subprocess.CompletedProcess:
    """Run refscan to completion, failing the test on a non-zero exit."""
    done = subprocess.run(refscan(*args), capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    return done


def digests(session: Path) -> dict[str, str]:
    """sha256 of the range image and of every capture file."""
    files = [session / "range.exr", *sorted((session / "captures").glob("lamp_*.exr"))]
    return {f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in files}


def snapshot(directory: Path) -> dict[str, bytes]:
    """Every file's bytes under a directory."""
    return {str(f.relative_to(directory)): f.read_bytes() for f in sorted(directory.rglob("*")) if f.is_file()}


def events(log: Path) -> list[dict]:
    """The complete lines of a log.jsonl that is being written."""
    if not log.is_file():
        return []
    lines = log.read_text().splitlines()
    out = []
    for line in lines:
        try:
            out.append(json.loads(line))
        except ValueError:
            break
    return out


def kill_at(args: list[object], log: Path, event: str, count: int) -> None:
    """Start a scan and SIGKILL it once its log shows `count` `event` lines."""
    proc = subprocess.Popen(refscan(*args), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)
    try:
        deadline = time.monotonic() + 60
        while sum(r["event"] == event for r in events(log)) < count:
            assert proc.poll() is None, f"the scan ended before its {count}th {event}"
            assert time.monotonic() < deadline, f"no {count}th {event} within 60 s"
            time.sleep(0.005)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL


@pytest.fixture(scope="module")
def lab_toml(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The quick simulated lab as a TOML file."""
    return quick_lab_toml(tmp_path_factory.mktemp("lab"))


@pytest.fixture(scope="module")
def reference(lab_toml: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted scan with the standard arguments."""
    out = tmp_path_factory.mktemp("reference") / "session"
    run_to_end("scan", "--lab", lab_toml, "--out", out, *SCAN_ARGS)
    return out


@pytest.fixture(scope="module", params=KILL_POINTS, ids=[f"{e}-{n}" for e, n in KILL_POINTS])
def resumed(request: pytest.FixtureRequest, lab_toml: Path,
            tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[int], list[dict]]:
    """A scan killed -9 at one point and finished with --resume: (session, lamps done before, resume's log)."""
    event, count = request.param
    out = tmp_path_factory.mktemp(f"killed-{event}") / "session"
    kill_at(["scan", "--lab", lab_toml, "--out", out, *SCAN_ARGS], out / "log.jsonl", event, count)
    before = Session.open(out, require_range=False)
    done = [p for p in before.plan + before.held_out if before.verify_capture(p)]
    n_lines = len(events(out / "log.jsonl"))
    run_to_end("scan", "--resume", out)
    return out, done, events(out / "log.jsonl")[n_lines:]


def test_resume_after_kill_gives_the_images_of_an_uninterrupted_run(resumed: tuple, reference: Path) -> None:
    session, _, _ = resumed
    assert digests(session) == digests(reference)
    assert Session.open(session, verify=True).pending_lamps() == []


def test_resume_after_kill_captures_only_what_was_not_stored(resumed: tuple) -> None:
    session, done, log = resumed
    s = Session.open(session)
    stored_now = [r["lamp"] for r in log if r["event"] == "capture_stored"]
    assert stored_now == [p for p in s.plan + s.held_out if p not in done]
    assert log[-1]["event"] == "acquisition_finished" and log[-1]["reused"] == done


# ------------------------------------------------------------------ bad input


def test_missing_lab_config_is_one_line_exit_2_and_creates_nothing(tmp_path: Path, capsys) -> None:
    code = main(["scan", "--lab", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "s")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "nope.toml" in err
    assert not (tmp_path / "s").exists()


def test_unknown_key_in_lab_config_is_one_line_exit_2_naming_it(lab_toml: Path, tmp_path: Path, capsys) -> None:
    bad = with_line(lab_toml, "digitizer", "bogus = 1")
    code = main(["scan", "--lab", str(bad), "--out", str(tmp_path / "s")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "digitizer.bogus" in err
    assert not (tmp_path / "s").exists()


def test_bad_acquisition_key_on_resume_leaves_the_recorded_session_untouched(
        lab_toml: Path, reference: Path, tmp_path: Path, capsys) -> None:
    copy = shutil.copytree(reference, tmp_path / "copy")
    before = snapshot(copy)
    bad = with_line(lab_toml, "acquisition", "dark_level = 0.1")
    code = main(["scan", "--resume", str(copy), "--lab", str(bad)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "acquisition.dark_level" in err
    assert snapshot(copy) == before


def test_new_scan_into_a_recorded_session_is_refused_and_overwrites_nothing(
        lab_toml: Path, reference: Path, tmp_path: Path, capsys) -> None:
    copy = shutil.copytree(reference, tmp_path / "copy")
    before = snapshot(copy)
    code = main(["scan", "--lab", str(lab_toml), "--out", str(copy)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "--resume" in err
    assert snapshot(copy) == before


def test_resume_with_a_different_seed_is_refused(reference: Path, tmp_path: Path, capsys) -> None:
    copy = shutil.copytree(reference, tmp_path / "copy")
    code = main(["scan", "--resume", str(copy), "--seed", "8"])
    err = capsys.readouterr().err
    assert code == 2 and "--seed 8 differs from the session's recorded 7" in err


def test_resume_with_a_different_range_noise_is_refused(reference: Path, tmp_path: Path, capsys) -> None:
    copy = shutil.copytree(reference, tmp_path / "copy")
    code = main(["scan", "--resume", str(copy), "--range-noise", "0"])
    err = capsys.readouterr().err
    assert code == 2 and "--range-noise 0.0 differs from the session's recorded 0.0002" in err


def test_the_range_noise_is_recorded(reference: Path) -> None:
    assert Session.open(reference).manifest["render"]["range_noise"] == 0.0002


def test_a_scan_records_its_operator_and_notes_and_a_resume_logs_who_resumed(lab_toml: Path, tmp_path: Path,
                                                                            capsys) -> None:
    out = tmp_path / "s"
    args = ["--scene", "sphere", "--rows", "16", "--cols", "16", "--spp", "1", "--bounces", "0"]
    assert main(["scan", "--lab", str(lab_toml), "--out", str(out), "--operator", "K. Ito", "--notes", "run 1",
                 *args]) == 0
    s = Session.open(out)
    assert (s.operator, s.notes) == ("K. Ito", "run 1") and s.id
    assert main(["scan", "--resume", str(out), "--operator", "M. Sato"]) == 0
    assert Session.open(out).read_log()[-1]["event"] == "acquisition_finished"
    assert [r["operator"] for r in Session.open(out).read_log() if r["event"] == "resumed_by"] == ["M. Sato"]
    assert Session.open(out).operator == "K. Ito"                           # the session's own record stays


def test_notes_on_resume_are_refused(reference: Path, tmp_path: Path, capsys) -> None:
    copy = shutil.copytree(reference, tmp_path / "copy")
    code = main(["scan", "--resume", str(copy), "--notes", "later"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "--notes are recorded when a session is created" in err


def test_scene_with_a_real_lab_is_refused(tmp_path: Path, capsys) -> None:
    code = main(["scan", "--lab", str(CONFIGS / "lab-example.toml"), "--scene", "vase", "--out", str(tmp_path / "s")])
    assert code == 2 and "--scene only applies to a simulated lab" in capsys.readouterr().err


def test_real_lab_without_its_hardware_fails_naming_the_port_and_records_nothing(tmp_path: Path, capsys) -> None:
    port = tmp_path / "ttyUSB9"
    lab = tmp_path / "lab.toml"
    lab.write_text((CONFIGS / "lab-example.toml").read_text().replace('"/dev/ttyUSB0"', f'"{port}"', 1))
    code = main(["scan", "--lab", str(lab), "--out", str(tmp_path / "s")])
    err = capsys.readouterr().err
    assert code == 1 and f"digitizer ({port}): connect: open port" in err
    assert not (tmp_path / "s").exists()


# ------------------------------------------------------------------ refscan sim-lab


def test_sim_lab_serves_a_scan_from_another_process_until_ctrl_c(lab_toml: Path, tmp_path: Path) -> None:
    with sim_lab_process(lab_toml, tmp_path, "--scene", "sphere", "--rows", 32, "--cols", 32) as lab:
        assert lab.address[0] == "127.0.0.1"
        assert tomllib.loads(lab.lab_toml.read_text())["digitizer"]["port"].startswith("/dev/")
        run_to_end("scan", "--lab", lab.lab_toml, "--out", tmp_path / "s", "--rows", 32, "--cols", 32)
        session = Session.open(tmp_path / "s", verify=True)
        assert session.plan and session.pending_lamps() == []
    assert lab.proc.returncode == 0                      # Ctrl-C ends the simulated lab cleanly


@pytest.mark.parametrize("bad,named", [
    (["--spp", "0"], "--spp 0"), (["--bounces", "-1"], "--bounces -1"), (["--seed", "-1"], "--seed -1"),
    (["--rows", "0", "--cols", "0"], "--rows 0"), (["--cols", "0"], "--cols 0"),
    (["--rows", "100000", "--cols", "100000"], "100000x100000"),
])
def test_scan_with_a_bad_number_is_one_line_exit_2_and_records_nothing(lab_toml: Path, tmp_path: Path, capsys,
                                                                       bad: list[str], named: str) -> None:
    code = main(["scan", "--lab", str(lab_toml), "--out", str(tmp_path / "s"), "--scene", "vase", *bad])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and named in err
    assert not (tmp_path / "s").exists()


# ------------------------------------------------------------------ resume without a session, damaged captures


def test_resume_of_a_directory_that_does_not_exist_is_refused_and_creates_nothing(tmp_path: Path, capsys) -> None:
    code = main(["scan", "--resume", str(tmp_path / "s")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "nothing to resume: the directory does not exist" in err
    assert f"refscan scan --out {tmp_path / 's'}" in err and not (tmp_path / "s").exists()


def test_resume_of_an_empty_directory_is_refused_saying_it_is_empty(tmp_path: Path, capsys) -> None:
    (tmp_path / "s").mkdir()
    code = main(["scan", "--resume", str(tmp_path / "s")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "the directory is empty (no session.toml)" in err
    assert list((tmp_path / "s").iterdir()) == []


def test_resume_without_session_toml_is_refused_listing_what_the_directory_holds(reference: Path, tmp_path: Path,
                                                                                 capsys) -> None:
    copy = shutil.copytree(reference, tmp_path / "copy")
    (copy / "session.toml").unlink()
    before = snapshot(copy)
    code = main(["scan", "--resume", str(copy)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1
    assert "has no session.toml, so it cannot be resumed (it holds: captures/, log.jsonl, range.exr, truth.exr)" in err
    assert snapshot(copy) == before


def test_resume_of_leftovers_of_a_first_write_is_refused_naming_them(tmp_path: Path, capsys) -> None:
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / ".session.tmp-0123abcd.toml").write_text("[session")
    code = main(["scan", "--resume", str(tmp_path / "s")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "only leftovers of an interrupted first write" in err
    assert ".session.tmp-0123abcd.toml" in err and (tmp_path / "s" / ".session.tmp-0123abcd.toml").is_file()


def test_new_scan_over_leftovers_of_a_first_write_moves_them_aside(lab_toml: Path, tmp_path: Path) -> None:
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / ".session.tmp-0123abcd.toml").write_text("[session")
    run_to_end("scan", "--lab", lab_toml, "--out", tmp_path / "s", "--scene", "sphere", "--rows", 16, "--cols", 16,
               "--spp", 1, "--bounces", 0)
    (aside,) = tmp_path.glob("s.replaced-*")
    assert (aside / ".session.tmp-0123abcd.toml").read_text() == "[session"
    assert Session.open(tmp_path / "s", verify=True).pending_lamps() == []


def test_scan_failing_before_the_session_exists_says_nothing_was_recorded_not_resume(tmp_path: Path,
                                                                                     capsys) -> None:
    lab = tmp_path / "lab.toml"
    lab.write_text((CONFIGS / "lab-example.toml").read_text().replace('"/dev/ttyUSB0"', f'"{tmp_path / "tty9"}"', 1))
    code = main(["scan", "--lab", str(lab), "--out", str(tmp_path / "s")])
    err = capsys.readouterr().err
    assert code == 1 and "nothing was recorded in" in err and "--resume" not in err
    assert not (tmp_path / "s").exists()


def damage(file: Path, how: str) -> bytes:
    """Damage a file as a bad disk or an interrupted copy would (one flipped byte, cut in half, emptied)."""
    data = bytearray(file.read_bytes())
    if how == "flipped":
        data[len(data) // 2] ^= 0xFF
    elif how == "truncated":
        data = data[: len(data) // 2]
    else:
        data = bytearray()
    file.write_bytes(bytes(data))
    return bytes(data)


@pytest.mark.parametrize("how", ["flipped", "truncated", "empty"])
def test_resume_captures_a_damaged_capture_again_and_keeps_the_damaged_file_aside(
        reference: Path, tmp_path: Path, how: str) -> None:
    copy = shutil.copytree(reference, tmp_path / "copy")
    lamp = Session.open(copy).plan[1]
    damaged = damage(copy / "captures" / f"lamp_{lamp:03d}.exr", how)
    n_lines = len(events(copy / "log.jsonl"))
    run_to_end("scan", "--resume", copy)
    assert digests(copy) == digests(reference)
    (aside,) = (copy / "captures").glob(f"lamp_{lamp:03d}.exr.damaged-*")
    assert aside.read_bytes() == damaged
    log = events(copy / "log.jsonl")[n_lines:]
    assert [(r["lamp"], r["aside"]) for r in log if r["event"] == "capture_set_aside"] == [
        (lamp, f"captures/{aside.name}")]
    assert [r["lamp"] for r in log if r["event"] == "capture_stored"] == [lamp]


@pytest.mark.parametrize("how", ["truncated", "empty"])
def test_estimate_of_a_session_with_a_damaged_capture_is_one_line_naming_it(reference: Path, tmp_path: Path, capsys,
                                                                            how: str) -> None:
    copy = shutil.copytree(reference, tmp_path / "copy")
    lamp = Session.open(copy).plan[0]
    damage(copy / "captures" / f"lamp_{lamp:03d}.exr", how)
    code = main(["estimate", str(copy)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and f"captures/lamp_{lamp:03d}.exr: not a readable OpenEXR file" in err


def test_resume_after_a_torn_log_line_finishes_it_and_the_log_reads_whole(reference: Path, tmp_path: Path) -> None:
    copy = shutil.copytree(reference, tmp_path / "copy")
    with open(copy / "log.jsonl", "a") as f:
        f.write('{"t": "2026-12-18T16:00:00.000Z", "event": "lamp_o')   # kill -9 in the middle of an append
    n_lines = len((copy / "log.jsonl").read_text().splitlines())
    run_to_end("scan", "--resume", copy)
    records = Session.open(copy).read_log()
    torn = [r for r in records if r["event"] == "log_torn_line"]
    assert [r["line"] for r in torn] == [n_lines] and records[-1]["event"] == "acquisition_finished"


def test_resume_of_a_session_recorded_with_spp_0_is_refused_naming_the_record(reference: Path, tmp_path: Path,
                                                                             capsys) -> None:
    copy = shutil.copytree(reference, tmp_path / "copy")
    manifest = copy / "session.toml"
    manifest.write_text(manifest.read_text().replace("[render]\nspp = 2", "[render]\nspp = 0", 1))
    before = snapshot(copy)
    code = main(["scan", "--resume", str(copy), "--spp", "16"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "its recorded [render]/seed cannot be rendered (--spp 0" in err
    assert snapshot(copy) == before
