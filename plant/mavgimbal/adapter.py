"""What the MAVLink server needs from a simulated gimbal, behind one small class."""

from __future__ import annotations

from collections.abc import Callable

from protocol.types import AXES, ReferenceSample, StatusSample, TelemetrySample, TruthSample


class DeviceAdapter:
    """The few things the server needs from a :class:`plant.device.SimulatedGimbal`.

    The server talks only to this, so binding another device (or a test double) means
    overriding these methods, not touching the protocol logic.  All of them are called on
    the device thread inside its tick hook (the device lock is held).
    """

    def __init__(self, device) -> None:
        self.device = device
        self.fw = device.firmware

    # time and hooks
    def tick(self) -> int:
        return int(self.fw.tick_count)

    def add_tick_hook(self, hook: Callable) -> None:
        self.device.add_tick_hook(hook)  # "after": telemetry of the tick just run

    def remove_tick_hook(self, hook: Callable) -> None:
        self.device.remove_tick_hook(hook)

    def add_pending_input(self, pending: Callable[[], bool]) -> None:
        """``pending()`` says a command waits: the pacing thread then runs every tick on time."""
        lst = getattr(self.device, "pending_input", None)
        if lst is not None:
            lst.append(pending)

    def remove_pending_input(self, pending: Callable[[], bool]) -> None:
        lst = getattr(self.device, "pending_input", None)
        if lst is not None and pending in lst:
            lst.remove(pending)

    def poke(self) -> None:
        """A command arrived (any thread): wake the pacing thread (the device's ``input_hook``)."""
        hook = getattr(self.device, "input_hook", None)
        if hook is not None:
            hook()

    # commands (raise CommandRejected)
    def set_setpoint(self, mode: str, values) -> None:
        self.fw.set_setpoint(mode, tuple(float(v) for v in values))

    def stop(self) -> None:
        self.fw.stop()

    def get_gain(self, key):
        return self.fw.get_gain(key)

    def set_gain(self, key, gain) -> None:
        self.fw.set_gain(key, gain)

    def save(self) -> None:
        self.fw.save_gains()

    def load(self) -> None:
        self.fw.load_gains()

    def defaults(self) -> None:
        self.fw.default_gains()

    def calibrate(self, on_done: Callable[[], None]) -> None:
        self.fw.calibrate(on_done)

    # state
    def mode(self) -> str:
        return str(self.fw.mode)

    def telemetry(self) -> TelemetrySample:
        """The firmware's own view of this tick (estimates, not the simulator's truth)."""
        fw = self.fw
        return TelemetrySample(fw.tick_count, fw.joint_angles_rad, fw.joint_rates_rad_s, fw.gyro_rad_s,
                               fw.attitude_rad, tuple(float(d) for d in fw.motor_permille))

    def reference(self) -> ReferenceSample:
        th, om = self.fw.references
        return ReferenceSample(self.fw.tick_count, tuple(th), tuple(om))

    def status(self) -> StatusSample:
        fw = self.fw
        return StatusSample(fw.tick_count, fw.mode, fw.motors_on, fw.vbat_mv / 1000.0, fw.rx_bad & 0xFFFFFFFF,
                            fw.tx_drop & 0xFFFFFFFF)

    def truth(self) -> TruthSample | None:
        """The simulator's true state of this tick (None while the device's truth is switched off)."""
        if not self.device.truth_enabled:
            return None
        sim = self.device.sim
        camera, base = sim.true_attitudes_rad()
        return TruthSample(self.fw.tick_count, tuple(sim.theta_rad.tolist()), tuple(sim.omega_rad_s.tolist()),
                           tuple(camera), tuple(base))

    def joint_limits_rad(self) -> dict[str, tuple[float, float]]:
        return {axis: tuple(lim) for axis, lim in zip(AXES, self.fw.limits_rad, strict=True)}

    def firmware_id(self) -> str:
        return str(self.fw.firmware_id)
