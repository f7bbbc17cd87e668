"""Shared test set-up.  Qt must never need a real display unless a test starts Xvfb itself."""

import os

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
os.environ.setdefault("KARDAN_TESTING", "1")
