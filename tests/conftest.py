"""Test configuration: one hypothesis profile for developers and CI alike.

The profile is derandomized (the examples are a function of the test alone), so a run on a
laptop, ``.ci/run`` and ``pytest -n 2`` all draw the same examples and give the same verdict; no
``CI`` variable switches behaviour. Compiled kernels compile in the test process
(``PCBFOPT_KERNELS=compile``). To explore new examples on purpose, set
``PCBFOPT_EXPLORE=<n>`` (random examples, the failures hypothesis saves are replayed; the
backend tests also run n examples each, see tests/test_backends.py).
"""

from __future__ import annotations

import os

import matplotlib
from hypothesis import settings

# the compiled passes compile in the test process on first use (not in a background process
# while the numpy references run: the tests of the compiled passes need them compiled)
os.environ.setdefault("PCBFOPT_KERNELS", "compile")

matplotlib.use("Agg")

settings.register_profile("default", derandomize=True, deadline=None, print_blob=True)
settings.register_profile("explore", deadline=None, print_blob=True)
settings.load_profile(
    "default" if os.environ.get("PCBFOPT_EXPLORE", "0") in ("", "0") else "explore"
)
