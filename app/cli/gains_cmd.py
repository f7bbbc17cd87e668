"""``kardan gains``: read, set, save, load or reset the device's PID gains.

Examples::

    kardan gains get --json
    kardan gains get --toml > mine.toml            # a gain-set file (the window's Save set... format)
    kardan gains set vel pitch + 0.8 0.05 0
    kardan gains apply assets/gains/seed-hardware.toml [--save]

The link options and the client helper are the link commands' (``app.cli.link_cmd``).
"""

from __future__ import annotations

import json

from app.cli import CliError
from app.cli.link_cmd import _Client, _link_args, _number, _pipe_safe, _usage


def register(sub) -> None:
    """Add ``gains get | set | save | load | defaults``."""
    gains = sub.add_parser("gains", help="read, set, save, load or reset the PID gains")
    gsub = gains.add_subparsers(dest="gains_command", metavar="ACTION")
    g = gsub.add_parser("get", help="print all 12 gain sets")
    _link_args(g)
    fmt = g.add_mutually_exclusive_group()
    fmt.add_argument("--json", action="store_true", help="print JSON instead of a table")
    fmt.add_argument("--toml", action="store_true",
                     help="print a gain-set file (the format of `gains apply` and the window's Save set...)")
    g.set_defaults(func=_pipe_safe(cmd_gains_get))
    g = gsub.add_parser("apply", help="write a gain-set file to the device (RAM), each key read back; "
                                      "--save also stores it")
    _link_args(g)
    g.add_argument("file", help="gain-set TOML, e.g. assets/gains/seed-hardware.toml")
    g.add_argument("--save", action="store_true", help="then store the gains in non-volatile memory ($SAVE)")
    g.set_defaults(func=_pipe_safe(cmd_gains_apply))
    g = gsub.add_parser("set", help="set one PID: LOOP AXIS DIR K TI TD (Ti, Td in s; Ti 0 = no integral)")
    _link_args(g)
    g.add_argument("loop", help="pos | vel")
    g.add_argument("axis", help="yaw | roll | pitch")
    g.add_argument("direction", metavar="dir", help="p | n (or + | -)")
    g.add_argument("K")
    g.add_argument("Ti")
    g.add_argument("Td")
    g.set_defaults(func=_pipe_safe(cmd_gains_set))
    for action, text in (("save", "store the gains in the device's non-volatile memory"),
                         ("load", "restore the stored gains"), ("defaults", "restore the factory gains")):
        g = gsub.add_parser(action, help=text)
        _link_args(g)
        g.set_defaults(func=_pipe_safe(cmd_gains_flash), action=action)
    gains.set_defaults(func=lambda args: _usage(gains))



def parse_gain_key(loop: str, axis: str, direction: str):
    """``pos pitch +`` -> ``GainKey('POS', 'PITCH', 'P')`` (case-insensitive)."""
    from protocol.types import GainKey

    try:
        return GainKey.parse(f"{loop}.{axis}.{direction}")
    except ValueError:
        raise CliError(f"bad gain key {loop} {axis} {direction}: LOOP pos|vel, AXIS yaw|roll|pitch, "
                       "DIR p|n|+|-") from None


def cmd_gains_get(args) -> int:
    with _Client(args) as client:
        gains = client.get_all_gains()
    if args.toml:
        from app.core.gains import gain_set_toml

        print(gain_set_toml(gains, {"name": "device", "source": f"read from {args.link}"}), end="")
        return 0
    if args.json:
        print(json.dumps({str(k): {"K": g.K, "Ti_s": g.Ti_s, "Td_s": g.Td_s} for k, g in gains.items()}, indent=2))
        return 0
    print(f"{'loop':<5}{'axis':<7}{'dir':<5}{'K':>12}{'Ti [s]':>12}{'Td [s]':>12}")
    for key, g in gains.items():
        print(f"{key.loop:<5}{key.axis:<7}{key.direction:<5}{g.K:>12.6g}{g.Ti_s:>12.6g}{g.Td_s:>12.6g}")
    return 0


def cmd_gains_set(args) -> int:
    from protocol.types import Gain

    key = parse_gain_key(args.loop, args.axis, args.direction)
    gain = Gain(_number(args.K, "K"), _number(args.Ti, "Ti"), _number(args.Td, "Td"))
    try:
        gain.check()
    except ValueError as exc:
        raise CliError(f"gain {key}: {exc}; nothing sent") from None
    with _Client(args) as client:
        client.set_gain(key, gain)
        back = client.get_gain(key)
    print(f"{key}: K={back.K:g} Ti={back.Ti_s:g} s Td={back.Td_s:g} s")
    return 0


def cmd_gains_flash(args) -> int:
    with _Client(args) as client:
        {"save": client.save_gains, "load": client.load_gains, "defaults": client.default_gains}[args.action]()
    print(f"gains {args.action}: done")
    return 0


def cmd_gains_apply(args) -> int:
    from app.core.gains import apply_and_confirm, load_gain_set

    try:
        gains = load_gain_set(args.file)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    with _Client(args) as client:
        try:
            back = apply_and_confirm(client, gains)
        except ValueError as exc:
            raise CliError(f"{args.file}: {exc}") from None
        if args.save:
            client.save_gains()
    print(f"{args.file}: {len(back)} gain sets written and read back" + ("; saved to flash" if args.save else
                                                                          " (RAM; `kardan gains save` keeps them)"))
    return 0
