"""The ``vocal-jax`` command: a thin layer over the library.

::

    vocal-jax synth   --out ROOT [--sequences 00 01 …] [--frames N] [--seed S] [--poses FILE] [--size 1241x376] [--world FAMILY]
    vocal-jax prepare --data ROOT --cache DIR [--sequences …] [--workers K] [--size 224] [--crop 224] [--mode crop]
    vocal-jax train   [--config FILE|NAME[:ARG]] [--set KEY=VALUE …] [--out RUN_DIR] [--restart]
    vocal-jax eval    RUN_DIR [--data ROOT] [--sequences …] [--out DIR] [--step best|latest|N]
    vocal-jax eval    --results DIR --gt-poses DIR [--sequences …] [--out DIR]
    vocal-jax predict RUN_DIR --out DIR (--data ROOT [--sequences 11 …] | --images DIR | --video FILE) [--step …]
    vocal-jax sweep   [--config …] [--set …] (--fractions 0.2 0.4 … 1.0 | --variety 1 2 4 | --seeds 0 1 2) [--clips ROOT [--clip-sequences NN …]] [--out DIR]

Every subcommand has one handler (``set_defaults(handler=…)``); the config options and the
load → override → resolve sequence are written once (:func:`load_experiment`). Wrong usage is
an argparse error; expected problems (bad files, bad config, a run folder of another config,
a non-finite loss) end with one line ``vocal-jax: error: …``; both exit with status 2.
Anything else is a bug and keeps its traceback. Library chatter (orbax, absl) is hidden
unless ``--verbose``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import signal
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path

from vocal_jax.config import DEFAULT_CONFIG, ConfigError, apply_overrides, flow_window, load_config, parse_size, resolve_paths, validate
from vocal_jax.flow import CROP_SIZE, FLOW_MODES
from vocal_jax.process import EXIT_INTERRUPTED, Interrupts, enable_compilation_cache, exec_with_huge_pages, quiet_libraries

EXIT_USAGE = 2
Handler = Callable[[argparse.Namespace], None]


# ---------------------------------------------------------------------------------------------
# Shared options.


def _common_options() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--verbose", action="store_true", help="show the libraries' own log lines (orbax, absl, JAX)")
    return p


def _config_options() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--config", default=None, help="config file or built-in name (synthetic, synthetic_worlds, kitti), optionally NAME:ARG (e.g. kitti:runlocal)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="override a config value (repeatable)")
    return p


def _cluster_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("multi-host (or set JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID)")
    g.add_argument("--coordinator", default=None, help="host:port of process 0")
    g.add_argument("--num-processes", type=int, default=None, help="number of processes")
    g.add_argument("--process-id", type=int, default=None, help="this process's id")


def load_experiment(config: str | None, overrides: Sequence[str], *extra: str):
    """Load a config by name or path, apply ``--set`` overrides (then ``extra``), validate it, resolve paths."""
    cfg = load_config(config)
    apply_overrides(cfg, [*overrides, *extra])
    validate(cfg)
    return resolve_paths(cfg)


def _size(text: str) -> tuple[int, int]:
    try:
        return parse_size(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _step(text: str) -> str | int:
    if text in ("best", "latest"):
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected best, latest or a step number; got {text!r}") from None


def _odd_pairs(text: str) -> int:
    k = int(text) if text.isdigit() else 0
    if k % 2 == 0:
        raise argparse.ArgumentTypeError(f"an odd number of pairs ≥ 1 (1: none), e.g. 9; got {text!r}")
    return k


MAX_CAMERA_PITCH = 30.0  # degrees: beyond it the window's rows leave the road and the sky


def _pitch_degrees(text: str) -> float:
    try:
        deg = float(text)
    except ValueError:
        deg = math.nan
    if not abs(deg) <= MAX_CAMERA_PITCH:
        raise argparse.ArgumentTypeError(f"degrees below the direction of travel, within ±{MAX_CAMERA_PITCH:g} (negative: looking up), e.g. 1.2; got {text!r}")
    return deg


# ---------------------------------------------------------------------------------------------
# The commands.


def _synth(args: argparse.Namespace) -> None:
    from vocal_jax.data import kitti
    from vocal_jax.synth.camera import CameraEffects
    from vocal_jax.synth.dataset import synthesize
    from vocal_jax.synth.worlds import family

    poses = kitti.read_poses(args.poses) if args.poses else None
    frames = args.frames if args.frames is not None or poses is not None else 200
    given = {key: getattr(args, key) for key in ("exposure", "vignette", "noise", "shutter") if getattr(args, key) is not None}
    try:
        # Any camera option: that camera (the options not given are off); none: each family's own.
        effects = CameraEffects(**given) if given else None
        family(args.world)
    except ValueError as e:
        args.parser.error(str(e))
    synthesize(args.out, args.sequences, frames=frames, seed=args.seed, poses=poses, size=args.size, depth=args.depth,
               progress=not args.no_progress, overwrite=args.overwrite, worlds=args.world, drives=args.drives, effects=effects)
    print(f"wrote {', '.join(args.sequences if poses is None else args.sequences[:1])} to {args.out}")


def _prepare(args: argparse.Namespace) -> None:
    from vocal_jax.data import cache, kitti
    from vocal_jax.flow import FlowWindow

    configured = args.config is not None or bool(args.overrides)
    if configured:
        # The window, root, cache and sequences that config trains on: `train` then finds them cached.
        if any(v is not None for v in (args.mode, args.crop, args.size)):
            args.parser.error("--mode/--crop/--size come from the config; change them with --set data.flow_mode=… data.crop=… model.input_size=…")
        cfg = load_experiment(args.config, args.overrides)
        if cfg.data.synthetic.enabled and args.data is None:
            args.parser.error("a synthetic config renders its data in `vocal-jax train`; give --data ROOT to prepare rendered sequences")
        window = flow_window(cfg)
        data, cache_dir = args.data or Path(cfg.data.root).expanduser(), args.cache or Path(cfg.data.cache).expanduser()
        default_names = list(dict.fromkeys([*cfg.data.train_sequences, *cfg.data.val_sequences, *cfg.data.test_sequences]))
        workers = args.workers or cfg.data.prepare_workers
        # The camera that config trains for (its first training sequence's): the same resampling as `train`'s.
        camera = cache.sequence_camera(kitti.open_sequence(data, cfg.data.train_sequences[0]))
    else:
        if args.data is None or args.cache is None:
            args.parser.error("give --data ROOT --cache DIR (and --mode/--crop/--size), or --config/--set to prepare what that config trains on")
        mode, crop = args.mode or "crop", args.crop or CROP_SIZE
        window = FlowWindow(mode, crop, (args.size or CROP_SIZE) if mode != "crop" else crop)
        data, cache_dir, default_names, workers = args.data, args.cache, None, args.workers or os.cpu_count() or 1
        camera = None
    names = args.sequences or default_names or [n for n in kitti.list_sequences(data) if (data / "poses" / f"{n}.txt").is_file()]
    if not names:
        raise kitti.KittiFormatError(f"{data}: no sequence with a pose file under poses/")
    status = cache.prepare(data, cache_dir, names, window=window, workers=workers, progress=not args.no_progress, camera=camera)
    for name, what in status.items():
        print(f"{name}: {what} → {cache_dir / name}")


def _train(args: argparse.Namespace) -> None:
    from vocal_jax.parallel import initialize_distributed

    initialize_distributed(args.coordinator, args.num_processes, args.process_id)
    import jax

    from vocal_jax.loop import train_and_evaluate

    cfg = load_experiment(args.config, args.overrides)
    name = Path(str(args.config or DEFAULT_CONFIG).partition(":")[0]).stem
    out = args.out or Path("runs") / name
    last = train_and_evaluate(cfg, out, restart=args.restart, progress=not args.no_progress)
    if jax.process_index() != 0:
        return
    summary = {k: v for k, v in last.items() if k.startswith("val/mae/") or k == "val_loss"}
    print(f"run folder: {out}  (metrics.jsonl, curves.png, checkpoints/)")
    if summary:
        print("last validation: " + ", ".join(f"{k}={v:.4g}" for k, v in summary.items() if v is not None))


def _eval(args: argparse.Namespace) -> None:
    from vocal_jax.evaluate import evaluate_run, score_results
    from vocal_jax.workdir import check_output_dir

    if args.results:
        if not args.gt_poses or args.run_dir:
            args.parser.error("--results needs --gt-poses, and no RUN_DIR")
        for flag, folder in (("--results", args.results), ("--gt-poses", args.gt_poses)):
            if not folder.is_dir():
                raise FileNotFoundError(f"{folder}: {flag} folder not found" + (" (it is a file)" if folder.exists() else ""))
        out = args.out or args.results / "eval"
        check_output_dir(out, protected=[args.gt_poses])  # before any scoring: never over the ground truth
        res = score_results(args.results, args.gt_poses, sequences=args.sequences, out=out)
    else:
        if not args.run_dir:
            args.parser.error("give a RUN_DIR, or --results DIR --gt-poses DIR")
        out = args.out or args.run_dir / "eval"
        check_output_dir(out, inputs=[args.data] if args.data else [])  # never over the data it reads
        res = evaluate_run(args.run_dir, data_root=args.data, cache_dir=args.cache, sequences=args.sequences, out=out, step=args.step,
                           classical=not args.no_classical, mirror_average=args.mirror_average, median=args.median,
                           pitch=math.radians(args.camera_pitch), progress=not args.no_progress)
    overall, pairs = res["kitti"]["all"], res["pairs"]["all"]
    if overall["segments"]:
        print(f"t_rel {overall['t_rel']:.2f} %  r_rel {overall['r_rel']:.2f} deg/100 m over {overall['segments']} segments")
    else:  # clips shorter than the devkit's 100 m: the per-pair errors are what is defined
        print(f"no 100 m segment for KITTI drift; over {pairs['pairs']} pairs: forward-speed error {pairs['forward_error_pct']:.1f} % (median), "
              f"path ratio {pairs['path_ratio']:.3f}, heading error {pairs['heading_deg']:.3f} deg (median)")
    print(f"report: {out / 'report.md'}  figures: {out / 'figures'}  metrics: {out / 'metrics.json'}")


def _sweep(args: argparse.Namespace) -> None:
    from vocal_jax.data import kitti
    from vocal_jax.sweep import Clips, run_sweep, sweep_points

    if args.clip_sequences and not args.clips:
        args.parser.error("--clip-sequences goes with --clips")
    train_sequences = load_experiment(args.config, args.overrides).data.train_sequences
    try:
        points = sweep_points(train_sequences, fractions=args.fractions, variety=args.variety, seeds=args.seeds)
    except ValueError as e:
        args.parser.error(str(e))
    clips = None
    if args.clips:  # opened and checked before any training
        names = tuple(args.clip_sequences or kitti.list_sequences(args.clips))
        for name in names:
            kitti.open_sequence(args.clips, name)
        clips = Clips(args.clips, names)
    runs = [(p, load_experiment(args.config, args.overrides, *p.overrides)) for p in points]
    axis = "fraction" if args.fractions is not None else "variety" if args.variety is not None else "seed"
    path = run_sweep(runs, args.out, axis=axis, clips=clips, progress=not args.no_progress)
    print(f"sweep: {path}  figure: {args.out / 'sweep.png'}")


def _predict(args: argparse.Namespace) -> None:
    from vocal_jax.data import footage, kitti
    from vocal_jax.predict import KITTI_TEST_SEQUENCES, load_run, predict_footage, write_submission
    from vocal_jax.workers import WorkerPool
    from vocal_jax.workdir import check_output_dir

    if args.sequences and not args.data:
        args.parser.error("--sequences goes with --data")
    if args.every != 1 and not args.video:
        args.parser.error("--every goes with --video")
    if args.submission and not args.data:
        args.parser.error("--submission goes with --data (KITTI's sequences 11–21)")
    # Every source is opened and checked before the model is loaded or any flow computed.
    if args.data:
        names = args.sequences or kitti.list_sequences(args.data)
        footages = [footage.kitti_footage(args.data, n, fps=args.fps or footage.DEFAULT_FPS) for n in names]
    elif args.images:
        footages = [footage.image_footage(args.images, fps=args.fps or footage.DEFAULT_FPS)]
    else:
        footages = [footage.video_footage(args.video, every=args.every, fps=args.fps)]
    given = {k: getattr(args, k) for k in ("calib", "fx", "fy", "cx", "cy")}
    if any(v is not None for v in given.values()):
        if args.data:
            args.parser.error("--calib/--fx/--fy/--cx/--cy go with --images or --video (a KITTI sequence's camera is its calib.txt)")
        footages = [dataclasses.replace(f, camera=footage.given_camera(f.size, **given)) for f in footages]
    check_output_dir(args.out, inputs=[args.data] if args.data else [])  # never over a data root's poses/ or sequences/
    run = load_run(args.run_dir, step=args.step, mirror_average=args.mirror_average, median=args.median)
    with WorkerPool(args.workers) as pool:  # one pool for every sequence of the command
        for source in footages:
            done = predict_footage(run, source, args.out, workers=pool, resize=args.resize, pitch=math.radians(args.camera_pitch),
                                   progress=not args.no_progress)
            print(f"{done['name']}: {done['frames']} poses, {done['length_m']:.1f} m → {args.out / (done['name'] + '.txt')} (.tum, _motion.csv, _trajectory.png)")
    if args.submission:
        names = [f.name for f in footages if f.name in KITTI_TEST_SEQUENCES]
        missing = [n for n in KITTI_TEST_SEQUENCES if n not in names]
        if missing:
            print(f"vocal-jax: note: the KITTI server expects all of 11–21; missing here: {', '.join(missing)}", file=sys.stderr)
        print(f"submission: {write_submission(args.out, names)} ({len(names)} sequences)")


def _test_time_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mirror-average", action="store_true",
                   help="average each pair's motion with its mirrored flow window's, mirrored back (twice the model's work)")
    p.add_argument("--median", type=_odd_pairs, default=1, metavar="K",
                   help="each pair's motion the median of the K pairs centred on it, K odd (default 1: none)")
    p.add_argument("--camera-pitch", type=_pitch_degrees, default=0.0, metavar="DEG",
                   help="degrees the footage's camera looks below the direction of travel, relative to the model's camera "
                        "(rendered drives: level; KITTI's looks about 1° down): frames turned to the model's mount, motions turned back (default 0)")


# ---------------------------------------------------------------------------------------------
# The parser.


def build_parser() -> argparse.ArgumentParser:
    """The ``vocal-jax`` parser; each subcommand's ``handler`` default runs it."""
    parser = argparse.ArgumentParser(prog="vocal-jax", description="VOCAL: Visual Odometry via ContrAstive Learning, in JAX.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    common, configured = _common_options(), _config_options()

    def command(name: str, handler: Handler, help: str, *, parents: Sequence[argparse.ArgumentParser] = ()) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help, description=help[0].upper() + help[1:] + ".", parents=[*parents, common])
        p.set_defaults(handler=handler, parser=p)
        return p

    p = command("synth", _synth, "render synthetic sequences in the KITTI odometry layout")
    p.add_argument("--out", required=True, type=Path, help="dataset root to write (ROOT/sequences, ROOT/poses)")
    p.add_argument("--sequences", nargs="+", default=["00"], help="sequence names (default: 00)")
    p.add_argument("--frames", type=int, default=None, help="frames per sequence (default 200; with --poses: all poses)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--poses", type=Path, help="replay this KITTI pose file as the first sequence")
    p.add_argument("--size", default=(1241, 376), type=_size, help="image size WIDTHxHEIGHT (default 1241x376; intrinsics scale with it)")
    p.add_argument("--depth", action="store_true", help="also write depth maps (sequences/NN/depth/*.npy)")
    p.add_argument("--drives", default="random", choices=("random", "kitti"), help="motion prior: random (default) or kitti (KITTI's training speeds)")
    p.add_argument("--world", default="street", metavar="FAMILY",
                   help="world family: street (default), downtown, suburb, parking, countryside, highway (layout, textures, light, traffic, camera); textured: street with the ground and sky textured everywhere (for tests)")
    g = p.add_argument_group("camera (any of these replaces the family's camera; the ones not given are off)")
    g.add_argument("--exposure", type=float, default=None, help="σ of the frame-to-frame log-gain change (e.g. 0.05)")
    g.add_argument("--vignette", type=float, default=None, help="brightness lost in the corners, 0 ≤ v < 1")
    g.add_argument("--noise", type=float, default=None, help="Gaussian sensor noise σ in grey levels")
    g.add_argument("--shutter", type=float, default=None, help="exposure time in seconds (motion blur), at most 0.05")
    p.add_argument("--overwrite", action="store_true", help="replace sequences that exist already in --out (refused otherwise)")

    p = command("prepare", _prepare, "compute the flow and labels of every consecutive pair into a cache", parents=[configured])
    p.add_argument("--data", type=Path, help="KITTI-layout root (default with --config: its data.root)")
    p.add_argument("--cache", type=Path, help="cache folder (default with --config: its data.cache)")
    p.add_argument("--sequences", nargs="+", help="sequences (default: the config's train, val and test ones; else every sequence with a pose file)")
    p.add_argument("--workers", type=int, default=None, help="worker processes (default: the config's data.prepare_workers, else all cores)")
    p.add_argument("--size", type=int, default=None, help=f"network input side (default {CROP_SIZE}; not with --config)")
    p.add_argument("--crop", type=int, default=None, help=f"centre window side in source pixels (default {CROP_SIZE}; not with --config)")
    p.add_argument("--mode", choices=FLOW_MODES, default=None, help="crop (the default window), resize, or crop then resize (not with --config)")

    p = command("train", _train, "train the six-head VOCAL model (default: the built-in synthetic config)", parents=[configured])
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/<config name>); an existing run of the same config resumes")
    p.add_argument("--restart", action="store_true", help="discard the run in --out and start over")
    _cluster_options(p)

    p = command("eval", _eval, "evaluate a trained run, or score a folder of KITTI-format results")
    p.add_argument("run_dir", nargs="?", type=Path, help="a run folder written by `vocal-jax train`")
    p.add_argument("--data", type=Path, help="KITTI-layout root (default: the run's data.root)")
    p.add_argument("--cache", type=Path, help="flow cache (default: the run's data.cache, or DATA/flow_cache with --data)")
    p.add_argument("--sequences", nargs="+", help="sequences (default: the run's test sequences)")
    p.add_argument("--out", type=Path, help="output folder (default RUN_DIR/eval, or RESULTS/eval)")
    p.add_argument("--step", default="best", type=_step, help="checkpoint: best (default), latest, or a step number")
    p.add_argument("--no-classical", action="store_true", help="skip the classical VO baseline")
    _test_time_options(p)
    p.add_argument("--results", type=Path, help="score this folder of NN.txt pose files instead of a run")
    p.add_argument("--gt-poses", type=Path, help="ground-truth pose folder (with --results)")

    p = command("predict", _predict, "run a trained model on footage: a KITTI root (no poses needed), an image folder or a video")
    p.add_argument("run_dir", type=Path, help="a run folder written by `vocal-jax train`")
    p.add_argument("--out", type=Path, required=True, help="output folder (NN.txt, NN.tum, NN_motion.csv, NN_trajectory.png)")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--data", type=Path, help="KITTI-layout root (with --sequences; default: all its sequences)")
    source.add_argument("--images", type=Path, help="a folder of frames (png/jpg, sorted by name)")
    source.add_argument("--video", type=Path, help="a video file OpenCV reads")
    p.add_argument("--sequences", nargs="+", help="sequences of --data (e.g. 11 12 …)")
    p.add_argument("--step", default="best", type=_step, help="checkpoint: best (default), latest, or a step number")
    p.add_argument("--every", type=int, default=1, help="with --video: keep every N-th frame (default 1)")
    _test_time_options(p)
    p.add_argument("--fps", type=float, default=None, help="frame rate for the TUM timestamps (default: times.txt, the video's own, else 10)")
    p.add_argument("--resize", type=_size, default=None, metavar="WxH", help="resize frames to WxH before the flow (e.g. to the training size)")
    g = p.add_argument_group("camera of --images/--video (frames of another camera than the model's are resampled to it; KITTI: calib.txt)")
    g.add_argument("--calib", type=Path, default=None, help="a KITTI calib.txt whose P0 is the camera")
    g.add_argument("--fx", type=float, default=None, help="focal length in pixels")
    g.add_argument("--fy", type=float, default=None, help="vertical focal length in pixels (default: --fx)")
    g.add_argument("--cx", type=float, default=None, help="principal point column (default: the frame's centre)")
    g.add_argument("--cy", type=float, default=None, help="principal point row (default: the frame's centre)")
    p.add_argument("--submission", action="store_true", help="also write OUT/submission.zip for the KITTI odometry server (11.txt … 21.txt)")
    p.add_argument("--workers", type=int, default=max(2, (os.cpu_count() or 2) - 1),
                   help="flow worker processes (default: cores − 1, at least 2, so the flow of the next batch is computed while the model runs)")

    p = command("sweep", _sweep, "the data-scale study (nested fractions of the training pairs), the variety study (distinct worlds) or the seed study", parents=[configured])
    p.add_argument("--fractions", nargs="+", type=float, default=None, help="e.g. 0.2 0.4 0.6 0.8 1.0")
    p.add_argument("--variety", nargs="+", type=int, default=None, metavar="K",
                   help="counts k of distinct training worlds: run k trains on the first k training sequences (each its own world) at the pairs of the smallest k, e.g. 1 2 4")
    p.add_argument("--seeds", nargs="+", type=int, default=None, metavar="S",
                   help="seeds: run s trains the same data and config with seed=s (other initial weights and batch order), e.g. 0 1 2")
    p.add_argument("--clips", type=Path, default=None, metavar="ROOT",
                   help="also score every run on this KITTI-layout root's sequences (e.g. ../shared/data/kitti-real): their per-pair errors join the table")
    p.add_argument("--clip-sequences", nargs="+", default=None, metavar="NN", help="the sequences of --clips (default: all of them)")
    p.add_argument("--out", type=Path, default=Path("runs/sweep"), help="sweep folder (default runs/sweep)")
    return parser


