"""Test-suite settings shared by every test module.

Hypothesis runs derandomized (a fixed seed per test) with no deadline: the
suite is reproducible run to run, and a slow shared CI machine cannot turn a
timing hiccup into a failure. ``HYPOTHESIS_PROFILE=explore`` draws fresh
examples for local bug hunting.
"""
from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

settings.register_profile("ci", derandomize=True, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("explore", deadline=None, max_examples=500)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
