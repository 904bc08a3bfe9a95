"""The depth stage: from a view's SfM points and image to its depth map in SfM units.

    sparse.py        per-view SfM points (u, v, z) and their rasterisation at any resolution
    conditioning.py  normalisation, densification and distance map: the model's conditioning (method.md 4)
    knn.py           the exact, vectorised KNN fill the densification runs on
    model/           the depth model's parts: UNet, latent codec, empty-prompt embedding, loading, runtime
    pipeline.py      :class:`MurrePipeline`: conditioning -> denoising -> ensemble -> alignment
    align.py         scale/shift alignment of a prediction to the SfM depth (RANSAC)
    baseline.py      the KNN-densified SfM depth as a depth source (no model)
    predict.py       the one per-view loop over a scene's views, resumable, atomic outputs
    stage.py         a scene's views through that loop on one process, spawned processes or launched ranks
    distributed.py   the process group those ranks meet in

Import-light: importing this package (or ``sparse``/``conditioning``/``knn``/``align``/``baseline``) does not
import torch; ``pipeline`` and ``model`` do.
"""
