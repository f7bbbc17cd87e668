"""``--signing-key FILE``: the MAVLink 2 signing key of the commands that open a link.

The file holds the 32-byte secret, raw or as 64 hex digits (``docs/mavlink.md``, Signing).
"""

from __future__ import annotations

from app.cli import CliError

SIGNING_HELP = ("MAVLink 2 signing key file (32 bytes, raw or 64 hex digits): sign every frame, "
                "accept only frames signed with it (mavlink: links only)")


def add_signing_arg(parser) -> None:
    parser.add_argument("--signing-key", metavar="FILE", default=None, help=SIGNING_HELP)


def _speaks_mavlink(link: str) -> bool:
    """The link's scheme speaks MAVLink (its target is checked where the link is opened)."""
    from app.core.links import SCHEMES

    scheme = SCHEMES.get(str(link).partition(":")[0].strip().lower())
    return scheme is not None and scheme.traits.mavlink_ids


def signing_key_of(args, *, link: str | None = None) -> bytes | None:
    """The key ``--signing-key`` names, or None; CliError for a bad file or a non-MAVLink link."""
    from protocol.mavlink.signing import load_signing_key

    path = getattr(args, "signing_key", None)
    if not path:
        return None
    link = link if link is not None else getattr(args, "link", None)
    if link is not None and not _speaks_mavlink(link):
        raise CliError(f"--signing-key is for mavlink: links, not {link!r}")
    try:
        return load_signing_key(path)
    except ValueError as exc:
        raise CliError(f"--signing-key {exc}") from None


def signing_kwargs(args, *, link: str | None = None) -> dict:
    """``{"signing_key": key}`` for ``open_client`` when ``--signing-key`` was given, else {}."""
    key = signing_key_of(args, link=link)
    return {} if key is None else {"signing_key": key}
