"""``plant.realtime.RealtimeRunner``: batched wake-ups at rest, prompt ticks while a reply is owed."""

from plant.device import SimulatedGimbal
from plant.realtime import BATCH_TICKS, WAKE_S, RealtimeRunner
from protocol.types import TICK_S
from protocol.uart import messages as m
from tests.support.wait import wait_until


class CountingDevice:
    """Records the ``n`` of every ``advance_ticks`` call; ``owed`` is its ``awaiting_reply()``."""

    def __init__(self, owed: bool = False) -> None:
        self.calls: list[int] = []
        self.owed = owed
        self.input_hook = None

    def advance_ticks(self, n: int) -> int:
        self.calls.append(n)
        return sum(self.calls)

    def awaiting_reply(self) -> bool:
        return self.owed


def test_at_rest_one_wake_up_runs_the_ticks_of_wake_s():
    dev = CountingDevice()
    runner = RealtimeRunner(dev, 1.0).start()
    try:
        assert wait_until(lambda: len(dev.calls) >= 6, timeout_s=10.0)
    finally:
        runner.stop()
    per_wake = round(WAKE_S / TICK_S)
    assert per_wake >= 2
    # one tick per wake-up (100 wake-ups a second) would be calls of 1; a loaded machine may
    # leave more due, never fewer
    assert min(dev.calls) >= per_wake, dev.calls


def test_ticks_per_wake_up_follow_speed_and_owed_replies():
    dev = CountingDevice()
    runner = RealtimeRunner(dev, 1.0)
    assert runner._wake_ticks() == round(WAKE_S / TICK_S)
    runner.speed = 0.25  # a tick every 40 ms of wall time: every tick on its own
    assert runner._wake_ticks() == 1
    runner.speed = 50.0  # catching up is bounded by the batch that keeps the lock shared
    assert runner._wake_ticks() == BATCH_TICKS
    dev.owed = True  # a command waits: every tick on time, so the reply is not held back
    runner.speed = 1.0
    assert runner._wake_ticks() == 1


def test_a_received_command_wakes_the_runner():
    dev = SimulatedGimbal(seed=3)
    pokes = []
    dev.input_hook = lambda: pokes.append(dev.awaiting_reply())
    dev.uart_write(b"$PI")
    assert pokes == []  # half a frame is nothing to answer yet
    dev.uart_write(b"NG*10\r\n")
    assert pokes == [True]
    runner = RealtimeRunner(dev, 1.0)
    assert dev.input_hook == runner.poke
    assert not runner._wake.is_set()
    dev.uart_write(m.Ping().encode())
    assert runner._wake.is_set()  # its next look at the clock is now, not at the next batch


def test_batched_pacing_produces_the_same_bytes_as_lock_step():
    paced = SimulatedGimbal(seed=5)
    paced.uart_write(m.Mode("JPOS").encode() + m.Setpoint("JPOS", (0.2, -0.1, 0.3)).encode())
    runner = RealtimeRunner(paced, 5.0).start()
    try:
        assert wait_until(lambda: paced.ticks >= 150, timeout_s=20.0)
    finally:
        runner.stop()
    assert not runner.running
    out = paced.uart_read()
    stepped = SimulatedGimbal(seed=5)
    stepped.uart_write(m.Mode("JPOS").encode() + m.Setpoint("JPOS", (0.2, -0.1, 0.3)).encode())
    stepped.advance_ticks(paced.ticks)
    assert b"$ACK,SP" in out and out.count(b"$T,") >= 50
    assert stepped.uart_read() == out  # same ticks, same telemetry, byte for byte
