"""Inputs found by fuzzing (issue 13): none may stop the device; floods must not starve telemetry."""

import pytest

from plant.device import RX_QUEUE_FRAMES, SimulatedGimbal
from protocol.types import GAIN_MIN_NONZERO, Gain, GainKey
from protocol.uart.codec import encode_frame
from protocol.uart.framing import FrameDecoder


def replies(dev, ticks=1):
    dev.advance_ticks(ticks)
    frames = FrameDecoder().feed(dev.uart_read())
    return [(f.type, f.fields) for f in frames if f.type not in ("T", "R", "S", "TRUTH")]


def telemetry_ticks(data: bytes) -> list[int]:
    return [int(f.fields[0]) for f in FrameDecoder().feed(data) if f.type == "T"]


def test_a_tiny_gain_is_range_and_cannot_kill_the_read_back():
    dev = SimulatedGimbal(seed=1)
    dev.uart_write(encode_frame("GAIN", ("VEL", "PITCH", "P", "0.08", "0.000000000000000001", "0")))
    assert replies(dev) == [("NAK", ("GAIN", "RANGE"))]
    dev.uart_write(encode_frame("GAIN", ("VEL", "PITCH", "P", "0.08", "0.0000009", "0")))
    assert replies(dev) == [("NAK", ("GAIN", "RANGE"))]  # below the smallest non-zero 0.000001
    dev.uart_write(encode_frame("GAIN", ("VEL", "PITCH", "P", "0.000001", "0.000001", "0.000001")))
    dev.uart_write(encode_frame("GAIN?", ("VEL", "PITCH", "P")))
    (ack, (kind, fields)) = replies(dev, 2)
    assert ack == ("ACK", ("GAIN",)) and kind == "GAIN"
    assert [float(x) for x in fields[3:]] == [GAIN_MIN_NONZERO] * 3
    assert all(len(x) <= 24 for x in fields)
    before = dev.firmware.tick_count
    assert telemetry_ticks(dev.uart_read()) == [] and dev.advance_ticks(10) == before + 10


def test_the_python_api_refuses_a_tiny_gain_too():
    dev = SimulatedGimbal(seed=1)
    with pytest.raises(Exception) as exc:
        dev.firmware.set_gain(GainKey("VEL", "PITCH", "P"), Gain(0.08, 1e-20, 0.0))
    assert getattr(exc.value, "code", None) == "RANGE"
    with pytest.raises(ValueError, match="smallest non-zero"):
        Gain(1e-7, 0.0).check()


def test_an_exception_in_a_handler_is_a_nak_and_the_loop_goes_on(monkeypatch):
    dev = SimulatedGimbal(seed=1)

    def broken(axis):
        raise RuntimeError("bug")

    monkeypatch.setattr(dev.firmware, "get_limits", broken)
    dev.uart_write(encode_frame("LIM?", ("ROLL",)) + encode_frame("PING"))
    assert replies(dev, 2) == [("NAK", ("LIM?", "UNSUPPORTED")), ("PONG", ("1", "kardan-sim-1.0"))]
    assert dev.uart.errors == 1
    dev.advance_ticks(4)
    assert len(telemetry_ticks(dev.uart_read())) == 2  # telemetry goes on (50 Hz)


def test_a_failed_save_is_a_nak_and_the_device_lives_on(tmp_path):
    folder = tmp_path / "flash"
    folder.mkdir()
    dev = SimulatedGimbal(seed=1, nv_path=folder / "nv.json")
    folder.rmdir()  # the flash went away after power-up
    dev.uart_write(encode_frame("SAVE") + encode_frame("PING"))
    assert replies(dev, 2) == [("NAK", ("SAVE", "UNSUPPORTED")), ("PONG", ("1", "kardan-sim-1.0"))]
    with pytest.raises(Exception) as exc:
        dev.firmware.save_gains()
    assert exc.value.code == "UNSUPPORTED" and "nv.json" in exc.value.detail


def test_an_nv_file_in_a_missing_directory_is_refused_at_power_up(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        SimulatedGimbal(seed=1, nv_path=tmp_path / "missing" / "nv.json")


def test_sim_base_stop_needs_a_valid_frequency_on_both_sides():
    # one grammar: $SIM,BASE,PITCH,0,0 is RANGE (clarification 8: 0 < hz <= 10, also for amp 0)
    dev = SimulatedGimbal(seed=1)
    dev.uart_write(encode_frame("SIM", ("BASE", "PITCH", "0", "0")))
    dev.uart_write(encode_frame("SIM", ("BASE", "PITCH", "0", "1")))
    assert replies(dev, 2) == [("NAK", ("SIM", "RANGE")), ("ACK", ("SIM",))]


def test_trate_minus_zero_is_range():
    dev = SimulatedGimbal(seed=1)
    dev.uart_write(encode_frame("TRATE", ("-0",)))
    assert replies(dev) == [("NAK", ("TRATE", "RANGE"))]
    dev.advance_ticks(10)
    assert len(telemetry_ticks(dev.uart_read())) == 5  # still 50 Hz


@pytest.mark.parametrize("baud", [921600, 115200])
def test_a_command_flood_does_not_starve_telemetry_and_stop_jumps_the_queue(baud):
    dev = SimulatedGimbal(seed=1, baud=baud)
    dev.uart_write(encode_frame("SP", ("DUTY", "300", "0", "0")))
    dev.advance_ticks(2)
    dev.uart_read()
    dev.uart_write(encode_frame("PING") * 100_000 + encode_frame("STOP"))
    dev.advance_ticks(1)
    assert dev.firmware.mode == "IDLE" and list(dev.sim.duty_permille) == [0, 0, 0]
    first = FrameDecoder().feed(dev.uart_read())
    assert ("ACK", ("STOP",)) in [(f.type, f.fields) for f in first]  # answered in that very tick
    dev.advance_ticks(199)
    frames = FrameDecoder().feed(dev.uart_read())
    assert sum(f.type == "T" for f in frames) >= 50  # at least half of 50 Hz over 2 s
    pongs = sum(f.type == "PONG" for f in first + frames)
    assert pongs == RX_QUEUE_FRAMES  # what the receive queue held is answered, the rest dropped and counted
    assert dev.rx_overflow == 100_000 - RX_QUEUE_FRAMES
    assert dev.firmware.rx_bad == dev.rx_overflow
