"""murre: multi-view reconstruction by SfM-guided monocular depth estimation (Murre, CVPR 2025)."""
__version__ = "0.1.0"

__all__ = ["MurrePipeline", "MurrePipelineOutput", "__version__"]


def __getattr__(name):  # lazy: importing murre must not import torch/diffusers
    if name in ("MurrePipeline", "MurrePipelineOutput"):
        from murre.depth import pipeline  # lazy: diffusers, torch, tqdm

        return getattr(pipeline, name)
    raise AttributeError(f"module 'murre' has no attribute {name!r}")
