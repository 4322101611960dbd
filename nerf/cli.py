"""Command-line entry points (console scripts declared in pyproject.toml).

The contract (kept stable; documented in the README)::

    nerf-train CONFIG.yaml [--out RUN_DIR] [--resume] [key.sub=value ...]
    nerf-train RUN_DIR --resume [key.sub=value ...]       (CONFIG may be a run folder)
    nerf-eval RUN_DIR [--split test] [--max-views N] [--video-frames N]
    nerf-quickstart [--out RUN_DIR] [--minutes M] [--data DATA_DIR]
    nerf-make-scene SCENE OUT_DIR [--seed N] [--resolution N] [--spp N] [--overwrite]
    nerf-bench [DATASET ...] --configs NAMES --out DIR      (see nerf-bench --help)
    nerf-export RUN_DIR [--mesh OUT.ply|.obj|.glb] [--points OUT.ply] [--density OUT.npz]
                [--resolution N] [--level auto|opacity|SIGMA] [--crop] [--min-component N]
    nerf-gallery OUT [--figures NAMES] [--quick] [--seed N] [--overwrite]   (nerf.gallery)

CONFIG and SCENE are preset names (``nerf-train fast``) or files; see :mod:`nerf.resources`.
Under ``torchrun``, nerf-make-scene, nerf-train and nerf-eval run as one job of several
processes (:mod:`nerf.distributed`); the other commands refuse to.

Exit status: 0 on success; 2 on bad input -- a config, dataset, image or argument, or an output
path that cannot be written -- with a one-line ``PROG: error: ...`` on stderr naming the file and
the problem, no traceback, and nothing written; 3 when a run that started could not finish:
training diverged (non-finite losses) or an output failed part-way (disk full), the last
checkpoint kept; 130 when Ctrl-C stopped training (after a checkpoint was written; ``--resume``
continues it).
"""

from __future__ import annotations

import argparse
import errno
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from nerf import distributed
from nerf.errors import ConfigError, RunAborted, UserError
from nerf.resources import find_preset, preset_names

__all__ = [
    "bench_main",
    "eval_main",
    "export_main",
    "gallery_main",
    "make_scene_main",
    "quickstart_main",
    "train_main",
]

EXIT_USAGE = 2
EXIT_FAILED = 3
EXIT_INTERRUPTED = 130

_OUTPUT_ERRNOS = frozenset(
    getattr(errno, name)
    for name in ("ENOSPC", "EDQUOT", "EACCES", "EPERM", "ENOTDIR", "EISDIR", "EROFS", "EEXIST")
    if hasattr(errno, name)
)
"""OS errors that mean a path the user gave cannot be written (exit 2 before a run starts)."""

DEFAULT_CONFIG = "cpu"
"""The quick start's training preset (``configs/train/cpu.yaml``)."""
DEFAULT_SCENE = "blob"
"""The quick start's scene preset (``configs/scenes/blob.yaml``)."""


def _fail(prog: str, error: BaseException | str) -> int:
    message = " ".join(str(error).split()) or type(error).__name__
    print(f"{prog}: error: {message}", file=sys.stderr)
    return EXIT_USAGE


def _run(prog: str, body: Callable[[], int], *, sharded: bool = False) -> int:
    """Runs ``body``, mapping bad input and unwritable outputs to exit status 2, a run stopped
    part-way (:class:`~nerf.errors.RunAborted`) to 3 and Ctrl-C to 130.

    Under ``torchrun`` a ``sharded`` command joins the job (:func:`nerf.distributed.job`);
    others refuse to run as copies racing on one output. Rank 0 alone prints a job's error.
    """
    try:
        world_size = distributed.launched_world_size()
        if world_size > 1 and not sharded:
            raise UserError(
                f"{prog} does not run on several processes (WORLD_SIZE={world_size}); run it "
                "without torchrun (torchrun: nerf-make-scene, nerf-train, nerf-eval)"
            )
        with distributed.job():
            return body()
    except distributed.RankFailed as error:
        if not error.quiet:
            _fail(prog, error)
        return EXIT_FAILED if error.kind == "aborted" else EXIT_USAGE
    except UserError as error:
        return _fail(prog, error)
    except RunAborted as error:
        _fail(prog, error)
        return EXIT_FAILED
    except OSError as error:
        if error.errno not in _OUTPUT_ERRNOS:
            raise
        where = f"{error.filename}: " if error.filename else ""
        return _fail(prog, f"{where}{error.strerror}")
    except KeyboardInterrupt:
        print(f"{prog}: interrupted (finished files were left intact)", file=sys.stderr)
        return EXIT_INTERRUPTED