# ---------------------------------------------------------------------------------------------
# Running a command.


def _expected_errors() -> tuple[type[BaseException], ...]:
    """Failures that are the user's input, not the program's bugs: reported in one line."""
    from vocal_jax.data.cache import CacheError
    from vocal_jax.data.kitti import KittiFormatError, OverwriteError
    from vocal_jax.loop import NonFiniteError
    from vocal_jax.checkpoints import CheckpointError
    from vocal_jax.flow import WindowError
    from vocal_jax.workdir import RunDirError
    from vocal_jax.data.footage import FootageError

    return (ConfigError, KittiFormatError, CacheError, RunDirError, CheckpointError, WindowError, NonFiniteError, FileNotFoundError, FootageError, OverwriteError)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``vocal-jax`` console script; returns the exit status.

    SIGTERM (``kill PID``, a scheduler's stop) unwinds like Ctrl-C: the ``finally`` blocks run
    (checkpoints finish, flow workers stop) and the exit status is 130. A second Ctrl-C or
    SIGTERM while they run ends the process at once, also with 130.
    """
    parser = build_parser()
    main_thread = threading.current_thread() is threading.main_thread()
    handler = Interrupts()
    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)} if main_thread else {}
    try:
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return EXIT_USAGE
        if not args.verbose:
            quiet_libraries()
        if args.command in ("train", "eval", "sweep", "predict"):
            enable_compilation_cache()
        args.handler(args)
    except SystemExit as e:  # argparse's usage errors and --help
        return e.code if isinstance(e.code, int) else EXIT_USAGE
    except KeyboardInterrupt as e:  # before the next clause, whose tuple imports JAX (seconds)
        print(f"vocal-jax: interrupted ({e or 'SIGINT'}); stopped", file=sys.stderr)
        return EXIT_INTERRUPTED
    except _expected_errors() as e:
        print(f"vocal-jax: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    finally:
        for sig, before in previous.items():
            signal.signal(sig, signal.SIG_DFL if before is None else before)
    return 0


def run() -> None:
    """The console script: :func:`main` (in a process started again with huge pages for the
    host's buffers where they are offered: :func:`vocal_jax.process.exec_with_huge_pages`),
    then exit with its status.

    A train stopped before its first step (Ctrl-C, an error) can leave XLA compiling the step on
    a thread (:class:`vocal_jax.loop.CompileAhead`), which cannot be interrupted; the process
    then ends at once instead of waiting for the compiler, its streams flushed (the run's own
    clean-up, checkpoints and flow workers, has already run).
    """
    # Workers stopped mid-call leave their queues' semaphores to multiprocessing's resource
    # tracker, which removes them and then warns about each; the command has already said
    # that it stopped (the tracker takes its warning filters from these options).
    sys.warnoptions.append("ignore::UserWarning:multiprocessing.resource_tracker")
    exec_with_huge_pages()
    status = main()
    loop = sys.modules.get("vocal_jax.loop")
    if loop is not None and loop.compiling():
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
    sys.exit(status)


if __name__ == "__main__":
    run()
