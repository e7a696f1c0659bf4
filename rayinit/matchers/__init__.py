"""Matchers of two images' local features, one module each, loaded by name (``load``), combined with any
extractor whose features they read (``rayinit.extractors``); a new matcher is one new module here.

Every module defines ``PACKAGES`` and ``weights(conf)`` as the extractors do (a matcher's weights may
depend on the features it matches, ``conf["features"]``) and ``Matcher(conf)``, whose ``__call__(f0,
f1)`` takes two extractors' outputs and returns the matches (M, 2) as rows of ``f0``'s and ``f1``'s
keypoints (uint32).
"""

from __future__ import annotations

from types import ModuleType

from rayinit.extractors import plugin

NAMES = ("lighterglue", "lightglue", "mnn")


def module(name: str) -> ModuleType:
    """The module of the matcher ``name`` (ValueError naming the choices for an unknown one)."""
    return plugin(__name__, NAMES, "matcher", name)


def load(conf: dict):
    """The matcher of ``conf["name"]`` built with ``conf``."""
    return module(conf["name"]).Matcher(conf)