# --------------------------------------------------------------------------------------------
# nerf-train
# --------------------------------------------------------------------------------------------


def _train_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="nerf-train",
        description="Train a NeRF on a Blender-layout dataset. Every config key can be "
        "overridden as key.sub=value, e.g. data.path=/path/to/scene train.max_seconds=300.",
    )
    parser.add_argument(
        "config",
        help=f"a preset ({', '.join(preset_names('train'))}), a YAML config file or a run folder",
    )
    parser.add_argument("--out", help="run folder (default: runs/<config name>-<date-time>)")
    parser.add_argument(
        "--resume", action="store_true", help="continue the run in --out from its checkpoint.pt"
    )
    parser.add_argument(
        "overrides",
        nargs="*",
        metavar="key.sub=value",
        help="config overrides, applied after the file",
    )
    return parser


def _resolve_train_args(args: argparse.Namespace) -> tuple[Path, Path]:
    """The config file and run folder of a ``nerf-train`` call."""
    config = find_preset(args.config, "train")
    out = Path(args.out) if args.out else None
    if config.is_dir():
        if not (config / "config.yaml").is_file():
            raise ConfigError(f"{config}: a folder without config.yaml is neither config nor run")
        out = out or config
        config = config / "config.yaml"
    if out is None:
        if args.resume:
            raise ConfigError("--resume needs the run folder: --out RUN_DIR (or CONFIG = RUN_DIR)")
        out = Path("runs") / f"{config.stem}-{time.strftime('%Y%m%d-%H%M%S')}"
    return config, out


def train_main(argv: Sequence[str] | None = None) -> int:
    """``nerf-train CONFIG.yaml [--out RUN_DIR] [--resume] [key.sub=value ...]``."""
    args = _train_parser().parse_intermixed_args(argv)

    def body() -> int:
        from nerf.config import load_config
        from nerf.train import train

        # Every rank reads the config; a bad one is reported once (by rank 0) in a job.
        config_path, out = distributed.agree(lambda: _resolve_train_args(args), "reading args")
        config = distributed.agree(lambda: load_config(config_path, args.overrides), "config")
        result = train(config, out, resume=args.resume)
        if not distributed.current().is_main:  # rank 0 reports for the job
            return {"interrupted": EXIT_INTERRUPTED, "diverged": EXIT_FAILED}.get(result.status, 0)
        if result.status == "interrupted":
            world = distributed.current().world_size
            launcher = f"torchrun --nproc-per-node {world} --no-python " if world > 1 else ""
            print(
                f"nerf-train: stopped at step {result.step}; continue with: "
                f"{launcher}nerf-train {out} --resume",
                file=sys.stderr,
            )
            return EXIT_INTERRUPTED
        if result.status == "diverged":
            print(
                f"nerf-train: error: training diverged at step {result.step} (non-finite loss, "
                f"gradients or parameters); the last finite checkpoint is kept in {out}",
                file=sys.stderr,
            )
            return EXIT_FAILED
        val = "" if result.val_psnr is None else f", validation PSNR {result.val_psnr:.2f} dB"
        print(
            f"nerf-train: {result.step} steps in {result.elapsed:.0f} s{val}; run folder {out}",
            file=sys.stderr,
        )
        return 0

    return _run("nerf-train", body, sharded=True)


# --------------------------------------------------------------------------------------------
# nerf-eval
# --------------------------------------------------------------------------------------------


