"""Scene input: scene folders and their views (:mod:`~murre.scene.folder`: ``images/`` plus an optional COLMAP
model of known cameras, the conventions every stage uses), image decoding (:mod:`~murre.scene.images`), the
importers of datasets' camera formats (:mod:`~murre.scene.importers`) and synthetic scenes with exact ground
truth (:mod:`~murre.scene.synthetic`).  The names of :mod:`~murre.scene.folder` are importable from here."""
from murre.core.errors import SceneError
from murre.scene.folder import (
                                IMAGE_EXTENSIONS,
                                KnownView,
                                PointTable,
                                Scene,
                                View,
                                colmap_to_opencv_K,
                                find_model_dir,
                                invert_pose,
                                iter_chunks,
                                list_images,
                                load_scene,
                                opencv_to_colmap_K,
                                point_table,
                                project_points,
                                read_model,
                                reconstruction_from_views,
                                to_3x4,
                                validate_known_model,
                                views_from_reconstruction,
                                write_known_model,
                                write_model,
)

__all__ = ["SceneError", "IMAGE_EXTENSIONS", "KnownView", "PointTable", "Scene", "View", "colmap_to_opencv_K",
           "find_model_dir", "invert_pose", "iter_chunks", "list_images", "load_scene", "opencv_to_colmap_K",
           "point_table", "project_points", "read_model", "reconstruction_from_views", "to_3x4", "validate_known_model",
           "views_from_reconstruction", "write_known_model", "write_model"]
