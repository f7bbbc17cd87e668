"""The session's job lane on the lock-step simulator: a test run as a job, STOP and Cancel
pre-empt it within one control tick, the recording says so, nothing blocks the caller."""

import threading

import pytest

from app.core.jobs import STOP_REASON, CancelToken, JobCancelled
from app.core.recording import open_session
from app.core.session import Session
from app.core.testkinds import TestSpec
from app.core.testrun import start_test_run


@pytest.fixture
def session(tmp_path):
    s = Session("sim", log_dir=tmp_path / "gui")  # lock-step sim: device time only when asked
    s.connect()
    assert s.wait_idle(60)
    assert s.state == "connected"
    yield s
    s.close()


def _device(session):
    return session.client.transport.device


def _events(path):
    return [e for e in open_session(path).events()]


def _step_specs():
    return [TestSpec("step", axis="pitch", loop="pos", amplitude_rad=0.5, duration_s=3.0, name="long step"),
            TestSpec("step", axis="yaw", loop="pos", amplitude_rad=0.3, duration_s=3.0, name="never run")]


def _run_with(session, tmp_path, fraction, action):
    """Start the seed-like run as the Tests dock does; call ``action(job)`` on the job's
    thread once progress passes ``fraction`` (a deterministic device tick)."""
    device = _device(session)
    seen = {}

    def hook(j):
        if "tick" not in seen and j.fraction >= fraction:
            seen["tick"] = device.ticks
            action(j)

    job = start_test_run(session, _step_specs(), link="sim", log_dir=tmp_path / "runs", plots=False,
                         on_progress=hook)
    assert job.wait(60)
    return job, seen


def test_stop_preempts_a_running_test_within_one_tick_motors_off_recorded(session, tmp_path):
    def stop(_job):
        assert session.stop().wait(30)  # answered: the device has acted on it

    job, seen = _run_with(session, tmp_path, 0.2, stop)
    device = _device(session)
    assert job.state == "cancelled" and job.reason == STOP_REASON
    assert device.ticks - seen["tick"] <= 1  # the STOP's own tick; the job granted none after it
    assert device.firmware.mode == "IDLE" and not device.firmware.motors_on
    outcome = job.result
    assert outcome.cancelled == STOP_REASON and not outcome.passed
    assert [r.spec.name for r in outcome.results] == ["long step"]  # the second test never started
    assert outcome.results[0].cancelled == STOP_REASON
    types = [(e["type"], e.get("status"), e.get("reason")) for e in _events(outcome.session)]
    assert ("test_cancelled", None, STOP_REASON) in types
    assert ("job_end", "cancelled", STOP_REASON) in types
    assert outcome.doc["cancelled"] == STOP_REASON and outcome.doc["passed"] is False


def test_cancel_ends_within_one_tick_and_holds_where_it_is(session, tmp_path):
    job, seen = _run_with(session, tmp_path, 0.2, lambda j: j.cancel())
    device = _device(session)
    assert job.state == "cancelled" and job.reason == "cancelled"
    # at most one tick: the one that answers the hold setpoint sent after the job ended
    assert device.ticks - seen["tick"] <= 1
    fw = device.firmware
    assert fw.mode == "JPOS" and fw.motors_on
    events = _events(job.result.session)
    assert any(e["type"] == "job_end" and e["status"] == "cancelled" for e in events)


def test_a_run_to_the_end_is_done_and_recorded_as_the_cli_records_it(session, tmp_path):
    spec = TestSpec("step", axis="roll", loop="pos", amplitude_rad=0.3, duration_s=1.0, pre_s=0.5, name="short")
    job = start_test_run(session, [spec], link="sim", log_dir=tmp_path / "runs", title="t.toml")
    assert job.wait(60)
    assert job.state == "done"
    out = job.result
    assert out.metrics_file.exists() and len(out.plots) == 1
    events = _events(out.session)
    kinds = [e["type"] for e in events]
    assert kinds.index("test_start") < kinds.index("test_end") < kinds.index("job_end")
    assert next(e for e in events if e["type"] == "test_start")["kind"] == "step"


def test_start_job_does_not_block_and_the_worker_stays_free(session):
    release = threading.Event()

    def fn(client, job):
        release.wait(60)
        job.token.check()
        return "ok"

    job = session.start_job("waiting", fn)
    assert session.job is job
    with pytest.raises(RuntimeError, match="still running"):
        session.start_job("second", fn)
    session.set_setpoint("JPOS", (0.0, 0.0, 0.1))
    assert session.wait_idle(30)  # the command worker ran while the job waits
    assert _device(session).firmware.mode == "JPOS"
    release.set()
    assert job.wait(60) and job.state == "done" and job.result == "ok"
    assert session.job is None


