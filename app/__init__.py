"""Kardan application: CLI (``app.cli``), GUI-free core (``app.core``) and the Qt GUI (``app.qt``)."""

#: the one version number: pyproject.toml reads it (``dynamic = ["version"]``), ``kardan --version``
#: prints it and every recorded session stores it
__version__ = "0.1.0"
