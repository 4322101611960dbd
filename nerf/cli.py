"""Command-line entry points (console scripts declared in pyproject.toml).

The contract (kept stable; documented in the README)::

    nerf-train CONFIG.yaml [--out RUN_DIR] [--resume] [key.sub=value ...]
    nerf-train RUN_DIR --resume [key.sub=value ...]       (CONFIG may be a run folder)
    nerf-eval RUN_DIR [--split test] [--max-views N] [--video-frames N]
    nerf-quickstart [--out RUN_DIR] [--minutes M] [--data DATA_DIR]

Exit status: 0 on success, 2 on bad input (a one-line ``PROG: error: ...`` on stderr, naming the
file and the problem, and no traceback), 130 when Ctrl-C stopped training (after a checkpoint was
written; ``--resume`` continues it).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

__all__ = ["bench_main", "eval_main", "make_scene_main", "quickstart_main", "train_main"]

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130

_REPO = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = _REPO / "configs" / "train" / "cpu.yaml"
DEFAULT_SCENE = _REPO / "configs" / "scenes" / "blob.yaml"


def _user_errors() -> tuple[type[BaseException], ...]:
    from .config import ConfigError
    from .data import DatasetError
    from .io import ImageReadError
    from .train import RunFolderError

    errors: list[type[BaseException]] = [ConfigError, DatasetError, ImageReadError, RunFolderError]
    try:
        from .scene import DatasetError as SceneDatasetError
        from .scene import SceneError

        errors += [SceneError, SceneDatasetError]
    except ImportError:  # the scene package is optional for training
        pass
    return tuple(errors)


def _fail(prog: str, error: BaseException) -> int:
    message = " ".join(str(error).split()) or type(error).__name__
    print(f"{prog}: error: {message}", file=sys.stderr)
    return EXIT_USAGE


def _run(prog: str, body: Callable[[], int]) -> int:
    """Runs ``body``, mapping bad input to exit status 2 and Ctrl-C to 130."""
    try:
        return body()
    except _user_errors() as error:
        return _fail(prog, error)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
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
    parser.add_argument("config", help="YAML config (configs/train/*.yaml) or a run folder")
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
    from .config import ConfigError

    config = Path(args.config)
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
        from .config import load_config
        from .train import train

        config_path, out = _resolve_train_args(args)
        config = load_config(config_path, args.overrides)
        result = train(config, out, resume=args.resume)
        if result.status == "interrupted":
            print(
                f"nerf-train: stopped at step {result.step}; continue with: "
                f"nerf-train {out} --resume",
                file=sys.stderr,
            )
            return EXIT_INTERRUPTED
        val = "" if result.val_psnr is None else f", validation PSNR {result.val_psnr:.2f} dB"
        print(
            f"nerf-train: {result.step} steps in {result.elapsed:.0f} s{val}; run folder {out}",
            file=sys.stderr,
        )
        return 0

    return _run("nerf-train", body)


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


def _print_report(report: dict) -> None:
    mean = report["mean"]
    print(
        f"{report['split']}: PSNR {mean['psnr']:.2f} dB, SSIM {mean['ssim']:.4f} over "
        f"{report['n_views']} views (best constant colour: "
        f"{report['baseline_constant_colour_psnr']:.2f} dB"
        + (
            ""
            if report.get("noise_ceiling_psnr") is None
            else f", ground-truth noise ceiling: {report['noise_ceiling_psnr']:.2f} dB"
        )
        + f"); report {report['path']}"
    )


def eval_main(argv: Sequence[str] | None = None) -> int:
    """``nerf-eval RUN_DIR [--split test]``: writes ``metrics.json`` into the run folder."""
    args = _eval_parser().parse_args(argv)

    def body() -> int:
        from .evaluate import evaluate_run

        report = evaluate_run(
            args.run_dir,
            args.split,
            max_views=args.max_views,
            video_frames=args.video_frames,
            progress=not args.quiet,
        )
        _print_report(report)
        return 0

    return _run("nerf-eval", body)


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
    parser.add_argument("--config", default=str(DEFAULT_CONFIG), help="training config")
    parser.add_argument("--scene", default=str(DEFAULT_SCENE), help="scene description")
    parser.add_argument(
        "overrides", nargs="*", metavar="key.sub=value", help="extra training config overrides"
    )
    return parser


def quickstart_main(argv: Sequence[str] | None = None) -> int:
    """``nerf-quickstart [--out RUN_DIR] [--minutes M]``."""
    args = _quickstart_parser().parse_intermixed_args(argv)

    def body() -> int:
        import shutil

        from .config import ConfigError, load_config
        from .evaluate import evaluate_run
        from .train import train

        if not args.minutes > 0:
            raise ConfigError(f"--minutes must be > 0, got {args.minutes}")
        data = Path(args.data)
        if (data / "transforms_train.json").is_file():
            print(f"nerf-quickstart: using the dataset in {data}", file=sys.stderr)
        else:
            from .scene import make_dataset

            print(f"nerf-quickstart: generating {args.scene} into {data}", file=sys.stderr)
            data.parent.mkdir(parents=True, exist_ok=True)
            make_dataset(args.scene, data)
        overrides = [
            f"data.path={data}",
            f"train.max_seconds={60.0 * args.minutes}",
            *args.overrides,
        ]
        config = load_config(args.config, overrides)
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
        report = evaluate_run(out)
        _print_report(report)
        print(
            f"nerf-quickstart: images in {out / 'eval' / report['split']}, curves in "
            f"{out / 'curves.png'}"
        )
        return 0

    return _run("nerf-quickstart", body)


# --------------------------------------------------------------------------------------------
# Commands implemented elsewhere
# --------------------------------------------------------------------------------------------


def make_scene_main(argv: Sequence[str] | None = None) -> int:
    """``nerf-make-scene``: see :mod:`nerf.scene.cli`."""
    from .scene import cli_main

    return cli_main(argv)


def bench_main(argv: Sequence[str] | None = None) -> int:
    """``nerf-bench``: delegates to ``nerf.bench.main`` when that module exists."""
    try:
        from .bench import main  # type: ignore[import-not-found]
    except ImportError:
        print("nerf-bench: error: nerf.bench is not available in this version", file=sys.stderr)
        return EXIT_USAGE
    return main(argv)