def test_a_cancelled_job_cannot_move_the_gimbal_any_more(session):
    got = {}

    def fn(client, job):
        job.cancel()
        try:
            client.set_setpoint("JPOS", (0.0, 0.0, 0.5))
        except JobCancelled as exc:
            got["reason"] = exc.reason
        client.sim_base("PITCH", 0.0, 1.0)  # stopping the base stays allowed
        client.wait_ticks(5)

    job = session.start_job("guarded", fn)
    assert job.wait(60)
    assert got == {"reason": "cancelled"} and job.state == "cancelled"
    assert _device(session).firmware.mode == "IDLE"  # the refused JPOS never reached it; no hold: no telemetry seen


def test_cancel_token_first_reason_wins():
    token = CancelToken()
    assert token.cancel("a") and not token.cancel("b") and token.reason == "a"
    with pytest.raises(JobCancelled, match="a"):
        token.check()


def test_cancel_holds_before_the_finished_tests_are_written_out(session, tmp_path, monkeypatch):
    """A cancel after some tests have finished holds the joints at once, not after their PNGs
    (on a real-time gimbal writing them takes seconds, while a JVEL step would run on until
    its setpoint expires)."""
    import app.core.testrun as testrun

    device = _device(session)
    seen = {}
    real_write = testrun.write_outputs

    def write_outputs(*args, **kwargs):
        seen["mode_when_writing"] = device.firmware.mode
        return real_write(*args, **kwargs)

    monkeypatch.setattr(testrun, "write_outputs", write_outputs)
    specs = [TestSpec("step", axis="roll", loop="pos", amplitude_rad=0.2, duration_s=0.5, pre_s=0.3, name="done first"),
             TestSpec("step", axis="yaw", loop="vel", amplitude_rad=0.8, duration_s=1.5, pre_s=0.3, name="cancelled")]

    def hook(j):
        if "tick" not in seen and j.label == "cancelled" and device.firmware.mode == "JVEL":
            seen["tick"] = device.ticks
            j.cancel()

    job = start_test_run(session, specs, link="sim", log_dir=tmp_path / "runs", plots=False, on_progress=hook)
    assert job.wait(60)
    assert "tick" in seen and job.state == "cancelled"
    assert [r.cancelled for r in job.result.results] == [None, "cancelled"]
    assert seen["mode_when_writing"] == "JPOS"  # held before the outputs, not still in the test's JVEL
    assert device.firmware.mode == "JPOS" and device.firmware.motors_on


def test_a_stop_after_the_motion_keeps_the_finished_runs_verdict(session, tmp_path, monkeypatch):
    """STOP while the finished run writes its files: motors off, but the job is ``done``
    with the run's outcome (not ``cancelled`` beside a JSON that says passed), and the
    recording says the STOP came late."""
    import app.core.testrun as testrun

    device = _device(session)
    real_write = testrun.write_outputs

    def write_outputs(*args, **kwargs):
        assert session.stop().wait(30)
        return real_write(*args, **kwargs)

    monkeypatch.setattr(testrun, "write_outputs", write_outputs)
    specs = [TestSpec("step", axis="roll", loop="pos", amplitude_rad=0.2, duration_s=0.8, pre_s=0.3, name="short")]
    job = start_test_run(session, specs, link="sim", log_dir=tmp_path / "runs", plots=False)
    assert job.wait(60)
    assert job.state == "done" and job.reason == STOP_REASON
    outcome = job.result
    assert outcome.cancelled is None and outcome.passed
    assert not device.firmware.motors_on  # the STOP itself still acted
    ends = [e for e in _events(outcome.session) if e["type"] == "job_end"]
    assert ends and all(e["status"] == "done" and e.get("late_cancel") == STOP_REASON for e in ends)


def test_a_stop_during_the_motion_still_cancels(session, tmp_path):
    job, _ = _run_with(session, tmp_path, 0.2, lambda _j: session.stop().wait(30))
    assert job.state == "cancelled" and job.cancelled_in_motion
    ends = [e for e in _events(job.result.session) if e["type"] == "job_end"]
    assert ends and all(e["status"] == "cancelled" and "late_cancel" not in e for e in ends)
