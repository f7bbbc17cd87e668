"""Kardan application: CLI (``app.cli``), GUI-free core (``app.core``) and the Qt GUI (``app.qt``)."""

__version__ = "0.1.0"
