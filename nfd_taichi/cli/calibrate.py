"""Calibrate a camera against the workspace from one image: the pixels of its four corners.

    nfd-calibrate photo.png --corners 146 88 84 446 555 446 493 88 --out calib.json

The corners are given as pixel (u, v) = (column, row) pairs, in the order (x_min, y_min),
(x_max, y_min), (x_max, y_max), (x_min, y_max) of the workspace (counter-clockwise seen from
above, x to the right, y up). With --intrinsics and --table-plane the calibration also reads
depth images. --preview writes the workspace as the calibration sees it (x to the right, y
up), to check the corners. Then: nfd-plan --observation image --image photo.png
--calibration calib.json --goal X Y.
"""

from __future__ import annotations

import sys

from ..grid import Grid
from .common import entry_point, make_parser, positive_int


def build_parser():
    g = Grid()
    p = make_parser(__doc__)
    p.add_argument("image", help="an RGB image of the workspace from the camera to calibrate")
    p.add_argument("--corners", type=float, nargs=8, required=True,
                   metavar=("U1", "V1", "U2", "V2", "U3", "V3", "U4", "V4"),
                   help="pixels of the workspace corners (x_min, y_min), (x_max, y_min), "
                   "(x_max, y_max), (x_min, y_max)")  # fmt: skip
    p.add_argument("--out", required=True, help="calibration JSON to write")
    p.add_argument("--grid-size", type=float, default=g.size, help="workspace side, m")
    p.add_argument("--grid-n", type=positive_int, default=g.n, help="grid pixels a side")
    p.add_argument("--grid-center", type=float, nargs=2, default=list(g.center),
                   metavar=("X", "Y"), help="workspace centre in the table frame, m")  # fmt: skip
    p.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"),
                   help="camera matrix entries in pixels (with --table-plane: depth images)")  # fmt: skip
    p.add_argument("--table-plane", type=float, nargs=4, metavar=("A", "B", "C", "D"),
                   help="the table A·X + B·Y + C·Z + D = 0 in the camera frame (x right, "
                   "y down, z forward; metres)")  # fmt: skip
    p.add_argument("--preview", help="also write the rectified workspace to this image file")
    return p


def _main(args, command: str) -> int:
    import cv2
    import numpy as np

    from ..perception import calibrate_from_corners, read_rgb, write_rgb
    from ..perception.images import check_image_suffix

    if args.preview:  # its format is checked before the calibration is written
        check_image_suffix(args.preview)
    rgb = read_rgb(args.image)
    grid = Grid(size=args.grid_size, n=args.grid_n, center=tuple(args.grid_center))
    k = None
    if args.intrinsics:
        fx, fy, cx, cy = args.intrinsics
        k = [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]
    calib = calibrate_from_corners(
        np.reshape(args.corners, (4, 2)),
        grid,
        image_size=(rgb.shape[1], rgb.shape[0]),
        intrinsics=k,
        table_plane=args.table_plane,
    )
    preview = None
    if args.preview:
        rows, cols = (4 * k for k in grid.shape)
        top_down = cv2.warpPerspective(rgb, calib.warp_matrix(4), (cols, rows))
        preview = cv2.flip(cv2.transpose(top_down), 0)  # rows y (up), columns x (right)
    calib.save(args.out)
    if preview is not None:
        write_rgb(args.preview, preview)
    print(f"wrote {args.out}: {rgb.shape[1]} × {rgb.shape[0]} image, grid {grid.to_dict()}"
          + (", with depth" if calib.has_depth else ""))  # fmt: skip
    return 0


main = entry_point(build_parser, _main, "calibrate.py")

if __name__ == "__main__":
    sys.exit(main())
