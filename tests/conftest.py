"""Test configuration: one hypothesis profile for developers and CI alike.

The profile is derandomized (the examples are a function of the test alone), so a run on a
laptop, ``.ci/run`` and ``pytest -n 2`` all draw the same examples and give the same verdict; no
``CI`` variable switches behaviour. To explore new examples on purpose, set
``PCBFOPT_EXPLORE=<n>`` (random examples, the failures hypothesis saves are replayed; the
backend tests also run n examples each, see tests/test_backends.py).
"""

from __future__ import annotations

import os

import matplotlib
from hypothesis import settings

matplotlib.use("Agg")

settings.register_profile("default", derandomize=True, deadline=None, print_blob=True)
settings.register_profile("explore", deadline=None, print_blob=True)
settings.load_profile(
    "default" if os.environ.get("PCBFOPT_EXPLORE", "0") in ("", "0") else "explore"
)
