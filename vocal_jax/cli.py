"""The ``vocal-jax`` command: a thin layer over the library.

::

    vocal-jax synth   --out ROOT [--sequences 00 01 …] [--frames N] [--seed S] [--poses FILE] [--size 1241x376]
    vocal-jax prepare --data ROOT --cache DIR [--sequences …] [--workers K] [--size 224] [--crop 224] [--mode crop]
    vocal-jax train   [--config FILE|NAME[:ARG]] [--set KEY=VALUE …] [--out RUN_DIR] [--restart]
    vocal-jax eval    RUN_DIR [--data ROOT] [--sequences …] [--out DIR] [--step best|latest|N]
    vocal-jax eval    --results DIR --gt-poses DIR [--sequences …] [--out DIR]
    vocal-jax sweep   [--config …] [--set …] --fractions 0.2 0.4 0.6 0.8 1.0 [--out DIR]

Expected problems (bad files, bad config, a run folder of another config, a non-finite loss)
end with one line ``vocal-jax: error: …`` and exit status 2; anything else is a bug and keeps
its traceback.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

EXIT_USAGE = 2


def _size(text: str) -> tuple[int, int]:
    from vocal_jax.config import parse_size

    return parse_size(text)


def _add_synth(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synth", help="render KITTI-layout synthetic sequences", description="Render synthetic sequences in the KITTI odometry layout.")
    p.add_argument("--out", required=True, type=Path, help="dataset root to write (ROOT/sequences, ROOT/poses)")
    p.add_argument("--sequences", nargs="+", default=["00"], help="sequence names (default: 00)")
    p.add_argument("--frames", type=int, default=None, help="frames per sequence (default 200; with --poses: all poses)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--poses", type=Path, help="replay this KITTI pose file as the first sequence")
    p.add_argument("--size", default=(1241, 376), type=_size, help="image size WIDTHxHEIGHT (default 1241x376; intrinsics scale with it)")
    p.add_argument("--depth", action="store_true", help="also write depth maps (sequences/NN/depth/*.npy)")


def _add_prepare(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("prepare", help="compute the Farneback flow cache", description="Compute the flow and labels of every consecutive pair into a cache.")
    p.add_argument("--data", required=True, type=Path, help="KITTI-layout root")
    p.add_argument("--cache", required=True, type=Path, help="cache folder")
    p.add_argument("--sequences", nargs="+", help="sequences (default: every sequence with a pose file)")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="worker processes (default: all cores)")
    p.add_argument("--size", type=int, default=224, help="network input side (default 224)")
    p.add_argument("--crop", type=int, default=224, help="centre window side in source pixels (default 224)")
    p.add_argument("--mode", choices=("crop", "resize", "crop_resize"), default="crop", help="crop (SPEC default), resize, or crop then resize")


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train VOCAL (default: the built-in synthetic config)", description="Train the six-head VOCAL model.")
    p.add_argument("--config", default=None, help="config file or built-in name (synthetic, kitti), optionally NAME:ARG (e.g. kitti:runlocal)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="override a config value (repeatable)")
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/<config name>); an existing run of the same config resumes")
    p.add_argument("--restart", action="store_true", help="discard the run in --out and start over")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    _add_cluster(p)


def _add_cluster(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("multi-host (or set JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID)")
    g.add_argument("--coordinator", default=None, help="host:port of process 0")
    g.add_argument("--num-processes", type=int, default=None, help="number of processes")
    g.add_argument("--process-id", type=int, default=None, help="this process's id")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vocal-jax", description="VOCAL: Visual Odometry via ContrAstive Learning, in JAX.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    _add_synth(sub)
    _add_prepare(sub)
    _add_train(sub)
    try:
        from vocal_jax import evaluate  # noqa: F401  (eval and sweep register when present)

        evaluate.add_commands(sub)
    except ImportError:
        pass
    return parser


def _synth(args: argparse.Namespace) -> None:
    from vocal_jax.data import kitti
    from vocal_jax.data.synthetic import synthesize

    poses = kitti.read_poses(args.poses) if args.poses else None
    frames = args.frames if args.frames is not None or poses is not None else 200
    synthesize(args.out, args.sequences, frames=frames, seed=args.seed, poses=poses, size=args.size, depth=args.depth)
    print(f"wrote {', '.join(args.sequences if poses is None else args.sequences[:1])} to {args.out}")


def _prepare(args: argparse.Namespace) -> None:
    from vocal_jax.data import cache, kitti
    from vocal_jax.flow import FlowWindow

    names = args.sequences or [n for n in kitti.list_sequences(args.data) if (args.data / "poses" / f"{n}.txt").is_file()]
    if not names:
        raise kitti.KittiFormatError(f"{args.data}: no sequence with a pose file under poses/")
    spec = FlowWindow(args.mode, args.crop, args.size if args.mode != "crop" else args.crop)
    status = cache.prepare(args.data, args.cache, names, spec=spec, workers=args.workers)
    for name, what in status.items():
        print(f"{name}: {what} → {args.cache / name}")


def _train(args: argparse.Namespace) -> None:
    from vocal_jax.parallel import initialize_distributed

    initialize_distributed(args.coordinator, args.num_processes, args.process_id)
    from vocal_jax import config as config_lib
    from vocal_jax.train import train_and_evaluate

    cfg = config_lib.load_config(args.config)
    config_lib.apply_overrides(cfg, args.overrides)
    config_lib.resolve_paths(cfg)
    name = Path(str(args.config or config_lib.DEFAULT_CONFIG).partition(":")[0]).stem
    out = args.out or Path("runs") / name
    last = train_and_evaluate(cfg, out, restart=args.restart, progress=not args.no_progress)
    import jax

    if jax.process_index() != 0:
        return
    summary = {k: v for k, v in last.items() if k.startswith("val/mae/") or k == "val_loss"}
    print(f"run folder: {out}  (metrics.jsonl, curves.png, checkpoints/)")
    if summary:
        print("last validation: " + ", ".join(f"{k}={v:.4g}" for k, v in summary.items() if v is not None))


def _enable_compilation_cache() -> None:
    """Keep compiled programs on disk, so a resumed or repeated run does not compile again.

    ``JAX_COMPILATION_CACHE_DIR`` (JAX's own setting) wins; the default is the user cache.
    """
    import jax

    if not jax.config.jax_compilation_cache_dir:
        base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache"))
        jax.config.update("jax_compilation_cache_dir", str(base / "vocal-jax" / "xla"))


def _expected_errors() -> tuple[type[BaseException], ...]:
    """Failures that are the user's input, not the program's bugs: reported in one line."""
    from vocal_jax.config import ConfigError
    from vocal_jax.data.cache import CacheError
    from vocal_jax.data.kitti import KittiFormatError
    from vocal_jax.train import NonFiniteError
    from vocal_jax.workdir import RunDirError

    return (ConfigError, KittiFormatError, CacheError, RunDirError, NonFiniteError, FileNotFoundError)


COMMANDS = {"synth": _synth, "prepare": _prepare, "train": _train}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``vocal-jax`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return EXIT_USAGE
    if args.command in ("train", "eval", "sweep"):
        _enable_compilation_cache()
    try:
        handler = COMMANDS.get(args.command) or args.handler
        handler(args)
    except _expected_errors() as e:
        print(f"vocal-jax: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    return 0


if __name__ == "__main__":
    sys.exit(main())
