"""Link commands: ``kardan ping | setpoint | stop | monitor`` (``gains`` is in gains_cmd).

Every command takes ``--link`` (default ``sim``: a fresh in-process simulated gimbal,
lock-step), ``--baud`` (default 921600) and ``--log-dir`` (where its session is recorded)
and opens its client with ``app.core.links.open_client``.  Angles are in degrees at this
edge unless ``--rad``.

Examples::

    kardan ping --link uart:/dev/pts/5
    kardan ping --link mavlink:udpout:127.0.0.1:14560   # + "gimbal: sysid 1 compid 154", "control: ..."
    kardan setpoint jpos 30 0 -20 --wait 2
    kardan monitor --link uart:/dev/ttyUSB0 --baud 115200 --duration 10
"""

from __future__ import annotations

import argparse
import math
import sys
import time

from app.cli import CliError
from app.cli.mav_args import add_signing_arg, signing_kwargs
from protocol.types import TICK_HZ

DEFAULT_LINK = "sim"
DEFAULT_BAUD = 921600


#: wait/sleep of the monitor (tests replace them with a simulated clock)
_monotonic = time.monotonic
_sleep = time.sleep
#: without a frame for this long the monitor calls the link silent
SILENT_AFTER_S = 1.0
#: the longest ``setpoint --wait`` (device time; on the lock-step sim it is simulated flat out)
MAX_WAIT_S = 3600.0


def _open_client(link: str, baud: int, **kwargs):
    """The one place this module gets a client (tests replace it)."""
    from app.core.links import open_client

    return open_client(link, baud=baud, **kwargs)


def parse_link_arg(text: str):
    """``--link`` as an ``app.core.links.Link`` (CliError naming the flag and the known links)."""
    from app.core.links import Link

    try:
        return Link.parse(text)
    except ValueError as exc:
        raise CliError(f"--link: {exc}") from None


def seconds_arg(value: float, flag: str, *, low: float = 0.0, high: float | None = None,
                low_open: bool = False) -> float:
    """A duration flag checked: finite, >= ``low`` (> if ``low_open``), <= ``high`` (CliError naming it)."""
    ok = math.isfinite(value) and (value > low if low_open else value >= low) and (high is None or value <= high)
    if not ok:
        bound = f"{'>' if low_open else '>='} {low:g}" + (f" and <= {high:g}" if high is not None else "")
        raise CliError(f"{flag} must be a number of seconds {bound}, got {value:g}")
    return value


def _pipe_safe(func):
    """Run a command; if stdout's reader went away (``| head``), stop quietly with exit 0."""

    def run(args) -> int:
        try:
            return func(args)
        except BrokenPipeError:
            import os

            # Python docs' recipe: point stdout at devnull so the exit flush does not fail again.
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            return 0

    run.__name__ = func.__name__
    run.__doc__ = func.__doc__
    return run


def _link_args(parser: argparse.ArgumentParser) -> None:
    from app.core.links import known_links

    parser.add_argument("--link", default=DEFAULT_LINK, help=f"{known_links()} (default {DEFAULT_LINK})")
    parser.add_argument("--baud", type=int, default=DEFAULT_BAUD, help="UART baud rate (default 921600)")
    parser.add_argument("--log-dir", default=None, metavar="DIR",
                        help="folder of the recorded session (default: the data dir, $KARDAN_DATA_DIR/sessions)")
    add_signing_arg(parser)


def register(sub) -> None:
    """Add ``ping``, ``setpoint``, ``stop`` and ``monitor``."""
    p = sub.add_parser("ping", help="check the link and show the device's firmware (on MAVLink also the "
                                    "gimbal's sysid/compid and who has control, without taking it)")
    _link_args(p)
    p.set_defaults(func=_pipe_safe(cmd_ping))

    p = sub.add_parser("setpoint", help="send a setpoint: MODE V1 V2 V3 (yaw, roll, pitch)")
    _link_args(p)
    p.add_argument("mode", help="jpos (deg) | jvel (deg/s) | att (deg) | rate (deg/s) | duty (permille)")
    p.add_argument("values", nargs=3, metavar="V", help="yaw roll pitch")
    p.add_argument("--rad", action="store_true", help="values are rad or rad/s instead of degrees")
    p.add_argument("--wait", type=float, default=0.0, metavar="S",
                   help="then follow the gimbal for S seconds of device time and print where it is")
    p.set_defaults(func=_pipe_safe(cmd_setpoint))

    p = sub.add_parser("stop", help="emergency stop: motors off, mode IDLE")
    _link_args(p)
    p.set_defaults(func=_pipe_safe(cmd_stop))

    p = sub.add_parser("monitor", help="live table of telemetry, link rate and error counters")
    _link_args(p)
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--refresh", type=float, default=0.5, metavar="S", help="redraw period (default 0.5 s)")
    p.set_defaults(func=_pipe_safe(cmd_monitor))


