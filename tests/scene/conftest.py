"""Hypothesis settings for the scene tests: no example database on disk, no deadline."""

from __future__ import annotations

from hypothesis import settings

settings.register_profile("cadp_scene", database=None, deadline=None, max_examples=60)
settings.load_profile("cadp_scene")
