"""Recorded datasets: a folder of camera frames with ground-truth poses, as a user brings real photos.

Layout (read by ``vgm eval --dataset``, written by :func:`write_dataset`)::

    camera.toml   width, height, fx, fy, cx, cy, k1, k2, p1, p2, k3, mount_height_m
                  [, pitch_deg, yaw_offset_deg]
    poses.csv     image,x,y,yaw[,group] (metres, radians; the robot's pose; rows of one group, or
                  without the column of equal x and y, are the frames of one turn in place:
                  vgm eval --dataset --turn stitches them)
    <images>      any format OpenCV reads
"""

from __future__ import annotations

import contextlib
import csv
import math
from pathlib import Path

import cv2
import numpy as np

from fleet.mapdb import MODEL_FILE, MapDatabase
from robot_agent import Camera

from ._camera import SimCamera


def read_poses(path: Path) -> list[tuple[str, float, float, float]]:
    """Rows of ``poses.csv`` as ``(image, x, y, yaw)``; a malformed row is a ValueError naming its line."""
    return [row[1:] for row in _pose_rows(path)]


def _pose_rows(path: Path) -> list[tuple[int, str, float, float, float]]:
    """:func:`read_poses`'s rows with the line of ``path`` each came from first."""
    rows = []
    with open(path, newline="") as stream:
        reader = csv.DictReader(stream)
        if reader.fieldnames is None or not {"image", "x", "y", "yaw"} <= set(reader.fieldnames):
            raise ValueError(f"{path}: the header must name image,x,y,yaw")
        for row in reader:
            line = reader.line_num
            try:
                values = tuple(float(row[k]) for k in ("x", "y", "yaw"))
            except (TypeError, ValueError):
                raise ValueError(f"{path}:{line}: x, y and yaw must be numbers, got {row}") from None
            if not all(math.isfinite(v) for v in values) or not row["image"]:
                raise ValueError(f"{path}:{line}: needs an image name and finite x, y, yaw")
            rows.append((line, row["image"], *values))
    if not rows:
        raise ValueError(f"{path}: no poses")
    return rows


def pose_groups(path: Path) -> list[str] | None:
    """The ``group`` column of ``poses.csv`` (one label a row, as text), or None without one;
    an empty label is a ValueError naming its line."""
    with open(path, newline="") as stream:
        reader = csv.DictReader(stream)
        if reader.fieldnames is None or "group" not in reader.fieldnames:
            return None
        labels = []
        for row in reader:
            if not (row.get("group") or "").strip():
                raise ValueError(f"{path}:{reader.line_num}: the group column is empty")
            labels.append(row["group"].strip())
    return labels


def checked_poses(folder: Path) -> list[tuple[str, int, float, float, float]]:
    """``folder``'s poses as ``(image, poses.csv line, x, y, yaw)``, once every image they name is
    there and starts like an image OpenCV reads, so that a bad frame stops an evaluation before any
    matching rather than after hundreds of frames.

    Cheap: a stat and OpenCV's look at each file's first bytes, no decoding (a file that starts like
    an image but is truncated fails later, in :func:`read_frame`). A missing image is a
    FileNotFoundError, one that cannot be opened or is not an image a ValueError, each naming the
    file and its line.
    """
    folder = Path(folder)
    poses = folder / "poses.csv"
    rows = _pose_rows(poses)
    for line, name, *_ in rows:
        image = folder / name
        if not image.is_file():
            missing = sum(not (folder / r[1]).is_file() for r in rows)
            raise FileNotFoundError(f"{poses}:{line}: image {image} is missing"
                                    + (f"; {missing} of its {len(rows)} images are" if missing > 1 else ""))
        try:
            image.open("rb").close()
        except OSError as error:
            raise ValueError(f"{poses}:{line}: image {image} cannot be read: {error.strerror}") from None
        with _quiet_opencv():
            readable = cv2.haveImageReader(str(image))  # reads the first bytes only
        if not readable:
            raise ValueError(f"{poses}:{line}: {image} is not an image (no format OpenCV reads)")
    return [(name, line, x, y, yaw) for line, name, x, y, yaw in rows]


