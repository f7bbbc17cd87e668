"""``replay:<session file>``: a recorded session played back as a read-only client."""

from __future__ import annotations


def open_link(link, *, speed: float | None = None, baud=None, seed=None, params_path=None, **kw):
    """``app.core.replay.open_replay_client`` on ``link.target`` at ``speed`` (default 1.0: real time)."""
    from app.core.replay import open_replay_client

    return open_replay_client(link.target, speed=1.0 if speed is None else speed, **kw)


def check_target(target: str) -> None:
    """Nothing to check before opening: the opener names what is wrong."""


def recording_meta(link, **options) -> dict:
    """No extra session metadata."""
    return {}
