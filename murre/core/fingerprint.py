"""The one fingerprint of the project's caches and resumable stages: a short hash of a JSON-able value.

SfM's stage cache, the dataset preparation markers, the depth sources and reconstruct's work-folder stages all
key their results with it, so a fingerprint written by one version is the same value for the next (16 hex digits
of SHA-1 over the value as JSON with sorted keys; values JSON cannot hold are written with ``str``)."""
from __future__ import annotations

import hashlib
import json

__all__ = ["fingerprint"]


def fingerprint(obj) -> str:
    return hashlib.sha1(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]
