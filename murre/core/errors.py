"""The package's one-line error types, at the bottom of the import graph so that every layer can raise them.

Every entry point (``scripts/*.py``, through :func:`murre.core.signals.cli`'s callers) turns a
:class:`UsageError` into its one-line message and exit status 2: the input or the usage is wrong, and the
message says which file or option and what is wrong with it.  The kinds stand beside each other::

    UsageError                 bad input or usage (the base)
    +-- SceneError             a scene folder, its images or its COLMAP model
    |   +-- SfmError           SfM failed on this scene
    +-- ConfigError            a configuration key or value
    +-- OutputError            an output cannot be written (disk full, read-only, permissions)
    +-- CheckpointError        a model checkpoint is missing, truncated or incompatible

Anything else (``RuntimeError``, a library's own error) is a defect and keeps its traceback.
"""
from __future__ import annotations

__all__ = ["UsageError", "SceneError", "SfmError", "ConfigError", "OutputError", "CheckpointError"]


class UsageError(ValueError):
    """Bad input or usage; the message is one line naming the file or option and the problem."""


class SceneError(UsageError):
    """Bad scene input: a scene folder, its images or its COLMAP model (one line naming the file)."""


class SfmError(SceneError):
    """SfM failed on this scene (one-line message)."""


class ConfigError(UsageError):
    """A configuration value or key is wrong (one line naming the key)."""


class OutputError(UsageError):
    """An output could not be written (one line naming the path and the cause)."""


class CheckpointError(UsageError):
    """A checkpoint folder or file is missing, malformed or incompatible; the message names what is wrong."""
