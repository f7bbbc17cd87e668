"""Where the repository's files are, for tests that read assets or start scripts."""

from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
