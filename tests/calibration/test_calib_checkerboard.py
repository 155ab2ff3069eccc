"""Checkerboard calibration on synthetic photographs of a board seen by a known camera."""

from __future__ import annotations

import argparse
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.checkerboard import (
    CalibrationError,
    board_points,
    calibrate_folder,
    calibrate_images,
    find_corners,
    parse_board,
)
from calibration.commands import calibrate as calib_cli
from runtime.errors import PoselectrError
from runtime.intrinsics import CameraIntrinsics

W, H = 640, 480
K_TRUE = np.array([[600.0, 0.0, 322.0], [0.0, 590.0, 236.0], [0.0, 0.0, 1.0]])
BOARD = (9, 6)  # inner corners
SQUARE = 0.025  # [m]
PX_PER_SQUARE = 40  # resolution of the flat board texture
MARGIN = 1  # white border around the squares, in squares


def _board_texture() -> np.ndarray:
    """(rows, cols) uint8 board image: (cols+1) x (rows+1) squares and a white margin."""
    nx, ny = BOARD[0] + 1, BOARD[1] + 1
    s = PX_PER_SQUARE
    tex = np.full(((ny + 2 * MARGIN) * s, (nx + 2 * MARGIN) * s), 255, np.uint8)
    for j in range(ny):
        for i in range(nx):
            if (i + j) % 2 == 0:
                y0, x0 = (j + MARGIN) * s, (i + MARGIN) * s
                tex[y0 : y0 + s, x0 : x0 + s] = 0
    return tex


def _rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    R, _ = cv2.Rodrigues(np.array([rx, ry, rz], dtype=np.float64))
    return R