def read_frame(folder: Path, name: str, line: int) -> np.ndarray:
    """Image ``name`` of dataset ``folder`` in grey, without OpenCV's own warnings; a ValueError naming
    it and its poses.csv ``line`` when it cannot be decoded."""
    image = Path(folder) / name
    with _quiet_opencv():
        frame = cv2.imread(str(image), cv2.IMREAD_GRAYSCALE)
    if frame is None:
        raise ValueError(f"{Path(folder) / 'poses.csv'}:{line}: {image} cannot be decoded (truncated or corrupt?)")
    return frame


@contextlib.contextmanager
def _quiet_opencv():
    """OpenCV's log silenced for a while: the errors above say what its warnings would."""
    previous = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        cv2.utils.logging.setLogLevel(previous)


def distort(image: np.ndarray, camera: Camera, source_matrix: np.ndarray) -> np.ndarray:
    """Resamples a pinhole image taken with ``source_matrix`` into ``camera``'s distorted frame."""
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float32), np.arange(camera.height, dtype=np.float32))
    pixels = np.stack([u.ravel(), v.ravel()], axis=1)[:, None, :]
    # Where each distorted output pixel's ray lands in the undistorted source image.
    source = cv2.undistortPoints(pixels, camera.matrix, camera.distortion, P=source_matrix)[:, 0]
    map_x = source[:, 0].reshape(camera.height, camera.width).astype(np.float32)
    map_y = source[:, 1].reshape(camera.height, camera.width).astype(np.float32)
    return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def write_dataset(
    db: MapDatabase,
    out: Path,
    poses: np.ndarray,
    camera: Camera,
    *,
    mount_height_m: float,
    seed: int = 0,
    device: str = "cpu",
) -> Path:
    """Renders frames of the map's model at ``poses`` (N, 3) with ``camera`` (lens distortion
    included) and writes them as a dataset folder."""
    from map_builder import load_mesh

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    model = load_mesh(db.path / MODEL_FILE, floor_z=float(db.meta["model"]["floor_z_m"]))
    # A wider pinhole canvas with the same focal length covers the distorted frame's corners.
    margin = 0.5
    big_w, big_h = int(camera.width * (1 + margin)), int(camera.height * (1 + margin))
    source = camera.matrix.copy()
    source[0, 2] += camera.width * margin / 2
    source[1, 2] += camera.height * margin / 2
    sim = SimCamera(model, width=big_w, height=big_h, camera_matrix=source, mount_height_m=mount_height_m,
                    device=device)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    camera_poses = poses.copy()
    camera_poses[:, 2] += camera.yaw_offset_rad
    frames = sim.render(camera_poses, pitch_rad=camera.pitch_rad, seed=seed)
    k = camera.matrix.astype(float).tolist()
    d = camera.distortion.astype(float).tolist()
    (out / "camera.toml").write_text(
        f"width = {camera.width}\nheight = {camera.height}\n"
        f"fx = {k[0][0]!r}\nfy = {k[1][1]!r}\ncx = {k[0][2]!r}\ncy = {k[1][2]!r}\n"
        f"k1 = {d[0]!r}\nk2 = {d[1]!r}\np1 = {d[2]!r}\np2 = {d[3]!r}\nk3 = {d[4]!r}\n"
        f"mount_height_m = {float(mount_height_m)!r}\npitch_deg = {math.degrees(camera.pitch_rad)!r}\n"
        f"yaw_offset_deg = {math.degrees(camera.yaw_offset_rad)!r}\n"
    )
    with open(out / "poses.csv", "w", newline="") as stream:
        writer = csv.writer(stream)
        writer.writerow(["image", "x", "y", "yaw"])
        for i, (pose, frame) in enumerate(zip(poses, frames)):
            name = f"frame_{i:04d}.png"
            cv2.imwrite(str(out / name), distort(frame, camera, source))
            writer.writerow([name, *(repr(float(v)) for v in pose)])
    return out
