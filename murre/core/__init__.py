"""Shared infrastructure, at the bottom of the import graph: the error types (:mod:`~murre.core.errors`), atomic
outputs and file records (:mod:`~murre.core.atomic`), the fingerprint of caches (:mod:`~murre.core.fingerprint`),
the strict options builder (:mod:`~murre.core.schema`), signal handling of the entry points
(:mod:`~murre.core.signals`) and their one wrapper (:mod:`~murre.core.cli`), small geometry (:mod:`~murre.core.geometry`) and images for people
(:mod:`~murre.core.vis`).  Nothing here imports another murre package."""
