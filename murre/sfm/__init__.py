"""SfM with pycolmap: each stage a small function (features, matching, reconstruction), plus the cached
scene-level driver :func:`run_sfm` and :func:`load_sfm` for later stages."""
from murre.sfm.pipeline import SfmError, SfmOptions, SfmResult, format_summary, load_sfm, run_sfm

__all__ = ["SfmError", "SfmOptions", "SfmResult", "format_summary", "load_sfm", "run_sfm"]
