"""Shared test set-up.  Qt must never need a real display unless a test starts Xvfb itself,
and no test may write into the user's real config or data folders."""

import os
import tempfile

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")
os.environ.setdefault("KARDAN_TESTING", "1")
# sessions are recorded by default: keep the suite's recordings and settings out of $HOME
_tmp = tempfile.mkdtemp(prefix="kardan-tests-")
os.environ.setdefault("KARDAN_DATA_DIR", os.path.join(_tmp, "data"))
os.environ.setdefault("KARDAN_CONFIG_DIR", os.path.join(_tmp, "config"))

# property tests explore the same examples every run: a CI failure is reproducible, never luck
from hypothesis import settings  # noqa: E402

settings.register_profile("kardan", derandomize=True, deadline=None, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "kardan"))
