"""The package's one-line error types, at the bottom of the import graph so that every layer can raise them.

``SceneError`` (bad scene input) and ``SfmError`` (SfM failed on a scene) are also importable from
:mod:`murre.scene` and :mod:`murre.sfm`, where they are documented for users.
"""
from __future__ import annotations

__all__ = ["SceneError", "SfmError"]


class SceneError(ValueError):
    """Bad scene input; the message is one line naming the file and the problem."""


class SfmError(SceneError):
    """SfM failed on this scene (one-line message)."""