def _eval_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="nerf-eval",
        description="Render and score every view of a split of a trained run; writes "
        "RUN_DIR/metrics.json (metrics_<split>.json for other splits) and RUN_DIR/eval/<split>/.",
    )
    parser.add_argument("run_dir", help="run folder written by nerf-train")
    parser.add_argument("--split", default=None, help="split to evaluate (default: test)")
    parser.add_argument("--max-views", type=int, default=None, help="only the first N views")
    parser.add_argument(
        "--video-frames",
        type=int,
        default=None,
        help="frames of the orbit video (0: none; default from the config)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


def eval_main(argv: Sequence[str] | None = None) -> int:
    """``nerf-eval RUN_DIR [--split test]``: writes ``metrics.json`` into the run folder."""
    args = _eval_parser().parse_args(argv)

    def body() -> int:
        from nerf.evaluate import evaluate_run, report_summary

        progress = not args.quiet and distributed.current().is_main
        report = evaluate_run(
            args.run_dir,
            args.split,
            max_views=args.max_views,
            video_frames=args.video_frames,
            progress=progress,
        )
        if report:  # rank 0's (the other ranks rendered their share)
            print(report_summary(report))
        return 0

    return _run("nerf-eval", body, sharded=True)


# --------------------------------------------------------------------------------------------
# nerf-export
# --------------------------------------------------------------------------------------------


def _export_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="nerf-export",
        description="Export the geometry of a trained run: a coloured mesh (marching cubes of "
        "the density on a grid over the scene box), a coloured point cloud from the rendered "
        "depth of the test (or all) views, and/or the density grid.",
    )
    parser.add_argument("run_dir", help="run folder written by nerf-train")
    parser.add_argument("--mesh", metavar="OUT", help="mesh file: .ply, .obj or .glb")
    parser.add_argument("--points", metavar="OUT.ply", help="point cloud file (.ply)")
    parser.add_argument("--density", metavar="OUT.npz", help="density grid file (.npz)")
    parser.add_argument(
        "--resolution", type=int, default=256, help="grid points per axis (default: 256)"
    )
    parser.add_argument(
        "--level",
        default="auto",
        help="iso-level: auto (the density of one occupancy-marching step of opacity "
        "occupancy.grid.alpha_threshold), opacity (best silhouette match with the test views' "
        "ground-truth alpha) or a density in 1/scene unit (default: auto)",
    )
    parser.add_argument(
        "--crop", action="store_true", help="zero the density outside the run's occupancy grid"
    )
    parser.add_argument(
        "--min-component",
        type=int,
        default=0,
        metavar="FACES",
        help="remove connected mesh components of fewer faces (default: 0, keep all)",
    )
    parser.add_argument(
        "--split",
        default="test",
        help="views of the point cloud: test, val, train or all (default: test)",
    )
    parser.add_argument(
        "--min-opacity",
        type=float,
        default=0.5,
        help="point cloud: keep pixels of rendered opacity above this (default: 0.5)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    return parser


def export_main(argv: Sequence[str] | None = None) -> int:
    """``nerf-export RUN_DIR [--mesh OUT] [--points OUT.ply] [--density OUT.npz]``."""
    args = _export_parser().parse_args(argv)

    def body() -> int:
        from nerf.export import export_run

        export_run(
            args.run_dir,
            mesh=args.mesh,
            points=args.points,
            density=args.density,
            resolution=args.resolution,
            level=args.level,
            crop=args.crop,
            min_component=args.min_component,
            split=args.split,
            min_opacity=args.min_opacity,
            progress=not args.quiet,
            echo=(lambda message: None) if args.quiet else None,
        )
        return 0

    return _run("nerf-export", body)


# --------------------------------------------------------------------------------------------
# nerf-quickstart
# --------------------------------------------------------------------------------------------


def _quickstart_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="nerf-quickstart",
        description="End to end on the default scene: generate it, train the CPU config within "
        "a wall-clock budget, evaluate, and print where the report is.",
    )
    parser.add_argument("--out", default="runs/quickstart", help="run folder (replaced)")
    parser.add_argument("--minutes", type=float, default=4.0, help="training budget in minutes")
    parser.add_argument("--data", default="data/blob", help="where the scene is generated")
    parser.add_argument(
        "--config", default=DEFAULT_CONFIG, help="training preset or config file (default: cpu)"
    )
    parser.add_argument(
        "--scene", default=DEFAULT_SCENE, help="scene preset or description (default: blob)"
    )
    parser.add_argument(
        "overrides", nargs="*", metavar="key.sub=value", help="extra training config overrides"
    )
    return parser


def quickstart_main(argv: Sequence[str] | None = None) -> int:
    """``nerf-quickstart [--out RUN_DIR] [--minutes M]``."""
    args = _quickstart_parser().parse_intermixed_args(argv)

    def body() -> int:
        import shutil

        from nerf.config import load_config
        from nerf.evaluate import evaluate_run, report_summary
        from nerf.train import train

        if not args.minutes > 0:
            raise ConfigError(f"--minutes must be > 0, got {args.minutes}")
        data = Path(args.data)
        if (data / "transforms_train.json").is_file():
            print(f"nerf-quickstart: using the dataset in {data}", file=sys.stderr)
        else:
            from nerf.scene import make_dataset

            print(f"nerf-quickstart: generating {args.scene} into {data}", file=sys.stderr)
            data.parent.mkdir(parents=True, exist_ok=True)
            make_dataset(find_preset(args.scene, "scenes"), data)
        overrides = [
            f"data.path={data}",
            f"train.max_seconds={60.0 * args.minutes}",
            *args.overrides,
        ]
        config = load_config(find_preset(args.config, "train"), overrides)
        out = Path(args.out)
        if out.is_dir() and (out / "config.yaml").is_file():
            shutil.rmtree(out)  # a previous quickstart run: the command is meant to be re-run
        print(
            f"nerf-quickstart: training {args.config} for {args.minutes:g} min into {out}",
            file=sys.stderr,
        )
        result = train(config, out)
        if result.status == "interrupted":
            return EXIT_INTERRUPTED
        if result.status == "diverged":
            raise RunAborted(f"{out}: training diverged at step {result.step}; nothing to evaluate")
        report = evaluate_run(out)
        print(report_summary(report))
        print(
            f"nerf-quickstart: images in {out / 'eval' / report['split']}, curves in "
            f"{out / 'curves.png'}"
        )
        return 0

    return _run("nerf-quickstart", body)


