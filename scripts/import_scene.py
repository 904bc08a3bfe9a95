"""Import a dataset's known cameras into a murre scene folder (images/ + sparse/0 COLMAP model).

Example:
    python scripts/import_scene.py --format log --input ../shared/data/fountain_small/key.log \
        --intrinsics ../shared/data/fountain_small/intrinsics.txt --scene scenes/fountain
"""
from __future__ import annotations

import argparse

from murre.core.cli import run_main
from murre.scene.importers import import_scene


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--format", required=True, choices=["monosdf", "neus", "log", "7scenes", "middlebury"])
    ap.add_argument("--input", required=True,
                    help="cameras.npz / cameras_sphere.npz, .log trajectory, 7-Scenes sequence folder or *_par.txt")
    ap.add_argument("--intrinsics", help="3x3 K text file (log, 7scenes; pixel centres at integers)")
    ap.add_argument("--images", help="folder of the source images (default depends on the format)")
    ap.add_argument("--scene", required=True, help="output scene folder")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--link-images", dest="images_mode", action="store_const", const="link",
                   help="symlink the images into SCENE/images (default)")
    g.add_argument("--copy-images", dest="images_mode", action="store_const", const="copy",
                   help="copy the images into SCENE/images")
    ap.set_defaults(images_mode="link")
    ap.add_argument("--text", action="store_true", help="write a text model instead of binary")
    ap.add_argument("--image-size", type=int, nargs=2, metavar=("W", "H"),
                    help="image size instead of reading it from the images")
    ap.add_argument("--source-size", type=int, nargs=2, metavar=("W", "H"),
                    help="monosdf/neus: resolution the world_mats were calibrated for (DTU: 1600 1200)")
    ap.add_argument("--keep-world", action="store_true",
                    help="monosdf/neus: ignore scale_mat, keep the original world frame")
    args = ap.parse_args(argv)

    kwargs = {}
    if args.intrinsics is not None:
        kwargs["intrinsics"] = args.intrinsics
    if args.image_size is not None:
        kwargs["image_size"] = tuple(args.image_size)
    if args.source_size is not None:
        kwargs["source_size"] = tuple(args.source_size)
    if args.keep_world:
        kwargs["normalize"] = False
    summary = import_scene(args.format, args.input, args.scene, image_dir=args.images,  # UsageError: run_main's one line
                           images_mode=args.images_mode, text=args.text, **kwargs)
    print(summary.line())
    return 0


if __name__ == "__main__":
    run_main(main, "rerun to import again")