def _usage(parser: argparse.ArgumentParser) -> int:
    parser.print_help(sys.stderr)
    return 2


class _Client:
    """Open a client for a command and always close it."""

    def __init__(self, args, *, take_control: bool = True) -> None:
        self.args = args
        self.take_control = take_control

    def __enter__(self):
        link = parse_link_arg(self.args.link)
        kwargs = signing_kwargs(self.args)
        if self.args.log_dir is not None:  # every parser built with _link_args has it
            kwargs["log_dir"] = self.args.log_dir
        if not self.take_control and link.traits.mavlink_ids:
            # a command that only looks must not take gimbal-manager control from whoever has it
            kwargs["take_control"] = False
        self.client = _open_client(self.args.link, self.args.baud, **kwargs)
        return self.client

    def __exit__(self, *exc) -> None:
        try:
            self.client.close()
        except Exception:  # closing a dead link must not hide the real error
            pass


# -- argument parsing ---------------------------------------------------------------------------
def _number(text: str, what: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise CliError(f"{what} {text!r} is not a number") from None
    if not math.isfinite(value):
        raise CliError(f"{what} {text!r} is not a finite number")
    return value


def setpoint_si(mode: str, values, *, rad: bool) -> tuple[str, tuple[float, float, float]]:
    """Mode name and SI values from the command line (degrees unless ``rad``; DUTY permille)."""
    from protocol.types import SETPOINT_MODES

    mode = mode.upper()
    if mode not in SETPOINT_MODES:
        raise CliError(f"unknown setpoint mode {mode.lower()!r}: one of {', '.join(m.lower() for m in SETPOINT_MODES)}")
    nums = tuple(_number(v, "value") for v in values)
    if mode == "DUTY":
        if any(abs(v) > 1000 for v in nums):
            raise CliError("duty values are permille of full voltage: -1000..1000")
        return mode, nums
    if not rad:
        nums = tuple(math.radians(v) for v in nums)
    return mode, nums


# -- commands ------------------------------------------------------------------------------
def gimbal_ids_text(info) -> str | None:
    """``sysid 1 compid 154`` when the device has MAVLink ids, else None (UART)."""
    if info is None or info.system_id is None or info.component_id is None:
        return None
    return f"sysid {info.system_id} compid {info.component_id}"


def cmd_ping(args) -> int:
    with _Client(args, take_control=False) as client:
        t0 = time.perf_counter()
        info = client.ping()
        dt_ms = (time.perf_counter() - t0) * 1000.0
        control = client.control_text()
    print(f"{args.link}: protocol {info.protocol_version}, firmware {info.firmware_id} ({dt_ms:.1f} ms)")
    ids = gimbal_ids_text(info)
    if ids is not None:
        print(f"gimbal: {ids}")
    if control is not None:
        print(f"control: {control}")
    return 0


def cmd_setpoint(args) -> int:
    mode, values = setpoint_si(args.mode, args.values, rad=args.rad)
    seconds_arg(args.wait, "--wait", high=MAX_WAIT_S)
    unit = "permille" if mode == "DUTY" else ("rad" if args.rad else "deg") + ("/s" if mode in ("JVEL", "RATE")
                                                                                 else "")
    shown = values if mode == "DUTY" or args.rad else tuple(math.degrees(v) for v in values)
    last = {}
    with _Client(args) as client:
        client.add_listener(lambda e, p: last.__setitem__(e, p) if e == "telemetry" else None)
        client.set_setpoint(mode, values)
        print(f"{mode} setpoint yaw {shown[0]:g} roll {shown[1]:g} pitch {shown[2]:g} {unit}: accepted",
              flush=True)
        if args.wait > 0:
            start = client.last_tick
            reached = client.wait_ticks(round(args.wait * TICK_HZ), timeout_s=args.wait + 5.0)
            sample = last.get("telemetry")
            if sample is None or (start is not None and sample.tick <= start):
                print(f"tick {reached}: no telemetry from the gimbal during the wait")
            else:
                print(f"{_pose_text(sample)} (after {args.wait:g} s)")
        else:
            sample = last.get("telemetry")
            if sample is not None:
                print(f"{_pose_text(sample)} (when accepted; --wait S shows where it went)")
    return 0


def _pose_text(sample) -> str:
    th = [math.degrees(v) for v in sample.theta_rad]
    at = [math.degrees(v) for v in sample.attitude_rad]
    return (f"tick {sample.tick}: joints {th[0]:.2f} {th[1]:.2f} {th[2]:.2f} deg, "
            f"camera attitude {at[0]:.2f} {at[1]:.2f} {at[2]:.2f} deg")


def cmd_stop(args) -> int:
    with _Client(args) as client:
        client.stop()
    print("stopped: motors off, mode IDLE")
    return 0


# -- monitor -------------------------------------------------------------------------------
class MonitorState:
    """What the monitor shows, filled by the client's listener (reader thread).

    ``clock`` stamps every frame heard (``last_frame_s``), which tells a silent link.
    """

    def __init__(self, clock=time.monotonic) -> None:
        self.clock = clock
        self.telemetry = None
        self.reference = None
        self.status = None
        self.frames = 0
        self.bad = 0
        self.lost: str | None = None
        self.gimbal: str | None = None   # "sysid 1 compid 154" (MAVLink)
        self.control: str | None = None  # who has gimbal-manager control (MAVLink), live
        self.last_frame_s = clock()      # since the monitor started, until a first frame
        self.silent_s: float | None = None  # how long it has been silent, when it is
        self.longest_silence_s = 0.0

    def __call__(self, event: str, payload) -> None:
        if event in ("telemetry", "reference", "status"):
            setattr(self, event, payload)
            self.frames += 1
            self.last_frame_s = self.clock()
        elif event == "bad_frame":
            self.bad += 1
        elif event == "link_lost":
            self.lost = payload
        elif event == "control":
            self.control = str(payload)

    def check_silence(self, now_s: float) -> float | None:
        """Seconds without a frame when that is more than ``SILENT_AFTER_S``, else None."""
        quiet_s = now_s - self.last_frame_s
        self.silent_s = quiet_s if quiet_s > SILENT_AFTER_S else None
        if self.silent_s is not None:
            self.longest_silence_s = max(self.longest_silence_s, quiet_s)
        return self.silent_s


def render_monitor(state: MonitorState, *, link: str, frame_rate_hz: float, stats: dict,
                   rx_bytes_s: float | None = None, baud: int = DEFAULT_BAUD) -> str:
    """The monitor table as text (degrees at this edge).

    ``rx_bytes_s`` is shown against the link budget of ``baud`` (8N1: baud / 10 bytes/s).
    """
    lines = []
    st = state.status
    t = state.telemetry
    head = f"link {link}  tick {t.tick if t else '-'}  {frame_rate_hz:6.1f} frames/s"
    if rx_bytes_s is not None:
        budget = baud / 10.0
        head += f"  rx {rx_bytes_s / 1000:.1f} of {budget / 1000:.1f} kB/s ({100 * rx_bytes_s / budget:.0f} %)"
    if st is not None:
        head += f"  mode {st.mode}  motors {'on' if st.motors_on else 'off'}  vbat {st.vbat_v:.2f} V"
    lines.append(head)
    dev = f"device rx_bad {st.rx_bad} tx_drop {st.tx_drop}" if st is not None else "device rx_bad - tx_drop -"
    lines.append(f"host rx_bad {stats.get('rx_bad', 0)}  retries {stats.get('retries', 0)}  "
                 f"timeouts {stats.get('timeouts', 0)}  {dev}")
    lines.append(f"{'axis':<6}{'theta':>9}{'theta_r':>9}{'omega':>9}{'omega_r':>9}{'gyro':>9}{'att':>9}"
                 f"{'motor':>8}")
    lines.append(f"{'':<6}{'deg':>9}{'deg':>9}{'deg/s':>9}{'deg/s':>9}{'deg/s':>9}{'deg':>9}{'‰':>8}")
    r = state.reference
    for i, axis in enumerate(("YAW", "ROLL", "PITCH")):
        if t is None:
            lines.append(f"{axis:<6}" + f"{'-':>9}" * 6 + f"{'-':>8}")
            continue
        ref_th = f"{math.degrees(r.theta_ref_rad[i]):9.2f}" if r else f"{'-':>9}"
        ref_om = f"{math.degrees(r.omega_ref_rad_s[i]):9.2f}" if r else f"{'-':>9}"
        lines.append(f"{axis:<6}{math.degrees(t.theta_rad[i]):9.2f}{ref_th}{math.degrees(t.omega_rad_s[i]):9.2f}"
                     f"{ref_om}{math.degrees(t.gyro_rad_s[i]):9.2f}{math.degrees(t.attitude_rad[i]):9.2f}"
                     f"{t.motor_permille[i]:8.0f}")
    if state.gimbal is not None or state.control is not None:
        parts = ([f"gimbal {state.gimbal}"] if state.gimbal is not None else []) + (
            [f"control: {state.control}"] if state.control is not None else [])
        lines.append("  ".join(parts))
    if state.silent_s is not None:
        lines.append(f"LINK SILENT: no telemetry for {state.silent_s:.1f} s")
    if state.lost:
        lines.append(f"LINK LOST: {state.lost}")
    return "\n".join(lines)


def cmd_monitor(args) -> int:
    """The live table; exit 1 at the end if the link fell silent (no frame for over 1 s) meanwhile."""
    seconds_arg(args.refresh, "--refresh", low=0.0, low_open=True, high=60.0)
    if args.duration is not None:
        seconds_arg(args.duration, "--duration")
    tty = sys.stdout.isatty()
    state = MonitorState(clock=_monotonic)
    with _Client(args, take_control=False) as client:
        client.add_listener(state)
        state.gimbal = gimbal_ids_text(client.device_info)
        # the client heard the holder while it connected, before this listener; newer changes
        # arrive as control events
        state.control = client.control_text()
        t_start = state.last_frame_s = _monotonic()
        t_prev, frames_prev = t_start, 0
        bytes_prev = client.stats().get("rx_bytes", 0)
        try:
            while True:
                if client.lockstep:
                    # The lock-step simulator runs only when asked: grant one refresh of ticks,
                    # then sleep the rest of it, so the monitor shows it in real time.
                    client.wait_ticks(max(1, round(args.refresh * TICK_HZ)))
                    remaining = args.refresh - (_monotonic() - t_prev)
                    if remaining > 0:
                        _sleep(remaining)
                else:
                    _sleep(args.refresh)
                now = _monotonic()
                dt_s = max(now - t_prev, 1e-9)
                rate = (state.frames - frames_prev) / dt_s
                t_prev, frames_prev = now, state.frames
                state.check_silence(now)
                stats = client.stats()
                rx_bytes_s = None
                if "rx_bytes" in stats:
                    rx_bytes_s = (stats["rx_bytes"] - bytes_prev) / dt_s
                    bytes_prev = stats["rx_bytes"]
                text = render_monitor(state, link=args.link, frame_rate_hz=rate, stats=stats,
                                      rx_bytes_s=rx_bytes_s, baud=args.baud)
                if tty:
                    sys.stdout.write("\x1b[H\x1b[2J" + text + "\n")
                else:
                    sys.stdout.write(text + "\n\n")
                sys.stdout.flush()
                if state.lost:
                    raise CliError(f"link lost: {state.lost}")
                if args.duration is not None and now - t_start >= args.duration:
                    break
        except KeyboardInterrupt:
            print()  # leave the table intact and the prompt on a fresh line
    if state.longest_silence_s > 0:
        raise CliError(f"link {args.link} was silent: no telemetry for {state.longest_silence_s:.1f} s",
                       code=1)
    return 0
