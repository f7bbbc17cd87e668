"""The window's status line as a declared interface, for panels that report to it."""

from __future__ import annotations

from typing import Protocol, runtime_checkable


@runtime_checkable
class MessageSink(Protocol):
    """A window with a status line (the main window is one)."""

    def show_message(self, text: str, error: bool = False) -> None: ...


def show_in_window(widget, text: str, *, error: bool = False) -> bool:
    """Show ``text`` in the status line of the window holding ``widget``.

    False when that window has none (a panel shown on its own, as in tests)."""
    window = widget.window()
    if isinstance(window, MessageSink):
        window.show_message(text, error=error)
        return True
    return False
