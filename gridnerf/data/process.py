"""Photographs -> camera poses with the `colmap` program, and the similarity alignment that compares recovered
cameras with known ones.

process_images(IMAGES, DIR) runs colmap's feature_extractor (one camera for every photo, SIFT on the CPU
unless colmap was built with CUDA and a GPU is there), exhaustive_matcher or sequential_matcher and mapper
into DIR/colmap/ (database.db, sparse/0: the largest model when the mapper made several, one STAGE.log a
stage), then writes DIR/transforms.json (gridnerf.data.capture.capture_transforms: image paths relative to
DIR, pointing into IMAGES). Everything is built in a hidden sibling folder and renamed into place at the end:
a failure never leaves a half-written DIR; a colmap stage that fails keeps its logs in DIR.colmap-failed/,
which its DataError names. An existing DIR may hold other things (IMAGES itself, say): only its colmap/ and
transforms.json are replaced, and only with force. IMAGES outside DIR is reached through the relative
symlink DIR/images (gridnerf.data.capture.image_link: the loaders read only inside a dataset's folder).
"""
from __future__ import annotations

import contextlib
import os
import shlex
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DataError
from .blender import IMAGE_EXTENSIONS, data_error
from .capture import capture_transforms, describe_model, image_link, make_image_link, write_transforms
from .colmap import SUPPORTED_MODELS, read_images

INSTALL = ("install COLMAP (Debian/Ubuntu: apt-get install colmap; elsewhere: conda install -c conda-forge colmap) "
           "or pass --colmap PATH")
MATCHERS = ("exhaustive", "sequential")
STAGES = ("feature_extractor", "matcher", "mapper")
FAILED_SUFFIX = ".colmap-failed"


class ColmapStageFailed(DataError):
    """A colmap stage that failed: stage, its log file (where the logs are now), why (the log's last lines)."""

    def __init__(self, stage: str, log: Path, why: str):
        self.stage, self.log, self.why = stage, Path(log), why
        super().__init__(f"colmap {stage} failed: {why} (its log: {log})")

    def moved(self, folder: Path) -> "ColmapStageFailed":
        return ColmapStageFailed(self.stage, Path(folder) / self.log.name, self.why)


@dataclass
class ColmapRun:
    """What run_colmap made: the model folder kept, registered / given photos, models made, seconds a stage."""

    model_dir: Path
    registered: int
    photos: int
    models: int
    seconds: dict[str, float] = field(default_factory=dict)


def find_colmap(path=None) -> str:
    """The colmap executable: `path` (an executable file) or `colmap` on PATH; else DataError saying how to
    install it."""
    if path is not None:
        p = Path(path)
        if not (p.is_file() and os.access(p, os.X_OK)):
            raise data_error(p, "--colmap is not an executable file")
        return str(p)
    found = shutil.which("colmap")
    if found is None:
        raise DataError(f"the colmap program is not on PATH: {INSTALL}")
    return found


def colmap_uses_gpu(exe: str) -> bool:
    """True when this colmap was built with CUDA and a CUDA device is there (its SIFT then runs on the GPU;
    a build without CUDA would try an OpenGL context, which a headless machine has not)."""
    try:
        text = subprocess.run([exe, "help"], capture_output=True, text=True, timeout=60, env=colmap_env()).stdout
    except (OSError, subprocess.SubprocessError):
        return False
    if "with CUDA" not in text:
        return False
    import torch

    return torch.cuda.is_available()


def colmap_env() -> dict:
    return {**os.environ, "QT_QPA_PLATFORM": "offscreen"}  # colmap links Qt: no display needed