# --------------------------------------------------------------------------------------------
# Commands implemented elsewhere
# --------------------------------------------------------------------------------------------


def _make_scene_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="nerf-make-scene",
        description="Render a procedural scene into a Blender-layout NeRF dataset "
        "(transforms_*.json, RGBA PNGs, linear/depth/normal EXRs, ground truth).",
    )
    parser.add_argument(
        "scene",
        help=f"a scene preset ({', '.join(preset_names('scenes'))}) or a scene description YAML",
    )
    parser.add_argument("out_dir", help="output folder (replaced atomically)")
    parser.add_argument("--seed", type=int, help="scene seed (overrides the file's `seed`)")
    parser.add_argument("--resolution", type=int, help="square image size in pixels")
    parser.add_argument("--spp", type=int, help="samples per pixel (path integrator)")
    backend = "who path traces (render.backend): ours or Mitsuba 3 (pip install '.[mitsuba]')"
    parser.add_argument("--backend", choices=("reference", "mitsuba"), help=backend)
    for split in ("train", "val", "test"):
        parser.add_argument(f"--{split}-views", type=int, metavar="N", help=f"{split} views")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset")
    parser.add_argument(
        "--layout",
        choices=("blender", "nerfstudio"),
        default="blender",
        help="camera files: transforms_{train,val,test}.json (blender, default) or one "
        "nerfstudio transforms.json with the splits listed in it",
    )
    parser.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="processes rendering views in parallel, one thread each (default: one per CPU "
        "core); the dataset is the same for any N",
    )
    parser.add_argument(
        "--threads",
        type=int,
        metavar="N",
        help="torch CPU threads outside the renders (ground truth; default: torch's choice)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    return parser


def make_scene_main(argv: Sequence[str] | None = None) -> int:
    """``nerf-make-scene SCENE OUT_DIR [--seed N] [--resolution N] [--spp N] [--overwrite]``.

    Ctrl-C returns 130 with any previous dataset intact (datasets are swapped in whole).
    """
    args = _make_scene_parser().parse_args(argv)

    def body() -> int:
        import torch

        from nerf.scene import make_dataset

        views = {
            split: getattr(args, f"{split}_views")
            for split in ("train", "val", "test")
            if getattr(args, f"{split}_views") is not None
        }
        if args.threads is not None:
            if args.threads < 1:
                raise ConfigError(f"--threads must be >= 1, got {args.threads}")
            torch.set_num_threads(args.threads)
        if args.workers is not None and args.workers < 1:
            raise ConfigError(f"--workers must be >= 1, got {args.workers}")
        start = time.perf_counter()
        out = make_dataset(
            find_preset(args.scene, "scenes"),
            args.out_dir,
            seed=args.seed,
            resolution=args.resolution,
            spp=args.spp,
            views=views or None,
            overwrite=args.overwrite,
            progress=not args.quiet and distributed.current().is_main,
            layout=args.layout,
            workers=args.workers,
            backend=args.backend,
        )
        if not args.quiet and distributed.current().is_main:
            print(
                f"nerf-make-scene: wrote {out} in {time.perf_counter() - start:.1f} s",
                file=sys.stderr,
            )
        return 0

    return _run("nerf-make-scene", body, sharded=True)


def bench_main(argv: Sequence[str] | None = None) -> int:
    """``nerf-bench``: see :mod:`nerf.bench`."""
    from nerf.bench import main

    return main(argv)


def gallery_main(argv: Sequence[str] | None = None) -> int:
    """``nerf-gallery OUT``: the lecture's figures; see :mod:`nerf.gallery`."""
    from nerf.gallery import run

    return _run("nerf-gallery", lambda: run(argv))
