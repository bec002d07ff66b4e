"""Shared pytest configuration: hypothesis profiles and import paths.

Profiles: ``ci`` (60 examples, no deadline, derandomized: every machine draws the same examples,
so a failure in CI reproduces anywhere and a pass does not depend on the luck of the draw) and
``dev`` (20 examples, random: a new search on every run, for finding new failing inputs), chosen
by the ``HYPOTHESIS_PROFILE`` environment variable (default ``ci``).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from hypothesis import HealthCheck, settings

# tests/ on sys.path so that `reference` and `strategies` import the same way under any
# pytest import mode.
_TESTS = str(Path(__file__).resolve().parent)
if _TESTS not in sys.path:
    sys.path.insert(0, _TESTS)

_common = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("ci", max_examples=60, derandomize=True, **_common)
settings.register_profile("dev", max_examples=20, **_common)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
