"""Test configuration: under CI (``CI`` set) hypothesis runs derandomized, so a CI verdict is
reproducible; locally it explores new examples each run (and replays its saved failures)."""

from __future__ import annotations

import os

import matplotlib
from hypothesis import settings

matplotlib.use("Agg")

settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
settings.register_profile("dev", deadline=None)
settings.load_profile("ci" if os.environ.get("CI") else "dev")
