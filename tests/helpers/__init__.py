"""Test-only helpers (not part of the ``murre`` package): synthetic benchmark folders in the datasets'
published formats (:mod:`tests.helpers.benchmarks`), training-config composition and the debug data
(:mod:`tests.helpers.training`), EXR fixtures (:mod:`tests.helpers.exr`)."""
