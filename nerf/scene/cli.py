"""``nerf-make-scene SCENE.yaml OUT_DIR [--seed N] [--resolution N] [--spp N] [--overwrite]``."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence

import torch

from .dataset import DatasetError
from .description import SceneError
from .generate import make_dataset

__all__ = ["cli_main"]

PROG = "nerf-make-scene"


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Render a procedural scene into a Blender-layout NeRF dataset "
        "(transforms_*.json, RGBA PNGs, linear/depth/normal EXRs, ground truth).",
    )
    parser.add_argument("scene", help="scene description YAML (e.g. configs/scenes/blob.yaml)")
    parser.add_argument("out_dir", help="output folder (replaced atomically)")
    parser.add_argument("--seed", type=int, help="scene seed (overrides the file's `seed`)")
    parser.add_argument("--resolution", type=int, help="square image size in pixels")
    parser.add_argument("--spp", type=int, help="samples per pixel (path integrator)")
    for split in ("train", "val", "test"):
        parser.add_argument(
            f"--{split}-views", type=int, metavar="N", help=f"number of {split} views"
        )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    parser.add_argument(
        "--threads", type=int, metavar="N", help="torch CPU threads (default: torch's choice)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    return parser


def cli_main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``nerf-make-scene``; returns the exit status.

    User errors (a missing or invalid scene file, a bad override, an existing output) print one
    line on stderr and return 2; Ctrl-C returns 130 with the previous dataset intact.
    """
    args = _parser().parse_args(argv)
    views = {
        split: getattr(args, f"{split}_views")
        for split in ("train", "val", "test")
        if getattr(args, f"{split}_views") is not None
    }
    if args.threads is not None:
        if args.threads < 1:
            print(f"{PROG}: error: --threads must be >= 1, got {args.threads}", file=sys.stderr)
            return 2
        torch.set_num_threads(args.threads)
    start = time.perf_counter()
    try:
        out = make_dataset(
            args.scene,
            args.out_dir,
            seed=args.seed,
            resolution=args.resolution,
            spp=args.spp,
            views=views or None,
            overwrite=args.overwrite,
            progress=not args.quiet,
        )
    except (SceneError, DatasetError) as error:
        print(f"{PROG}: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; any previous dataset was left intact", file=sys.stderr)
        return 130
    if not args.quiet:
        print(f"{PROG}: wrote {out} in {time.perf_counter() - start:.1f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(cli_main())
