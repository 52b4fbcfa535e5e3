"""COLMAP sparse models (numpy): read and write cameras / images / points3D in the binary (.bin) and text
(.txt) formats of https://colmap.github.io/format.html, and convert a model to a nerfstudio-style
transforms.json dict. Its frames carry gridnerf's own key "depth_bounds": [near, far], the 0.1 / 99.9
percentiles of the camera-space depths of the points the image sees (LLFF's imgs2poses; stray points left
out), in the units of transform_matrix (COLMAP's: nothing is rescaled), on every frame or on none (see
view_depth_bounds).

Conventions: quaternions are COLMAP's (qw, qx, qy, qz) world-to-camera rotations, the camera frame is
OpenCV's (x right, y down, looking down +z) and pixel centres sit at +0.5, as in gridnerf.rays. Only the
camera models in SUPPORTED_MODELS are accepted; every problem raises DataError with one line naming the file.
"""
from __future__ import annotations

import os
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..files import UnsafeFile, read_regular
from .blender import data_error

COLMAP_LIMIT = 4 << 30  # bytes of a COLMAP model file (cameras, images, points3D)

# COLMAP model id -> (name, parameter names), as in colmap/src/colmap/sensor/models.h
CAMERA_MODELS = {
    0: ("SIMPLE_PINHOLE", ("f", "cx", "cy")),
    1: ("PINHOLE", ("fx", "fy", "cx", "cy")),
    2: ("SIMPLE_RADIAL", ("f", "cx", "cy", "k")),
    3: ("RADIAL", ("f", "cx", "cy", "k1", "k2")),
    4: ("OPENCV", ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")),
    5: ("OPENCV_FISHEYE", ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")),
    6: ("FULL_OPENCV", 12), 7: ("FOV", 5), 8: ("SIMPLE_RADIAL_FISHEYE", 4), 9: ("RADIAL_FISHEYE", 5),
    10: ("THIN_PRISM_FISHEYE", 12), 11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16),
}
SUPPORTED_MODELS = tuple(CAMERA_MODELS[i][0] for i in range(6))
MODEL_IDS = {name: i for i, (name, _) in CAMERA_MODELS.items()}

_CAMERA = struct.Struct("<iiQQ")
_IMAGE = struct.Struct("<i7di")
_POINT = struct.Struct("<Q3d3BdQ")  # id, xyz, rgb, error, track length
_COUNT = struct.Struct("<Q")


@dataclass
class ColmapCamera:
    """One intrinsic camera: params [P] float64 in the order of CAMERA_MODELS[model]."""

    camera_id: int
    model: str
    width: int
    height: int
    params: np.ndarray


@dataclass
class ColmapImage:
    """One registered image: qvec [4] (w, x, y, z) and tvec [3] world-to-camera; xys [K, 2] float64 keypoints
    and point3d_ids [K] int64 (-1: not triangulated)."""

    image_id: int
    qvec: np.ndarray
    tvec: np.ndarray
    camera_id: int
    name: str
    xys: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    point3d_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


@dataclass
class ColmapPoints:
    """All 3D points as arrays: ids [M] int64, xyz [M, 3] float64, rgb [M, 3] uint8, error [M] float64,
    track_lengths [M] int64 and tracks [sum(track_lengths), 2] int32 (image_id, point2D index), point-major."""

    ids: np.ndarray
    xyz: np.ndarray
    rgb: np.ndarray
    error: np.ndarray
    track_lengths: np.ndarray
    tracks: np.ndarray

    def __len__(self) -> int:
        return len(self.ids)

    def track(self, i: int) -> np.ndarray:
        """[L, 2] track of the i-th point."""
        start = int(self.track_lengths[:i].sum())
        return self.tracks[start:start + int(self.track_lengths[i])]


def model_name(model_id: int, path: Path, where: str) -> str:
    """The supported model name of a COLMAP id, or DataError naming the model and the supported list."""
    name = CAMERA_MODELS.get(model_id, (f"id {model_id} (unknown)",))[0]
    return check_model(name, path, where)


def check_model(name: str, path: Path, where: str) -> str:
    """name if it is in SUPPORTED_MODELS, else DataError."""
    if name not in SUPPORTED_MODELS:
        raise data_error(path, f"{where}: unsupported camera model {name}; supported: {', '.join(SUPPORTED_MODELS)}")
    return name


class _Buffer:
    """Sequential little-endian reads of a binary file; running past its end raises DataError."""

    def __init__(self, path: Path):
        self.path, self.pos = path, 0
        try:
            self.buf = read_regular(path, COLMAP_LIMIT)
        except FileNotFoundError:
            raise data_error(path, "file not found") from None
        except UnsafeFile as e:
            raise data_error(path, f"{e} (a COLMAP model file is at most 4 GB)") from None
        except OSError as e:
            raise data_error(path, f"cannot read ({e})") from None

    def need(self, n: int, what):
        if self.pos + n > len(self.buf):
            raise data_error(self.path, f"truncated: {what() if callable(what) else what} needs {n} bytes at "
                                        f"offset {self.pos}, the file has {len(self.buf)}")

    def take(self, st: struct.Struct, what):
        self.need(st.size, what)
        out = st.unpack_from(self.buf, self.pos)
        self.pos += st.size
        return out

    def array(self, dtype: str, count: int, what) -> np.ndarray:
        n = np.dtype(dtype).itemsize * count
        self.need(n, what)
        out = np.frombuffer(self.buf, dtype, count, self.pos).copy()
        self.pos += n
        return out

    def cstring(self, what) -> str:
        end = self.buf.find(b"\0", self.pos)
        if end < 0:
            raise data_error(self.path, f"truncated: {what} has no terminating NUL byte")
        raw, self.pos = self.buf[self.pos:end], end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise data_error(self.path, f"{what}: image name is not UTF-8") from None

    def finish(self):
        if self.pos != len(self.buf):
            raise data_error(self.path, f"{len(self.buf) - self.pos} unexpected bytes after the last record")


def _text_lines(path: Path) -> tuple[list[tuple[int, str]], int | None]:
    """(line number, stripped line) of every non-comment line, and the count of a '# Number of X: N' header."""
    try:
        text = read_regular(path, COLMAP_LIMIT).decode("utf-8")
    except FileNotFoundError:
        raise data_error(path, "file not found") from None
    except UnsafeFile as e:
        raise data_error(path, f"{e} (a COLMAP model file is at most 4 GB)") from None
    except (OSError, UnicodeDecodeError) as e:
        raise data_error(path, f"cannot read ({e})") from None
    lines, declared = [], None
    for no, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if s.startswith("#"):
            m = re.match(r"#\s*Number of \w+:\s*(\d+)", s)
            declared = int(m.group(1)) if m else declared
        else:
            lines.append((no, s))
    return lines, declared


def _numbers(tokens, kind, path: Path, no: int, what: str):
    try:
        return [kind(t) for t in tokens]
    except ValueError:
        raise data_error(path, f"line {no}: {what} has a malformed number in {' '.join(tokens)!r}") from None


def _check_count(path: Path, declared: int | None, found: int, what: str):
    if declared is not None and declared != found:
        raise data_error(path, f"header declares {declared} {what} but the file holds {found} (truncated?)")


def _check_camera(cam: ColmapCamera, path: Path, where: str) -> ColmapCamera:
    names = CAMERA_MODELS[MODEL_IDS[cam.model]][1]
    if len(cam.params) != len(names):
        raise data_error(path, f"{where}: {cam.model} takes {len(names)} parameters ({', '.join(names)}), "
                               f"got {len(cam.params)}")
    focal = cam.params[:1] if cam.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL") else cam.params[:2]
    if cam.width < 1 or cam.height < 1 or not np.isfinite(cam.params).all() or not (focal > 0).all():
        raise data_error(path, f"{where}: needs a positive size, positive focal length and finite parameters, got "
                               f"{cam.width}x{cam.height} {cam.params.tolist()}")
    return cam


def read_cameras(path) -> dict[int, ColmapCamera]:
    """cameras.bin or cameras.txt (by suffix) -> {camera_id: ColmapCamera}."""
    path = Path(path)
    cams = {}
    if path.suffix == ".txt":
        lines, declared = _text_lines(path)
        for no, s in lines:
            if not s:
                continue
            tok = s.split()
            if len(tok) < 4:
                raise data_error(path, f"line {no}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS..., got {s!r}")
            model = check_model(tok[1], path, f"line {no}")
            cid, w, h = _numbers([tok[0], tok[2], tok[3]], int, path, no, "camera")
            params = np.array(_numbers(tok[4:], float, path, no, "camera"), np.float64)
            cams[cid] = _check_camera(ColmapCamera(cid, model, w, h, params), path, f"line {no}")
        _check_count(path, declared, len(cams), "cameras")
        return cams
    buf = _Buffer(path)
    (n,) = buf.take(_COUNT, "the camera count")
    for i in range(n):
        cid, mid, w, h = buf.take(_CAMERA, lambda: f"camera {i} of {n}")
        model = model_name(mid, path, f"camera {cid}")
        params = buf.array("<f8", len(CAMERA_MODELS[mid][1]), lambda: f"camera {cid}")
        cams[cid] = _check_camera(ColmapCamera(cid, model, w, h, params), path, f"camera {cid}")
    buf.finish()
    return cams


def read_images(path) -> dict[int, ColmapImage]:
    """images.bin or images.txt (by suffix) -> {image_id: ColmapImage}."""
    path = Path(path)
    images = {}
    if path.suffix == ".txt":
        lines, declared = _text_lines(path)
        k = 0
        while k < len(lines):
            no, s = lines[k]
            k += 1
            if not s:
                continue
            tok = s.split(maxsplit=9)
            if len(tok) < 10:
                raise data_error(path, f"line {no}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got {s!r}")
            if k >= len(lines):
                raise data_error(path, f"line {no}: image {tok[0]} has no POINTS2D line (truncated?)")
            vals = _numbers(tok[1:8], float, path, no, "image pose")
            iid, cid = _numbers([tok[0], tok[8]], int, path, no, "image")
            pno, pts = lines[k]
            k += 1
            pts = pts.split()
            if len(pts) % 3:
                raise data_error(path, f"line {pno}: POINTS2D must be triples X Y POINT3D_ID, got {len(pts)} values")
            xys = np.array(_numbers(pts[0::3] + pts[1::3], float, path, pno, "POINTS2D"), np.float64)
            ids = np.array(_numbers(pts[2::3], int, path, pno, "POINTS2D"), np.int64)
            images[iid] = ColmapImage(iid, np.array(vals[:4]), np.array(vals[4:]), cid, tok[9],
                                      xys.reshape(2, -1).T.copy(), ids)
        _check_count(path, declared, len(images), "images")
        return images
    buf = _Buffer(path)
    (n,) = buf.take(_COUNT, "the image count")
    for i in range(n):
        iid, *vals, cid = buf.take(_IMAGE, lambda: f"image {i} of {n}")
        name = buf.cstring(f"image {iid}")
        (k,) = buf.take(_COUNT, lambda: f"image {iid} ({name})")
        rec = buf.array("<f8", 3 * k, lambda: f"the {k} keypoints of image {iid} ({name})").reshape(k, 3)
        images[iid] = ColmapImage(iid, np.array(vals[:4]), np.array(vals[4:]), cid, name, rec[:, :2].copy(),
                                  rec[:, 2].copy().view(np.int64))
    buf.finish()
    return images


def read_points3d(path) -> ColmapPoints:
    """points3D.bin or points3D.txt (by suffix) -> ColmapPoints."""
    path = Path(path)
    ids, xyz, rgb, err, lengths, tracks = [], [], [], [], [], []
    if path.suffix == ".txt":
        lines, declared = _text_lines(path)
        for no, s in lines:
            if not s:
                continue
            tok = s.split()
            if len(tok) < 8 or (len(tok) - 8) % 2:
                raise data_error(path, f"line {no}: expected POINT3D_ID X Y Z R G B ERROR (IMAGE_ID POINT2D_IDX)..., "
                                       f"got {len(tok)} values")
            ids.append(_numbers(tok[:1], int, path, no, "point")[0])
            xyz.append(_numbers(tok[1:4], float, path, no, "point"))
            rgb.append(_numbers(tok[4:7], int, path, no, "point"))
            err.append(_numbers(tok[7:8], float, path, no, "point")[0])
            tracks.append(_numbers(tok[8:], int, path, no, "point track"))
            lengths.append(len(tracks[-1]) // 2)
        _check_count(path, declared, len(ids), "points")
        flat = np.array([t for tr in tracks for t in tr], np.int32)
    else:
        buf = _Buffer(path)
        (n,) = buf.take(_COUNT, "the point count")
        for i in range(n):
            pid, x, y, z, r, g, b, e, k = buf.take(_POINT, lambda: f"point {i} of {n}")
            ids.append(pid), xyz.append((x, y, z)), rgb.append((r, g, b)), err.append(e), lengths.append(k)
            tracks.append(buf.array("<i4", 2 * k, lambda: f"the track of point {pid}"))
        buf.finish()
        flat = np.concatenate(tracks) if tracks else np.zeros(0, np.int32)
    return ColmapPoints(np.array(ids, np.int64), np.array(xyz, np.float64).reshape(-1, 3),
                        np.array(rgb, np.uint8).reshape(-1, 3), np.array(err, np.float64),
                        np.array(lengths, np.int64), flat.reshape(-1, 2))


def _f(x) -> str:
    return repr(float(x))  # shortest text that reads back to the same double


def write_cameras(path, cameras: dict[int, ColmapCamera]):
    """{camera_id: ColmapCamera} -> cameras.bin or cameras.txt (by suffix)."""
    path = Path(path)
    for cid, c in cameras.items():
        _check_camera(ColmapCamera(cid, check_model(c.model, path, f"camera {cid}"), c.width, c.height,
                                   np.asarray(c.params, np.float64)), path, f"camera {cid}")
    if path.suffix == ".txt":
        rows = [f"{cid} {c.model} {c.width} {c.height} {' '.join(map(_f, c.params))}" for cid, c in cameras.items()]
        head = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
                f"# Number of cameras: {len(cameras)}"]
        path.write_text("\n".join(head + rows) + "\n", encoding="utf-8")
        return
    out = [_COUNT.pack(len(cameras))]
    for cid, c in cameras.items():
        out += [_CAMERA.pack(cid, MODEL_IDS[c.model], c.width, c.height), np.asarray(c.params, "<f8").tobytes()]
    path.write_bytes(b"".join(out))


def write_images(path, images: dict[int, ColmapImage]):
    """{image_id: ColmapImage} -> images.bin or images.txt (by suffix)."""
    path = Path(path)
    if path.suffix == ".txt":
        mean = np.mean([len(im.point3d_ids) for im in images.values()]) if images else 0.0
        rows = ["# Image list with two lines of data per image:",
                "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME", "#   POINTS2D[] as (X, Y, POINT3D_ID)",
                f"# Number of images: {len(images)}, mean observations per image: {mean}"]
        for iid, im in images.items():
            rows.append(" ".join([str(iid), *map(_f, im.qvec), *map(_f, im.tvec), str(im.camera_id), im.name]))
            rows.append(" ".join(f"{_f(x)} {_f(y)} {int(p)}" for (x, y), p in zip(im.xys, im.point3d_ids)))
        path.write_text("\n".join(rows) + "\n", encoding="utf-8")
        return
    out = [_COUNT.pack(len(images))]
    for iid, im in images.items():
        rec = np.concatenate([np.asarray(im.xys, "<f8").reshape(-1, 2),
                              np.asarray(im.point3d_ids, "<i8").view("<f8")[:, None]], 1)
        out += [_IMAGE.pack(iid, *map(float, im.qvec), *map(float, im.tvec), im.camera_id),
                im.name.encode("utf-8") + b"\0", _COUNT.pack(len(rec)), rec.tobytes()]
    path.write_bytes(b"".join(out))


def write_points3d(path, points: ColmapPoints):
    """ColmapPoints -> points3D.bin or points3D.txt (by suffix)."""
    path = Path(path)
    starts = np.concatenate([[0], np.cumsum(points.track_lengths)]).astype(np.int64)
    tracks = np.asarray(points.tracks, np.int32).reshape(-1, 2)
    if path.suffix == ".txt":
        mean = float(np.mean(points.track_lengths)) if len(points) else 0.0
        rows = ["# 3D point list with one line of data per point:",
                "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
                f"# Number of points: {len(points)}, mean track length: {mean}"]
        for i in range(len(points)):
            tr = " ".join(map(str, tracks[starts[i]:starts[i + 1]].reshape(-1).tolist()))
            rows.append(" ".join([str(int(points.ids[i])), *map(_f, points.xyz[i]),
                                  *map(str, points.rgb[i].tolist()), _f(points.error[i]), tr]).rstrip())
        path.write_text("\n".join(rows) + "\n", encoding="utf-8")
        return
    out = [_COUNT.pack(len(points))]
    for i in range(len(points)):
        out += [_POINT.pack(int(points.ids[i]), *map(float, points.xyz[i]), *map(int, points.rgb[i]),
                            float(points.error[i]), int(points.track_lengths[i])),
                tracks[starts[i]:starts[i + 1]].astype("<i4").tobytes()]
    path.write_bytes(b"".join(out))


def model_file(model_dir, name: str) -> Path:
    """model_dir/name.bin, else model_dir/name.txt, else DataError."""
    model_dir = Path(model_dir)
    for ext in (".bin", ".txt"):
        if (model_dir / f"{name}{ext}").is_file():
            return model_dir / f"{name}{ext}"
    raise data_error(model_dir, f"no {name}.bin or {name}.txt in this COLMAP model folder")


def qvec_to_rotmat(q) -> np.ndarray:
    """COLMAP quaternion (w, x, y, z), normalised here -> [3, 3] rotation."""
    q = np.asarray(q, np.float64)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def nerfstudio_intrinsics(cam: ColmapCamera) -> dict:
    """A camera's transforms.json keys, as nerfstudio's ns-process-data writes them: w, h, fl_x, fl_y, cx, cy,
    the model's distortion keys and camera_model (PINHOLE, OPENCV or OPENCV_FISHEYE)."""
    p = [float(v) for v in cam.params]
    if cam.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx, fy, cx, cy, rest = p[0], p[0], p[1], p[2], p[3:]
    else:
        fx, fy, cx, cy, rest = p[0], p[1], p[2], p[3], p[4:]
    out = {"w": cam.width, "h": cam.height, "fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy}
    if cam.model == "OPENCV_FISHEYE":
        return {**out, **dict(zip(("k1", "k2", "k3", "k4"), rest)), "camera_model": "OPENCV_FISHEYE"}
    if cam.model == "OPENCV":
        return {**out, **dict(zip(("k1", "k2", "p1", "p2"), rest)), "camera_model": "OPENCV"}
    k = (rest + [0.0, 0.0])[:2]
    return {**out, "k1": k[0], "k2": k[1], "p1": 0.0, "p2": 0.0,
            "camera_model": "PINHOLE" if cam.model.endswith("PINHOLE") else "OPENCV"}


OUTLIER_POINTS = 2  # the nearest and farthest points a view sees that its bounds always leave out
STRAY_FENCE = 3.0  # a view's point is stray beyond this many interquartile ranges of its log depths (Tukey's far out)


def view_depth_bounds(images: dict[int, ColmapImage], points: ColmapPoints, min_points: int = 5) -> dict:
    """{image_id: (near, far)}: np.percentile's (linear) 0.1 / 99.9 percentiles of the positive camera z
    (R(qvec) X + t) of the points whose track holds the image (once each), where at least min_points are
    and near < far. The percentiles' ranks are kept OUTLIER_POINTS from either end, or as many as the view's
    stray points if more: those whose log depth lies over STRAY_FENCE interquartile ranges (and a factor of
    2) outside its quartiles. A model of a few hundred points a view (COLMAP on small photos) has stray
    points a few units from a camera, which the 0.1 percentile would take for the near bound (fern
    images_16: 6.2, or 0.9 with three strays, against 17-19 for the other views), and NDC's near plane is the
    smallest near bound. Vectorised over the track entries; entries naming an absent image are ignored."""
    ids, tracks, m = np.array(sorted(images), np.int64), np.asarray(points.tracks, np.int64).reshape(-1, 2), len(points)
    if not len(ids) or not len(tracks):
        return {}
    row = np.minimum(np.searchsorted(ids, tracks[:, 0]), len(ids) - 1)
    keep = ids[row] == tracks[:, 0]
    pair = np.sort(row[keep] * m + np.repeat(np.arange(m), points.track_lengths)[keep])
    pair = pair[np.append(True, pair[1:] != pair[:-1])[:len(pair)]]  # = np.unique, ~20x faster (numpy 2.4)
    row, owner = pair // m, pair % m
    rz = np.stack([np.append(qvec_to_rotmat(images[i].qvec)[2], images[i].tvec[2]) for i in ids])  # [I, 4]
    z = np.einsum("ij,ij->i", rz[row, :3], points.xyz[owner]) + rz[row, 3]
    front = np.isfinite(z) & (z > 0)
    row, z = row[front], z[front]
    order = np.argsort(z)
    order = order[np.argsort(row[order], kind="stable")]  # by row, then z (= np.lexsort, 2x faster)
    row, z = row[order], z[order]
    n = np.bincount(row, minlength=len(ids))
    have = np.flatnonzero(n >= max(min_points, 2 * OUTLIER_POINTS + 1))
    last = n[have] - 1
    first = (np.cumsum(n) - n)[have]

    def at_ranks(values, at):  # np.percentile's linear interpolation at fractional ranks `at` of each view
        lo = np.floor(at).astype(np.int64)
        a, b = values[first + lo], values[first + np.minimum(lo + 1, last)]
        return a + (b - a) * (at - lo)

    log_z = np.log(z)
    q1, q3 = at_ranks(log_z, np.stack([0.25 * last, 0.75 * last]))
    spread = np.maximum(STRAY_FENCE * (q3 - q1), np.log(2.0))
    fence_lo, fence_hi = np.full(len(ids), -np.inf), np.full(len(ids), np.inf)
    fence_lo[have], fence_hi[have] = q1 - spread, q3 + spread
    strays_near = np.bincount(row, weights=log_z < fence_lo[row], minlength=len(ids))[have]
    strays_far = np.bincount(row, weights=log_z > fence_hi[row], minlength=len(ids))[have]
    at = np.stack([np.maximum(0.001 * last, np.maximum(OUTLIER_POINTS, strays_near)),
                   np.minimum(0.999 * last, last - np.maximum(OUTLIER_POINTS, strays_far))])  # [2, K]
    near, far = at_ranks(z, np.clip(at, 0, last))
    return {int(ids[k]): (float(x), float(y)) for k, x, y in zip(have, near, far) if x < y}


def colmap_to_transforms(model_dir, images_dir, *, relative_to=None, points: ColmapPoints | None = None) -> dict:
    """A COLMAP model folder (cameras and images, .bin or .txt) -> nerfstudio-style transforms.json dict.

    transform_matrix: OpenGL camera-to-world, i.e. inv([R | t]) with the camera's y and z axes negated; the
    world frame is COLMAP's (nerfstudio's optional world axis swap is not applied). Intrinsics are top-level
    when every image shares one camera, else per frame. file_path: posix path of images_dir/NAME relative to
    relative_to (default images_dir's parent, where transforms.json belongs). Frames sorted by name.
    depth_bounds (view_depth_bounds of points, default the model's points3D) go on every frame when every
    image has them, else on none, so that the dict always loads (the loader refuses a partial set).
    """
    model_dir, images_dir = Path(model_dir), Path(images_dir)
    cam_path, img_path = model_file(model_dir, "cameras"), model_file(model_dir, "images")
    cameras, images = read_cameras(cam_path), read_images(img_path)
    if not images:
        raise data_error(img_path, "no registered images")
    missing = [im.name for im in images.values() if not (images_dir / im.name).is_file()]
    if missing:
        more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        raise data_error(images_dir, f"{len(missing)} image(s) of {img_path.name} not found: "
                                     f"{', '.join(missing[:5])}{more}")
    used = sorted({im.camera_id for im in images.values()})
    for im in images.values():
        if im.camera_id not in cameras:
            raise data_error(img_path, f"image {im.name} uses camera {im.camera_id}, absent from {cam_path.name}")
        if not (np.isfinite(im.qvec).all() and np.isfinite(im.tvec).all() and np.linalg.norm(im.qvec) > 1e-12):
            raise data_error(img_path, f"image {im.name} has a non-finite or zero pose")
    intr = {cid: nerfstudio_intrinsics(cameras[cid]) for cid in used}
    if points is None and any((model_dir / f"points3D{e}").is_file() for e in (".bin", ".txt")):
        points = read_points3d(model_file(model_dir, "points3D"))
    bounds = view_depth_bounds(images, points) if points is not None else {}
    bounds = bounds if len(bounds) == len(images) else {}
    root = os.path.abspath(relative_to if relative_to is not None else images_dir.parent)
    frames = []
    for im in sorted(images.values(), key=lambda im: im.name):
        w2c = np.eye(4)
        w2c[:3, :3], w2c[:3, 3] = qvec_to_rotmat(im.qvec), im.tvec
        c2w = np.linalg.inv(w2c)
        c2w[:3, 1:3] *= -1  # OpenCV camera axes (y down, z forward) -> OpenGL (y up, z backward)
        rel = Path(os.path.relpath(os.path.abspath(images_dir / im.name), root)).as_posix()
        frame = {"file_path": rel, "transform_matrix": c2w.tolist(), "colmap_im_id": im.image_id}
        if bounds:
            frame["depth_bounds"] = list(bounds[im.image_id])
        frames.append({**frame, **intr[im.camera_id]} if len(used) > 1 else frame)
    out = dict(intr[used[0]]) if len(used) == 1 else {}
    models = {v["camera_model"] for v in intr.values()}
    if len(models) == 1:
        out["camera_model"] = models.pop()
    return {**out, "frames": frames}
