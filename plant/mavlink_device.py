"""The simulated gimbal as a standard MAVLink 2 gimbal (gimbal device and gimbal manager).

The server lives in :mod:`plant.mavgimbal`; this module keeps the names the CLI, tests
and docs use (``MavlinkGimbalServer``, ``DeviceAdapter``, :func:`serve`) and is the
stand-alone entry point ``python -m plant.mavlink_device CONN``.
"""

from __future__ import annotations

from plant.mavgimbal import DeviceAdapter, MavlinkGimbalServer
from protocol.errors import LinkError
from protocol.mavlink import codec

__all__ = ["DeviceAdapter", "MavlinkGimbalServer", "open_to_network_warning", "serve"]

_LOOPBACK_HOSTS = ("127.", "localhost", "::1")


def open_to_network_warning(conn_str: str, signing_key: bytes | None) -> str | None:
    """The warning for a gimbal listening beyond this machine without a signing key, or None."""
    scheme, _, rest = conn_str.strip().partition(":")
    if signing_key is not None or scheme.lower() not in ("udpin", "tcpin", "udp"):
        return None
    host = rest.rpartition(":")[0]
    if host.startswith(_LOOPBACK_HOSTS):
        return None
    return (f"warning: {conn_str} listens on the network without --signing-key: anyone who can reach "
            f"it can steer the gimbal and change its gains (docs/mavlink.md, Signing)")


def serve(device, conn_str: str, *, system_id: int = 1, component_id: int = codec.MAV_COMP_ID_GIMBAL,
          signing_key: bytes | None = None) -> MavlinkGimbalServer:
    """Start a server for ``device`` on ``conn_str`` (the one call ``kardan sim --mavlink`` needs).

    Raises
    ------
    LinkError
        The connection string cannot be opened (port in use, no such device).
    """
    return MavlinkGimbalServer(device, conn_str, system_id=system_id, component_id=component_id,
                               signing_key=signing_key).start()


def main(argv: list[str] | None = None) -> int:
    """``python -m plant.mavlink_device CONN``: a simulated gimbal in real time on one MAVLink link."""
    import argparse
    import signal
    import sys
    import time

    from protocol.mavlink.signing import load_signing_key

    ap = argparse.ArgumentParser(prog="python -m plant.mavlink_device", description=main.__doc__)
    ap.add_argument("conn", help="pymavlink connection string, e.g. udpin:127.0.0.1:14560 or udpout:127.0.0.1:14550")
    ap.add_argument("--system-id", type=int, default=1)
    ap.add_argument("--component-id", type=int, default=codec.MAV_COMP_ID_GIMBAL)
    ap.add_argument("--speed", type=float, default=1.0, help="device seconds per wall-clock second")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing key (32 bytes, raw or hex)")
    args = ap.parse_args(argv)
    from plant.device import SimulatedGimbal
    from plant.realtime import RealtimeRunner

    try:
        key = load_signing_key(args.signing_key) if args.signing_key else None
        device = SimulatedGimbal(seed=args.seed)
        server = serve(device, args.conn, system_id=args.system_id, component_id=args.component_id,
                       signing_key=key)
        runner = RealtimeRunner(device, speed=args.speed).start()
    except (LinkError, OSError, ValueError) as exc:
        print(f"mavlink_device: error: {exc}", file=sys.stderr)
        return 2
    warning = open_to_network_warning(args.conn, key)
    if warning:
        print(f"mavlink_device: {warning}", file=sys.stderr)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    print(f"MAVLink gimbal {args.system_id}/{args.component_id} on {args.conn}", flush=True)
    try:
        while not stop and runner.running:
            time.sleep(0.1)
    except KeyboardInterrupt:
        pass
    runner.stop()
    server.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