def photo_files(folder) -> list[Path]:
    """The image files under folder (subfolders too, as colmap reads them), sorted; DataError for none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise data_error(folder, "images folder not found")
    files = sorted(p for p in folder.rglob("*") if p.suffix in IMAGE_EXTENSIONS and p.is_file()
                   and not any(part.startswith(".") for part in p.relative_to(folder).parts))
    if len(files) < 2:
        raise data_error(folder, f"holds {len(files)} photographs ({', '.join(IMAGE_EXTENSIONS[::2])}); "
                                 "structure from motion needs overlapping photos of one scene, a few dozen at best")
    return files


def log_tail(log: Path, lines: int = 3, width: int = 300) -> str:
    """The last non-empty lines of a log (but its first, the command line) joined by ' | ', at most `width`
    characters."""
    try:
        text = log.read_text(errors="replace").splitlines()[1:]
    except OSError:
        return "(no log)"
    tail = " | ".join(" ".join(ln.split()) for ln in [ln for ln in text if ln.strip()][-lines:]) or "(no output)"
    return tail if len(tail) <= width else "..." + tail[-width:]


def run_stage(exe: str, stage: str, options: dict, log: Path) -> float:
    """`colmap STAGE --KEY VALUE ...` with its output in log (the command line first); seconds taken.
    ColmapStageFailed when it exits non-zero."""
    cmd = [exe, stage] + [a for k, v in options.items() for a in (f"--{k}", str(v))]
    start = time.perf_counter()
    with open(log, "w", encoding="utf-8") as f:
        f.write(f"$ {shlex.join(cmd)}\n")
        f.flush()
        rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=colmap_env()).returncode
    if rc != 0:
        code = f"signal {-rc}" if rc < 0 else f"exit status {rc}"
        raise ColmapStageFailed(stage, log, f"{code}; its last lines: {log_tail(log)}")
    return time.perf_counter() - start


def keep_largest_model(sparse: Path, log: Path) -> tuple[Path, int, int]:
    """(sparse/0, its registered images, models there) after renaming the model with the most registered
    images to sparse/0 (and sparse/0 to that model's old name)."""
    models = sorted(d for d in sparse.iterdir() if d.is_dir() and (d / "images.bin").is_file()) if sparse.is_dir() else []
    if not models:
        raise ColmapStageFailed("mapper", log, "it reconstructed no model: the photos share too few matched features "
                                               "(take them closer together, with more overlap and texture)")
    counts = {d: len(read_images(d / "images.bin")) for d in models}
    best = max(models, key=lambda d: (counts[d], d.name == "0"))
    first = sparse / "0"
    if best != first:
        aside = sparse / ".swap"
        if first.exists():
            first.rename(aside)
        best.rename(first)
        if aside.exists():
            aside.rename(best)
    return first, counts[best], len(models)


def check_options(matcher: str = "exhaustive", camera_model: str = "OPENCV", **_) -> None:
    if matcher not in MATCHERS:
        raise DataError(f"--matcher must be one of {', '.join(MATCHERS)}, not {matcher!r}")
    if camera_model not in SUPPORTED_MODELS:
        raise DataError(f"--camera-model must be one of {', '.join(SUPPORTED_MODELS)}, not {camera_model!r}")


def run_colmap(images, work, *, matcher: str = "exhaustive", camera_model: str = "OPENCV", exe: str = "colmap",
               max_image_size: int | None = None, threads: int | None = None, progress=print) -> ColmapRun:
    """The three colmap stages on the photos in `images` into the folder `work` (see the module docstring);
    progress(line) is told each stage as it starts."""
    images, work = Path(images).resolve(), Path(work)
    check_options(matcher, camera_model)
    photos = len(photo_files(images))
    work.mkdir(parents=True, exist_ok=True)
    db, sparse = work / "database.db", work / "sparse"
    gpu = int(colmap_uses_gpu(exe))
    n = -1 if threads is None else int(threads)
    extract = {"database_path": db, "image_path": images, "ImageReader.camera_model": camera_model,
               "ImageReader.single_camera": 1, "SiftExtraction.use_gpu": gpu, "SiftExtraction.num_threads": n}
    if max_image_size is not None:
        extract["SiftExtraction.max_image_size"] = int(max_image_size)
    match = {"database_path": db, "SiftMatching.use_gpu": gpu, "SiftMatching.num_threads": n}
    sparse.mkdir(exist_ok=True)
    mapper = {"database_path": db, "image_path": images, "output_path": sparse, "Mapper.num_threads": n,
              "Mapper.ba_global_function_tolerance": 1e-6}
    steps = [("feature_extractor", extract, f"features of {photos} photos"),
             (f"{matcher}_matcher", match, "matching them"), ("mapper", mapper, "poses and points")]
    seconds = {}
    for i, (stage, options, what) in enumerate(steps, 1):
        progress(f"[{i}/3] colmap {stage}: {what} ...")
        seconds[stage] = run_stage(exe, stage, options, work / f"{stage}.log")
    model, registered, models = keep_largest_model(sparse, work / "mapper.log")
    return ColmapRun(model, registered, photos, models, seconds)


@dataclass
class Processed:
    """process_images' result: the transforms.json written, the run, the import summary line and the link to
    the photographs (None when they are inside the output folder)."""

    transforms: Path
    run: ColmapRun
    summary: str
    link: Path | None = None


def check_out(out: Path, force: bool) -> None:
    """DataError when out is a file, or already holds colmap/ or transforms.json and force is off."""
    if out.exists() and not out.is_dir():
        raise data_error(out, "--out exists and is not a folder")
    there = [n for n in ("colmap", "transforms.json") if (out / n).exists()]
    if there and not force:
        raise data_error(out, f"already holds {' and '.join(there)} (an earlier run?): pass --force to replace "
                              "them, or choose another --out")


def keep_failed_logs(work: Path, out: Path) -> Path:
    """Move the *.log files of work into out's sibling DIR.colmap-failed (replacing the logs of an earlier
    failure there); that folder."""
    dest = out.parent / f"{out.name}{FAILED_SUFFIX}"
    if dest.is_dir() and all(p.suffix == ".log" and p.is_file() for p in dest.iterdir()):
        shutil.rmtree(dest)
    elif dest.exists():  # not one of ours: leave it alone
        dest = Path(tempfile.mkdtemp(prefix=f"{out.name}{FAILED_SUFFIX}-", dir=out.parent))
    dest.mkdir(exist_ok=True)
    for log in sorted(work.glob("*.log")):
        shutil.move(str(log), dest / log.name)
    return dest


def process_images(images, out, *, colmap=None, force: bool = False, progress=print, **options) -> Processed:
    """Photographs in `images` -> out/colmap/ and out/transforms.json (see the module docstring); colmap: the
    program (default: colmap on PATH); options: run_colmap's (matcher, camera_model, max_image_size, threads)."""
    images, out = Path(images), Path(out)
    photo_files(images)
    check_options(**options)
    exe = find_colmap(colmap)
    base, inner = os.path.abspath(images), os.path.abspath(out)
    if inner != base and os.path.commonpath([base, inner]) == base:
        raise data_error(out, f"--out lies inside IMAGES {images}, where colmap reads every photo: choose a folder "
                              "beside it (or IMAGES' parent)")
    check_out(out, force)
    link = image_link(images, out, replace=force)
    made = [p for p in [out.parent, *out.parent.parents] if not p.exists()]
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.process-", dir=out.parent))
    mask = os.umask(0)
    os.umask(mask)
    os.chmod(work, 0o777 & ~mask)  # mkdtemp makes 0700: out gets a plain mkdir's permissions
    try:
        try:
            run = run_colmap(images, work / "colmap", exe=exe, progress=progress, **options)
        except ColmapStageFailed as e:
            raise e.moved(keep_failed_logs(work / "colmap", out)) from None
        meta = capture_transforms(run.model_dir, images, out / "transforms.json", link)
        summary = describe_model(run.model_dir, meta)
        write_transforms(work / "transforms.json", meta)
        if not out.exists():
            if link is not None:
                make_image_link(work / link.name, images, seen_from=out)
            work.rename(out)
        else:
            check_out(out, force)  # again: another process may have written there meanwhile
            if (out / "colmap").exists():
                (out / "colmap").rename(work / "replaced-colmap")
            (work / "colmap").rename(out / "colmap")
            if link is not None:
                make_image_link(link, images)
            os.replace(work / "transforms.json", out / "transforms.json")
            shutil.rmtree(work, ignore_errors=True)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        for p in made:  # the parents made for out, innermost first, if still empty
            with contextlib.suppress(OSError):
                p.rmdir()
        raise
    return Processed(out / "transforms.json", ColmapRun(out / "colmap" / "sparse" / "0", run.registered, run.photos,
                                                        run.models, run.seconds), summary, link)


# --------------------------------------------------------------------------- similarity alignment

def umeyama(src, dst, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity (s, R [3, 3], t [3]) minimising sum |dst_i - (s R src_i + t)|^2 over points src, dst
    [N, 3] (Umeyama 1991: the SVD of the cross-covariance, a reflection refused); s = 1 without with_scale."""
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"umeyama needs two [N, 3] arrays with N >= 3, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var = float((xs ** 2).sum()) / len(src)
    if var <= 1e-300:
        raise ValueError("umeyama: the source points all coincide")
    u, d, vt = np.linalg.svd(xd.T @ xs / len(src))
    sign = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2] = -1.0
    rot = u @ np.diag(sign) @ vt
    s = float((d * sign).sum()) / var if with_scale else 1.0
    return s, rot, mu_d - s * rot @ mu_s


def aligned_residuals(src, dst) -> tuple[np.ndarray, tuple[float, np.ndarray, np.ndarray]]:
    """(|s R src_i + t - dst_i| [N], (s, R, t)) after umeyama(src, dst)."""
    s, rot, t = umeyama(src, dst)
    moved = s * np.asarray(src, np.float64) @ rot.T + t
    return np.linalg.norm(moved - np.asarray(dst, np.float64), axis=1), (s, rot, t)