def _render(R: np.ndarray, t: np.ndarray, dist: np.ndarray | None) -> np.ndarray:
    """Photograph the board at board-to-camera pose (R, t [m]) with camera K_TRUE.

    The first inner corner is the board origin, as in `board_points`. Rendered at 2x and
    area-downsampled so the edges are anti-aliased like a real camera's; distortion is applied
    by remapping each distorted pixel to the ideal pixel it sees.
    """
    ss = 2
    tex = _board_texture()
    # texture px -> board metres: the first inner corner sits at (MARGIN + 1) squares.
    m_per_px = SQUARE / PX_PER_SQUARE
    off = (MARGIN + 1) * PX_PER_SQUARE
    # Texture pixel centres are at integer coords; the board's x = (u + 0.5 - off) * m_per_px.
    S = np.array([[m_per_px, 0, (0.5 - off) * m_per_px], [0, m_per_px, (0.5 - off) * m_per_px],
                  [0, 0, 1]])
    Kss = K_TRUE.copy()
    Kss[:2] *= ss
    Kss[0, 2] = ss * (K_TRUE[0, 2] + 0.5) - 0.5
    Kss[1, 2] = ss * (K_TRUE[1, 2] + 0.5) - 0.5
    Hm = Kss @ np.column_stack([R[:, 0], R[:, 1], t]) @ S
    ideal = cv2.warpPerspective(tex, Hm, (W * ss, H * ss), flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=128)
    ideal = cv2.resize(ideal, (W, H), interpolation=cv2.INTER_AREA)
    if dist is None:
        return ideal
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    pix = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    und = cv2.undistortPoints(pix, K_TRUE, dist, P=K_TRUE).reshape(H, W, 2).astype(np.float32)
    return cv2.remap(ideal, und[..., 0], und[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=128)


POSES = [  # (rx, ry, rz) [rad], board centre distance [m]
    (0.0, 0.0, 0.0, 0.55),
    (0.45, 0.0, 0.1, 0.6),
    (-0.45, 0.1, -0.1, 0.6),
    (0.0, 0.5, 0.05, 0.6),
    (0.1, -0.5, 0.0, 0.6),
    (0.35, 0.35, 0.3, 0.65),
    (-0.35, -0.35, -0.3, 0.65),
    (0.3, -0.3, 0.6, 0.5),
    (-0.25, 0.4, -0.5, 0.7),
    (0.2, 0.2, 1.57, 0.6),
]


def _write_views(folder: Path, dist: np.ndarray | None, shift: bool = True) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    cols, rows = BOARD
    centre = np.array([(cols - 1) * SQUARE / 2, (rows - 1) * SQUARE / 2, 0.0])
    for k, (rx, ry, rz, z) in enumerate(POSES):
        R = _rotation(rx, ry, rz)
        # Put the board centre on a point that wanders over the image so that the views also
        # cover the edges, where distortion shows.
        off = np.array([0.06 * np.sin(1.3 * k), 0.04 * np.cos(1.7 * k), 0.0]) if shift else 0
        t = np.array([0.0, 0.0, z]) + off - R @ centre
        cv2.imwrite(str(folder / f"view_{k:02d}.png"), _render(R, t, dist))


def _rel_err(K: np.ndarray) -> np.ndarray:
    got = np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    ref = np.array([K_TRUE[0, 0], K_TRUE[1, 1], K_TRUE[0, 2], K_TRUE[1, 2]])
    return np.abs(got - ref) / ref


def test_parse_board() -> None:
    assert parse_board("9x6") == (9, 6)
    assert parse_board(" 7 X 5 ") == (7, 5)
    for bad in ("9", "9x", "axb", "1x6", "9-6"):
        with pytest.raises(CalibrationError):
            parse_board(bad)


def test_detected_corners_match_projection(tmp_path: Path) -> None:
    R, t = _rotation(0.3, -0.2, 0.1), np.array([-0.1, -0.06, 0.6])
    img = _render(R, t, None)
    corners = find_corners(img, BOARD)
    assert corners is not None
    ref, _ = cv2.projectPoints(board_points(BOARD, SQUARE), cv2.Rodrigues(R)[0], t, K_TRUE, None)
    # The renderer and the detector agree on pixel-centre conventions to well under a pixel.
    assert np.max(np.linalg.norm(corners - ref.reshape(-1, 2), axis=1)) < 0.15


@pytest.fixture(scope="module")
def clean_views(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("clean") / "imgs"
    _write_views(folder, None)
    return folder


def test_recovers_known_intrinsics_without_distortion(clean_views: Path) -> None:
    res = calibrate_folder(clean_views, BOARD, SQUARE)
    assert (res.width, res.height) == (W, H)
    assert len(res.per_image) == len(POSES) and not res.rejected
    assert np.all(_rel_err(res.K) < 0.01), res.summary()
    assert res.rms < 0.3
    assert np.all(np.abs(res.dist) < 0.05)
    # Extrinsics come out in metres: the first view's board is ~0.55 m away.
    assert res.tvecs[0][2] == pytest.approx(0.55 - 0.0, abs=0.05)


def test_recovers_intrinsics_and_distortion_and_lists_bad_images(tmp_path: Path) -> None:
    dist_true = np.array([-0.12, 0.05, 0.0, 0.0, 0.0])
    folder = tmp_path / "imgs"
    _write_views(folder, dist_true)
    cv2.imwrite(str(folder / "blank.png"), np.full((H, W), 200, np.uint8))  # no board
    (folder / "broken.jpg").write_bytes(b"this is not a jpeg")  # unreadable
    small = cv2.resize(cv2.imread(str(folder / "view_00.png")), (320, 240))
    cv2.imwrite(str(folder / "small.png"), small)  # other size
    (folder / "notes.txt").write_text("ignored: not an image suffix")

    res = calibrate_folder(folder, BOARD, SQUARE)
    assert np.all(_rel_err(res.K) < 0.01), res.summary()
    assert res.dist[0] == pytest.approx(dist_true[0], abs=0.02)
    assert res.rms < 0.3
    reasons = {Path(r.path).name: r.reason for r in res.rejected}
    assert set(reasons) == {"blank.png", "broken.jpg", "small.png"}
    assert "no complete" in reasons["blank.png"]
    assert "unreadable" in reasons["broken.jpg"]
    assert "320x240" in reasons["small.png"]
    used = {Path(p).name for p, _ in res.per_image}
    assert used == {f"view_{k:02d}.png" for k in range(len(POSES))}
    assert all(0 <= e < 0.5 for _, e in res.per_image)
    text = res.summary()
    assert "blank.png" in text and "RMS" in text


def test_too_few_usable_images_is_a_clear_error(tmp_path: Path) -> None:
    folder = tmp_path / "imgs"
    folder.mkdir()
    for k, (rx, ry, rz, z) in enumerate(POSES[:3]):
        R = _rotation(rx, ry, rz)
        t = np.array([0.0, 0.0, z]) - R @ np.array([0.1, 0.0625, 0.0])
        cv2.imwrite(str(folder / f"v{k}.png"), _render(R, t, None))
    for k in range(4):
        cv2.imwrite(str(folder / f"empty{k}.png"), np.zeros((H, W), np.uint8))
    with pytest.raises(CalibrationError, match=r"only 3 of 7 images are usable, at least 5"):
        calibrate_folder(folder, BOARD, SQUARE)


def test_missing_or_empty_folder(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="does not exist"):
        calibrate_folder(tmp_path / "nope", BOARD, SQUARE)
    (tmp_path / "empty").mkdir()
    with pytest.raises(CalibrationError, match="no images"):
        calibrate_folder(tmp_path / "empty", BOARD, SQUARE)


def _cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    calib_cli.add_arguments(parser)
    return calib_cli.run(parser.parse_args(argv))


@pytest.mark.parametrize("fmt", ["opencv", "ros"])
def test_cli_writes_intrinsics_the_runtime_reads(
    clean_views: Path, tmp_path: Path, fmt: str, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cam.yaml"
    argv = ["--images", str(clean_views), "--board", "9x6", "--square-mm", "25", "--out", str(out),
            "--format", fmt]
    assert _cli(argv) == 0
    text = capsys.readouterr().out
    assert "RMS" in text and "view_00.png" in text and f"wrote {fmt}" in text
    cam = CameraIntrinsics.load(out)
    ref = calibrate_images(sorted(clean_views.iterdir()), BOARD, SQUARE)
    assert cam.size == (W, H)
    assert np.allclose(cam.K, ref.K, rtol=1e-9) and np.allclose(cam.dist[:5], ref.dist, atol=1e-12)
    assert np.all(_rel_err(cam.K) < 0.01)


def test_cli_user_errors(clean_views: Path, tmp_path: Path) -> None:
    base = ["--images", str(clean_views), "--out", str(tmp_path / "cam.yaml")]
    with pytest.raises(CalibrationError, match="COLSxROWS"):
        _cli(base + ["--board", "nine", "--square-mm", "25"])
    with pytest.raises(CalibrationError, match="positive"):
        _cli(base + ["--board", "9x6", "--square-mm", "0"])
    with pytest.raises(CalibrationError, match="finite positive"):
        _cli(base + ["--board", "9x6", "--square-mm", "inf"])
    # A board larger than the printed one is found in no image: every image is listed.
    with pytest.raises(CalibrationError, match="only 0 of 10") as e:
        _cli(base + ["--board", "10x7", "--square-mm", "25"])
    assert "view_09.png: no complete 10x7 board found" in str(e.value)


@pytest.mark.parametrize("flags, words", [
    (["--min-images", "0"], "--min-images takes a count >= 1"),
    (["--out", "{tmp}"], "is a folder; give a file path"),
    (["--out", "{tmp}/cam.txt"], "ending in .yaml or .yml or .xml or .json"),
    (["--out", "{tmp}/cam.json", "--format", "ros"], "ending in .yaml or .yml"),
    (["--format", "ros", "--camera-name", "my cam"], "camera name 'my cam' must be"),
])
def test_cli_refuses_what_would_lose_the_result_before_calibrating(
    clean_views: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, flags: list[str], words: str
) -> None:
    import calibration.checkerboard

    def too_late(*a, **k):
        raise AssertionError("calibrated before the flags were checked")

    monkeypatch.setattr(calibration.checkerboard, "calibrate_folder", too_late)
    argv = ["--images", str(clean_views), "--board", "9x6", "--square-mm", "25",
            "--out", str(tmp_path / "cam.yaml"), *[f.format(tmp=tmp_path) for f in flags]]
    with pytest.raises(PoselectrError, match=re.escape(words)):
        _cli(argv)


def test_cli_warns_when_the_views_do_not_fix_the_focal_length(
    clean_views: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    same = tmp_path / "same"
    same.mkdir()
    for i in range(5):  # one photograph five times: a tight fit that says nothing about fx
        shutil.copy(clean_views / "view_00.png", same / f"copy_{i}.png")
    out = tmp_path / "new" / "cam.yaml"  # a missing folder is made
    assert _cli(["--images", str(same), "--board", "9x6", "--square-mm", "25", "--out", str(out)]) == 0
    assert "the focal length is not constrained" in capsys.readouterr().out and out.is_file()
    assert _cli(["--images", str(clean_views), "--board", "9x6", "--square-mm", "25", "--out", str(out)]) == 0
    assert "not constrained" not in capsys.readouterr().out
