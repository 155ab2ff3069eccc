"""`poselectr calibrate`: camera intrinsics from a folder of checkerboard photographs."""

from __future__ import annotations

import argparse
import math

HELP = "calibrate a camera (intrinsics + distortion) from checkerboard photographs"

FORMATS = ("opencv", "ros")
# Above this the corners were found but the model does not fit them: motion blur, a board that
# is not flat, or the wrong --board. Warn rather than fail; the user judges.
RMS_WARN_PX = 1.0
# Above this relative standard deviation of fx or fy, the views did not constrain the focal
# length (near-identical views, all fronto-parallel): the fit can be tight and still wrong.
FOCAL_STD_WARN = 0.02
# Below this largest angle between two views' board normals, the views are all alike (one
# photograph many times, a board never tilted): OpenCV can fit them tightly with any fx.
VIEW_SPREAD_WARN_DEG = 10.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--images", required=True, metavar="DIR",
                        help="folder of checkerboard photographs from one camera at one resolution")
    parser.add_argument("--board", required=True, metavar="COLSxROWS",
                        help="inner corner count, e.g. 9x6 for a board of 10 x 7 squares")
    parser.add_argument("--square-mm", required=True, type=float, metavar="MM",
                        help="side of one board square in millimetres")
    parser.add_argument("--out", required=True, metavar="FILE",
                        help="intrinsics file to write (e.g. cam.yaml)")
    parser.add_argument("--format", choices=FORMATS, default="opencv",
                        help="opencv: cv2.FileStorage YAML (default); ros: camera_info YAML")
    parser.add_argument("--camera-name", default="camera",
                        help="camera_name written to a ROS camera_info file")
    parser.add_argument("--k3", action="store_true",
                        help="also estimate the k3 radial term (only with wide-angle lenses and "
                        "views that put the board into the image corners)")
    parser.add_argument("--min-images", type=int, default=5,
                        help="fewest usable images to accept (default 5)")


def run(args: argparse.Namespace) -> int:

    from calibration.checkerboard import CalibrationError, calibrate_folder, parse_board
    from runtime.intrinsics import save_opencv
    from runtime.output_paths import check_output_file
    from runtime.ros_camera import check_camera_name, save_ros_yaml

    board = parse_board(args.board)
    if not (math.isfinite(args.square_mm) and args.square_mm > 0):
        raise CalibrationError(f"--square-mm must be a finite positive length, got {args.square_mm}")
    if args.min_images < 1:
        raise CalibrationError(f"--min-images takes a count >= 1, got {args.min_images}")
    # everything that would refuse the result is checked before the calibration runs
    suffixes = (".yaml", ".yml") if args.format == "ros" else (".yaml", ".yml", ".xml", ".json")
    out = check_output_file(args.out, "--out", suffixes)
    if args.format == "ros":
        check_camera_name(args.camera_name)
    result = calibrate_folder(
        args.images, board, args.square_mm / 1000.0,
        min_images=args.min_images, fix_k3=not args.k3,
    )
    print(result.summary())
    if result.rms > RMS_WARN_PX:
        print(
            f"warning: reprojection RMS {result.rms:.2f} px is high; check --board, the board's "
            "flatness and blur, and drop the worst images listed above"
        )
    fx, fy = result.K[0, 0], result.K[1, 1]
    uncertain = max(result.std_intrinsics[0] / fx, result.std_intrinsics[1] / fy)
    spread = result.view_spread_deg()
    if uncertain > FOCAL_STD_WARN or spread < VIEW_SPREAD_WARN_DEG:
        print(
            f"warning: the focal length is not constrained (uncertain by {100 * uncertain:.1f}%; "
            f"the board's tilts differ by {spread:.0f} deg at most): the views are too "
            "alike; photograph the board tilted in different directions and in every part of "
            "the image"
        )
    intr = result.intrinsics()
    if args.format == "ros":
        save_ros_yaml(intr, out, camera_name=args.camera_name)
    else:
        save_opencv(intr, out)
    print(f"wrote {args.format} intrinsics to {out}")
    return 0
