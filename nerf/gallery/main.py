"""``nerf-gallery OUT``: check the arguments, render the figures, write the folder.

Bad input -- an unknown figure name, a bad ``--threads`` or ``--seed``, an ``OUT`` that is a
file or a non-empty folder without ``--overwrite`` -- is refused with a one-line
:class:`~nerf.errors.UserError` before anything is rendered. The figures are rendered in
memory and written into a hidden sibling folder that replaces ``OUT`` whole
(:func:`nerf.io.atomic_folder`): ``OUT`` is the previous gallery or the complete new one.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from tqdm.auto import tqdm

from nerf.errors import ConfigError, UserError
from nerf.io import atomic_folder
from nerf.runtime import environment_info
from nerf.schema import nearest

from .figure import SIZES, Figure, GalleryContext
from .figures import FIGURES
from .page import write_gallery

__all__ = ["gallery_parser", "make_gallery", "run"]

PROG = "nerf-gallery"


def gallery_parser() -> argparse.ArgumentParser:
    """The command line of ``nerf-gallery``."""
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Render the figures of the volume-rendering lecture from the scene presets: "
        "direct illumination vs. path tracing, path tracing with volume rendering, and the "
        "trackers at equal time with their relMSE; writes PNGs, index.html, index.md and "
        "gallery.json into OUT.",
    )
    parser.add_argument("out", metavar="OUT", help="output folder (replaced whole when done)")
    parser.add_argument(
        "--figures",
        default=",".join(FIGURES),
        help=f"comma-separated figures to render (default: all: {', '.join(FIGURES)})",
    )
    parser.add_argument(
        "--quick", action="store_true", help="a tiny version of every figure (seconds; tests)"
    )
    parser.add_argument("--seed", type=int, default=0, help="Monte Carlo seed (default: 0)")
    parser.add_argument(
        "--threads", type=int, default=1, help="torch threads of the path tracer (default: 1)"
    )
    parser.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    parser.add_argument("--quiet", action="store_true", help="no progress bars or summary")
    return parser


def _figure_names(text: str) -> list[str]:
    names = [name.strip() for name in text.split(",") if name.strip()]
    if not names:
        raise ConfigError(f"--figures names no figure; choose from {', '.join(FIGURES)}")
    for name in names:
        if name not in FIGURES:
            close = nearest(name, FIGURES)
            hint = f" (did you mean {close!r}?)" if close else ""
            raise ConfigError(
                f"--figures: no figure {name!r}{hint}; choose from {', '.join(FIGURES)}"
            )
    return list(dict.fromkeys(names))


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise UserError(f"{out}: the folder exists and is not empty; --overwrite replaces it")


def make_gallery(
    out: str | Path,
    *,
    figures: Sequence[str] | None = None,
    quick: bool = False,
    seed: int = 0,
    threads: int = 1,
    overwrite: bool = False,
    progress: bool = True,
    command: Sequence[str] | None = None,
) -> list[Figure]:
    """Renders the figures and writes the gallery folder ``out``.

    Args:
        out: the gallery folder; an existing non-empty one is replaced only with ``overwrite``.
        figures: names of :data:`~nerf.gallery.figures.FIGURES` (default: all), in page order.
        quick: the ``quick`` size (:data:`~nerf.gallery.figure.SIZES`) instead of ``default``.
        seed: the Monte Carlo seed of every render.
        threads: torch threads of the path tracer.
        overwrite: replace an existing ``out``.
        progress: progress bars (figures, and each render's paths).
        command: the command line to record in ``gallery.json``.

    Returns:
        The figures, with their linear renders (``Figure.renders``).

    Raises:
        UserError: bad arguments or ``out`` (nothing is rendered or written).
    """
    out = Path(out)
    names = _figure_names(",".join(figures)) if figures is not None else list(FIGURES)
    if threads < 1:
        raise ConfigError(f"--threads must be >= 1, got {threads}")
    if seed < 0:
        raise ConfigError(f"--seed must be >= 0, got {seed}")
    _check_out(out, overwrite)
    size_name = "quick" if quick else "default"
    context = GalleryContext(SIZES[size_name], seed=seed, threads=threads, progress=progress)
    started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    start = time.perf_counter()
    rendered: list[Figure] = []
    bar = tqdm(names, desc=PROG, unit="figure", disable=not progress, dynamic_ncols=True)
    for name in bar:
        bar.set_postfix_str(name)
        figure_start = time.perf_counter()
        figure = FIGURES[name](context)
        figure.seconds = time.perf_counter() - figure_start
        rendered.append(figure)
    bar.close()
    seconds = time.perf_counter() - start
    record = {
        "command": list(command) if command is not None else None,
        "size": size_name,
        "sizes": dataclasses.asdict(context.size),
        "seed": seed,
        "threads": threads,
        "figures_rendered": names,
        "started": started,
        "seconds": round(seconds, 3),
        "environment": environment_info(),
    }
    intro = (
        f"`nerf-gallery` ({size_name} size, seed {seed}, {threads} path-tracing thread"
        f"{'s' if threads > 1 else ''}): {len(rendered)} figures in {seconds:.0f} s on "
        f"{record['environment']['cpu']}. Numbers: spp = paths per pixel, seconds = path "
        "tracing time, relMSE as defined under each figure; all settings are in gallery.json."
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_folder(out) as folder:
        write_gallery(folder, rendered, record, intro)
    return rendered


def run(argv: Sequence[str] | None = None) -> int:
    """The command's body (``nerf.cli.gallery_main`` runs it under the CLI's error handling)."""
    args = gallery_parser().parse_args(argv)
    start = time.perf_counter()
    figures = make_gallery(
        args.out,
        figures=args.figures.split(","),
        quick=args.quick,
        seed=args.seed,
        threads=args.threads,
        overwrite=args.overwrite,
        progress=not args.quiet,
        command=[PROG, *(sys.argv[1:] if argv is None else argv)],
    )
    if not args.quiet:
        print(
            f"{PROG}: {len(figures)} figures in {time.perf_counter() - start:.0f} s; open "
            f"{Path(args.out) / 'index.html'}",
            file=sys.stderr,
        )
    return 0
