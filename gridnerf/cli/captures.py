"""`gridnerf import colmap DIR --out transforms.json`: a COLMAP capture made elsewhere as a nerfstudio-style
transforms.json; `gridnerf process IMAGES --out DIR`: photographs -> poses with the colmap program, then the
same transforms.json (gridnerf.data.capture, gridnerf.data.process)."""
from __future__ import annotations

import sys
from pathlib import Path

from ..errors import GridNerfError
from .report import PROG, created


def register(sub) -> None:
    p = sub.add_parser("import", help="a capture made elsewhere (a COLMAP model) -> transforms.json",
                       description="Convert a capture made by another tool into a nerfstudio-style transforms.json "
                                   "that `gridnerf train --data` reads.")
    kinds = p.add_subparsers(dest="format", metavar="FORMAT")
    kinds.required = True
    c = kinds.add_parser("colmap", help="a COLMAP sparse model beside its images",
                         description="DIR: a capture folder (sparse/0, sparse or colmap/sparse/0 with cameras and "
                                     "images .bin/.txt, beside images/) or a model folder itself. Writes --out with "
                                     "image paths relative to its folder, the OpenGL camera convention, each "
                                     "camera's intrinsics and lens, and the scene box from the model's points.")
    c.add_argument("dir", metavar="DIR")
    c.add_argument("--out", required=True, metavar="FILE", help="the transforms.json to write")
    c.add_argument("--images", metavar="FOLDER", help="the photographs (default: DIR/images, or the images/ "
                                                      "beside a model folder)")
    c.add_argument("--force", action="store_true", help="replace --out if it exists")
    c.set_defaults(func=cmd_import_colmap)

    from ..data.colmap import SUPPORTED_MODELS
    from ..data.process import MATCHERS

    q = sub.add_parser("process", help="photographs -> camera poses (colmap) -> DIR/transforms.json",
                       description="Run COLMAP's structure from motion on a folder of photographs of one scene "
                                   "(feature_extractor, a matcher, mapper) into DIR/colmap/, then write "
                                   "DIR/transforms.json for `gridnerf train --data DIR`. Needs the colmap program.")
    q.add_argument("images", metavar="IMAGES", help="folder of the photographs (subfolders too)")
    q.add_argument("--out", required=True, metavar="DIR", help="output folder (may already hold IMAGES)")
    q.add_argument("--matcher", choices=MATCHERS, default="exhaustive",
                   help="exhaustive: every pair (up to a few hundred photos); sequential: neighbours in file name "
                        "order (video frames)")
    q.add_argument("--camera-model", choices=SUPPORTED_MODELS, default="OPENCV", metavar="MODEL",
                   help=f"the lens model of the one camera all photos share: {', '.join(SUPPORTED_MODELS)} "
                        "(default OPENCV)")
    q.add_argument("--colmap", metavar="PATH", help="the colmap program (default: colmap on PATH)")
    q.add_argument("--max-image-size", type=int, metavar="N",
                   help="features are found on photos shrunk to at most N pixels a side (colmap's default 3200)")
    q.add_argument("--force", action="store_true", help="replace DIR/colmap and DIR/transforms.json if there")
    q.set_defaults(func=cmd_process)


def cmd_import_colmap(args) -> int:
    from ..data.capture import (capture_transforms, describe_model, image_link, make_image_link, model_and_images,
                                write_transforms)

    out = Path(args.out)
    if out.is_dir():
        raise GridNerfError(f"{out}: --out is a folder; name the file to write, e.g. {out / 'transforms.json'}")
    if out.exists() and not args.force:
        raise GridNerfError(f"{out}: exists; pass --force to replace it")
    model, images = model_and_images(args.dir, args.images)
    link = image_link(images, out.parent, replace=args.force)
    meta = capture_transforms(model, images, out, link)
    summary = describe_model(model, meta)
    made = created()
    made.mkdir(out.parent)
    if link is not None:
        make_image_link(made.file(link), images)
    write_transforms(made.file(out), meta)
    made.keep()
    via = f"; {link} links to {images}" if link is not None else ""
    print(f"wrote {out}: {summary} (from {model}{via})")
    return 0


def cmd_process(args) -> int:
    from ..data.process import process_images

    if args.max_image_size is not None and args.max_image_size < 16:
        raise GridNerfError(f"--max-image-size must be at least 16 pixels, not {args.max_image_size}")
    threads = getattr(args, "threads", None)
    res = process_images(args.images, args.out, colmap=args.colmap, force=args.force,
                         progress=lambda line: print(line, flush=True), matcher=args.matcher,
                         camera_model=args.camera_model, max_image_size=args.max_image_size, threads=threads)
    run = res.run
    times = ", ".join(f"{stage} {s:.1f} s" for stage, s in run.seconds.items())
    models = f"; kept the largest of {run.models} models" if run.models > 1 else ""
    print(f"registered {run.registered} of {run.photos} photos in {sum(run.seconds.values()):.1f} s ({times}){models}")
    if run.registered < run.photos:
        print(f"{PROG}: warning: {run.photos - run.registered} photos were not registered (too few matches with the "
              "others); they are left out", file=sys.stderr)
    via = f"; {res.link} links to {args.images}" if res.link is not None else ""
    print(f"wrote {res.transforms}: {res.summary}{via}; train with: gridnerf train --data {args.out}")
    return 0
