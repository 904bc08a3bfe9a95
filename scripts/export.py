#!/usr/bin/env python
"""Export a reconstruction (a murre work folder) for NeRF / Gaussian-splatting tools or as plain depth maps.

    python scripts/export.py WORK_DIR format=nerfstudio   # WORK/export/nerfstudio/transforms.json (+ images, depth, PLY)
    python scripts/export.py WORK_DIR format=colmap       # WORK/export/colmap/{sparse/0,images,zdepth,depths}
    python scripts/export.py WORK_DIR format=depth        # WORK/export/depth/{sfm,metres}/<stem>.npy|.png + cameras.json
    python scripts/export.py WORK_DIR format=colmap out=/data/scene images=copy frame=metric gt_unit_m=0.001

Options are key=value overrides of murre.export.ExportOptions (frame, points, num_points, images, gt_unit_m,
metric_scale, track_tolerance, gs_depth, seed) plus format= and out=.  The --format style flags still work
for this release, with a deprecation notice.  See docs/exports.md.  Bad input stops with a one-line error and
exit code 2; an existing out= folder is replaced only when it is an earlier murre export.
"""
from __future__ import annotations

import sys

from murre.core.errors import UsageError
from murre.export import export
from murre.export.cli import USAGE, parse_command_line


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        return 0
    try:
        cmd = parse_command_line(argv)
        if cmd.deprecated:
            new = " ".join(f"{f[2:].replace('-', '_')}=..." for f in cmd.deprecated)
            print(f"warning: {' '.join(cmd.deprecated)} is deprecated and will be removed in murre 0.2; use {new} "
                  f"({USAGE})", file=sys.stderr)
        export(cmd.work_dir, cmd.format, cmd.out, cmd.options)
    except (UsageError, ValueError) as e:  # ExportError, ConfigError, OutputError, SceneError, SfmError: one line naming the file
        print(f"error: {str(e).splitlines()[0]}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    from murre.core.cli import run_main

    run_main(main, "the export is built in a temporary folder and renamed into place; rerun to export")
