"""End-to-end frames/s of ``vocal-jax predict`` (decode + flow + six heads + writing), against a
PyTorch twin of the heads in the same pipeline, and where the time goes.

Every implementation runs what ``vocal-jax predict`` runs (:func:`vocal_jax.predict.load_run`,
:func:`vocal_jax.predict.predict_footage`) on run folders of a freshly initialised train state
(speed does not depend on the weights); for the twin, the loaded run's ``predict`` is
``benchmarks/torch_twin.TwinPredict`` (float32, or bf16 autocast) and the rest is the library's.
Two settings on the same rendered 1241×376 footage: ``default`` (config ``synthetic``: centre 224
crop resized to 64, width 8) and ``paper`` (config ``kitti``'s model: 224 crop, width 64, on
``--paper-frames``).

Each round times every stage alone (decode: PNG and MJPG video; decode + flow with each of
``--flow-workers``, 1 running in this process; the model alone on ready flow windows, with its
TFLOP/s; writing), then the whole pipeline with ``--workers`` flow processes (default: the
config's ``data.prepare_workers``), interleaving the implementations (JAX float32, JAX
``model.dtype=bfloat16``, torch float32, torch bf16; the order reversed every other round) so all
see the same load; medians over rounds. ``Σ stages ÷ e2e`` is 1.0 when flow and model do not
overlap at all. A pair yields one pose: "frames/s" is pairs/s. With ``--json`` the figures are
written after every round (``"complete": false`` until the last).

    python benchmarks/predict.py --frames 200 --rounds 2 --max-rounds 4 --json benchmarks/results/predict.json
    python benchmarks/predict.py --settings paper --paper-frames 193 --workers 1
    python benchmarks/predict.py --smoke             # tiny sizes, one round: checks every code path
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import os
import pathlib
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from typing import Any

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # run as a script from anywhere

import cv2  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import harness  # noqa: E402
from benchmarks.train_step import forward_flops, jax_param_count  # noqa: E402
from vocal_jax import lowering, models  # noqa: E402
from vocal_jax import config as config_lib  # noqa: E402
from vocal_jax.checkpoints import Meta, finish, make_manager, save  # noqa: E402
from vocal_jax.process import enable_compilation_cache  # noqa: E402
from vocal_jax.data import footage as footage_lib  # noqa: E402
from vocal_jax.inference import predict_rows  # noqa: E402
from vocal_jax.parallel import global_batch, make_mesh  # noqa: E402
from vocal_jax.predict import LoadedRun, Trajectory, flow_batches, load_run, predict_footage, predict_trajectory, write_sequence  # noqa: E402
from vocal_jax.state import build_model, create_train_state  # noqa: E402
from vocal_jax.flow import Camera  # noqa: E402
from vocal_jax.synth.dataset import kitti_intrinsics, synthesize  # noqa: E402

PACKAGES = ("jax", "jaxlib", "flax", "orbax-checkpoint", "numpy", "opencv-python-headless", "torch")
FRAME_SIZE = (1241, 376)  # KITTI's grey camera, (width, height)
KITTI_RATE_FPS = 10.0  # KITTI's own frame rate: the "toward real time" target
SEQUENCE, SEED = "00", 0
# Label statistics stored in the checkpoint (metres, radians per pair): plausible car motion.
LABEL_MEAN = (0.0, 0.0, 0.8, 0.0, 0.0, 0.0)
LABEL_STD = (0.02, 0.01, 0.3, 0.002, 0.01, 0.002)
STABLE_FRACTION = 0.05  # --max-rounds: stop once a round moves no end-to-end median by more
IMPLS = ("jax_fp32", "torch_fp32", "jax_bf16", "torch_bf16")  # the interleaving order
SMOKE = {
    "frames": 9, "paper_frames": 9, "size": (160, 120),
    "default": ("model.width=4", "model.decoder=(8, 4)", "model.input_size=16", "data.crop=64", "eval.batch_size=4"),
    "paper": ("model.width=4", "model.decoder=(8, 4)", "model.input_size=64", "data.crop=64", "eval.batch_size=4"),
}


@dataclasses.dataclass(frozen=True)
class Setting:
    """One size: the config it starts from, its overrides, the frames it runs on."""

    name: str
    config: str
    overrides: tuple[str, ...]
    frames: int
    model_batches: int  # batches timed in the model-alone stage (0: every batch of the footage)


def make_run(folder: pathlib.Path, setting: Setting, dtype: str, size: tuple[int, int]) -> LoadedRun:
    """A run of ``setting`` at compute ``dtype`` as training leaves it (config.json, one checkpoint of the initial state), loaded."""
    cfg = config_lib.resolve_paths(config_lib.apply_overrides(config_lib.load_config(setting.config), [f"model.dtype={dtype}", *setting.overrides]))
    folder.mkdir(parents=True)
    (folder / "config.json").write_text(config_lib.to_json(cfg))
    model, _, tx = build_model(cfg, lowering.for_backend())
    state = create_train_state(jax.random.PRNGKey(SEED), model, tx, input_size=cfg.model.input_size, mesh=make_mesh())
    dim = 8 * int(cfg.model.width)  # the encoder's feature width (vocal_jax.models); prediction ignores the ranking
    meta = Meta(step=1, label_mean=np.array(LABEL_MEAN), label_std=np.array(LABEL_STD), ranking_mean=np.zeros((models.NUM_HEADS, dim)),
                ranking_direction=np.eye(1, dim).repeat(models.NUM_HEADS, axis=0), ranking_pairs=0,
                camera=Camera.from_matrix(kitti_intrinsics(size), size))  # the footage's own camera: nothing resampled
    manager = make_manager(folder, keep=1)
    save(manager, meta.step, state, loader={}, meta=meta)
    finish(manager)
    return load_run(folder)


@dataclasses.dataclass
class Prepared:
    """Everything one setting needs, built before the timed rounds."""

    setting: Setting
    footage: footage_lib.Footage
    video: footage_lib.Footage
    runs: dict[str, LoadedRun]  # by implementation; the torch ones carry torch_twin.TwinPredict as predict
    workers: int  # flow processes end to end
    compile_s: dict[str, float]
    batches: list[tuple[dict[str, np.ndarray], int]] = dataclasses.field(default_factory=list)
    trajectory: Trajectory | None = None

    @property
    def pairs(self) -> int:
        return self.footage.count - 1

    @property
    def model_pairs(self) -> int:
        return sum(valid for _, valid in self.batches)


def first_frames(footage: footage_lib.Footage, n: int) -> footage_lib.Footage:
    """The same source, stopped after ``n`` frames (the library's own reader underneath)."""
    read = footage.frames
    return footage if n >= footage.count else dataclasses.replace(footage, count=n, frames=lambda: itertools.islice(read(), n))


def warm(run: LoadedRun) -> float:
    """Seconds of the first call on a batch of zeros (XLA compiles, oneDNN builds its kernels)."""
    size = int(run.config.model.input_size)
    (x,) = global_batch(run.mesh, np.zeros((run.batch_size, size, size, 2), np.float32))
    start = time.perf_counter()
    harness.block(run.predict(run.variables, x))
    return time.perf_counter() - start


def prepare(setting: Setting, data: pathlib.Path, video: pathlib.Path, runs_dir: pathlib.Path, args: argparse.Namespace, size: tuple[int, int]) -> Prepared:
    runs = {}
    for impl, dtype in (("jax_fp32", "float32"), ("jax_bf16", "bfloat16")):
        runs[impl] = make_run(runs_dir / f"{setting.name}_{impl}", setting, dtype, size)
    cfg = runs["jax_fp32"].config
    if not args.no_torch:
        import torch

        from benchmarks import torch_twin

        torch.manual_seed(SEED)
        jax_params = jax_param_count(size=int(cfg.model.input_size), width=int(cfg.model.width), decoder=tuple(cfg.model.decoder))
        for impl in ("torch_fp32", "torch_bf16"):
            twin = torch_twin.TorchTwin(width=int(cfg.model.width), decoder=tuple(cfg.model.decoder), heads=models.NUM_HEADS)
            if torch_twin.parameter_count(twin.heads[0]) != jax_params:
                raise SystemExit(f"parameter counts of one head differ: torch {torch_twin.parameter_count(twin.heads[0])}, JAX {jax_params}")
            runs[impl] = dataclasses.replace(runs["jax_fp32"], predict=torch_twin.TwinPredict(twin, bf16=impl == "torch_bf16"))
    return Prepared(
        setting, first_frames(footage_lib.kitti_footage(data, SEQUENCE), setting.frames), first_frames(footage_lib.video_footage(video), setting.frames),
        runs, args.workers or int(cfg.data.prepare_workers), {impl: warm(run) for impl, run in runs.items()},
    )


def measure_round(p: Prepared, rec: harness.Rounds, out: pathlib.Path, *, flow_workers: Sequence[int], impls: Sequence[str]) -> None:
    """One round: each stage alone, then the whole pipeline per implementation."""
    name, base = p.setting.name, p.runs["jax_fp32"]
    rec.time(f"{name}/decode_png", lambda: sum(1 for _ in p.footage.frames()))
    rec.time(f"{name}/decode_video", lambda: sum(1 for _ in p.video.frames()))
    for k in sorted({*flow_workers, p.workers}):
        flows = rec.time(f"{name}/flow_w{k}", lambda: list(footage_lib.stream_flows(p.footage, window=base.window, workers=k)))
    if not p.batches:
        batches = list(flow_batches(flows, base.batch_size))
        p.batches = batches[: p.setting.model_batches] if p.setting.model_batches else batches
        p.trajectory = predict_trajectory(base, p.batches, keep_features=False)
        write_sequence(out / "warm", p.footage.name, p.trajectory, np.arange(p.model_pairs + 1) / p.footage.fps)  # imports the plotting
    for impl in impls:
        run = p.runs[impl]
        rec.time(f"{name}/model_{impl}", lambda: predict_rows(run.predict, run.variables, run.mesh, p.batches, keep_features=False))
    times = np.arange(p.model_pairs + 1) / p.footage.fps
    rec.time(f"{name}/write", lambda: write_sequence(out / "write", p.footage.name, p.trajectory, times))
    for impl in impls:
        target = out / f"{name}_{impl}"
        rec.time(f"{name}/e2e_{impl}", lambda: predict_footage(p.runs[impl], p.footage, target, workers=p.workers, progress=False))


def stable(rec: harness.Rounds, prepared: Sequence[Prepared], impls: Sequence[str]) -> bool:
    """True when the last round moved no end-to-end median by more than ``STABLE_FRACTION``."""
    for p in prepared:
        for impl in impls:
            seconds = rec.seconds[f"{p.setting.name}/e2e_{impl}"]
            if abs(statistics.median(seconds) - statistics.median(seconds[:-1])) > STABLE_FRACTION * statistics.median(seconds[:-1]):
                return False
    return True


def summarise(p: Prepared, rec: harness.Rounds) -> dict[str, Any]:
    """Medians → frames/s per stage and end to end, model TFLOP/s, the overlap check."""
    name, base = p.setting.name, p.runs["jax_fp32"]
    cfg = base.config
    size, width, decoder = int(cfg.model.input_size), int(cfg.model.width), tuple(cfg.model.decoder)
    flops_per_row = models.NUM_HEADS * forward_flops(size=size, width=width, decoder=decoder)
    rows = sum(len(b["flow"]) for b, _ in p.batches)  # padded rows are computed too
    flows = {k.rsplit("_w", 1)[1]: rec.entry(k, p.pairs) for k in rec.seconds if k.startswith(f"{name}/flow_w")}
    stages: dict[str, Any] = {
        "decode_png": rec.entry(f"{name}/decode_png", p.footage.count), "decode_video": rec.entry(f"{name}/decode_video", p.video.count),
        **{f"decode_flow_w{k}": e for k, e in flows.items()}, "write": rec.entry(f"{name}/write", p.model_pairs), "model": {},
    }
    e2e, overlap = {}, {}
    for impl in (i for i in IMPLS if f"{name}/e2e_{i}" in rec.seconds):
        model = stages["model"][impl] = rec.entry(f"{name}/model_{impl}", p.model_pairs)
        model["model_tflops_per_s"] = flops_per_row * rows / model["seconds_median"] / 1e12
        e2e[impl] = rec.entry(f"{name}/e2e_{impl}", p.pairs)
        # With no overlap at all between flow and model, the end-to-end time is the sum of the stages.
        serial = flows[str(p.workers)]["seconds_median"] + model["seconds_median"] * p.pairs / p.model_pairs + stages["write"]["seconds_median"]
        overlap[impl] = {"sum_of_stages_s": serial, "end_to_end_s": e2e[impl]["seconds_median"], "sum_over_end_to_end": serial / e2e[impl]["seconds_median"]}
    return {
        "config": {
            "config": p.setting.config, "overrides": list(p.setting.overrides), "frames": p.footage.count, "pairs": p.pairs,
            "window": dataclasses.asdict(base.window), "width": width, "decoder": list(decoder), "batch_size": base.batch_size,
            "model_pairs": p.model_pairs, "model_rows": rows, "forward_gflop_per_pair_six_heads": flops_per_row / 1e9,
            "compile_s": p.compile_s, "e2e_workers": p.workers,
        },
        "stages": stages, "end_to_end": e2e, "overlap": overlap,
    }


def targets(results: dict[str, Any]) -> dict[str, Any]:
    """At the paper's size: JAX against the float32 twin pipeline, and against KITTI's 10 frames/s."""
    paper = results.get("paper", {}).get("end_to_end", {})
    jax_fps = {impl: paper[impl]["per_s"] for impl in ("jax_fp32", "jax_bf16") if impl in paper}
    if not jax_fps:
        return {}
    out: dict[str, Any] = {"paper_jax_frames_per_s": jax_fps, "best_jax_fraction_of_kitti_rate": max(jax_fps.values()) / KITTI_RATE_FPS}
    if "torch_fp32" in paper:
        out["torch_fp32_frames_per_s"] = paper["torch_fp32"]["per_s"]
        out["jax_fp32_over_torch_fp32"] = jax_fps["jax_fp32"] / paper["torch_fp32"]["per_s"]
    return out


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Render, build the runs, time everything in interleaved rounds; returns the figures."""
    if args.smoke:
        args.frames, args.paper_frames, args.rounds, args.max_rounds = SMOKE["frames"], SMOKE["paper_frames"], 1, 0
    size = SMOKE["size"] if args.smoke else FRAME_SIZE
    enable_compilation_cache()
    if not args.no_torch:
        import torch

        torch.set_num_threads(args.threads)
    settings = [
        Setting("default", "synthetic", SMOKE["default"] if args.smoke else (), args.frames, 0),
        Setting("paper", "kitti", SMOKE["paper"] if args.smoke else (), args.paper_frames, args.paper_model_batches),
    ]
    settings = [s for s in settings if s.name in args.settings]
    impls = [i for i in IMPLS if not (args.no_torch and i.startswith("torch"))]
    rec, phases, payload = harness.Rounds(), {}, {}
    with tempfile.TemporaryDirectory(prefix="vocal-predict-bench-") as tmp:
        data, start = pathlib.Path(tmp) / "data", time.perf_counter()
        synthesize(data, [SEQUENCE], frames=max(s.frames for s in settings), seed=SEED, size=size, progress=False)
        video = data / f"{SEQUENCE}.avi"
        writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), footage_lib.DEFAULT_FPS, size, isColor=False)
        for frame, _ in footage_lib.kitti_footage(data, SEQUENCE).frames():
            writer.write(frame)
        writer.release()
        phases["render"], start = time.perf_counter() - start, time.perf_counter()
        prepared = [prepare(s, data, video, pathlib.Path(tmp) / "runs", args, size) for s in settings]
        phases["build_runs_and_compile"] = time.perf_counter() - start
        with harness.hide_main_from_workers():
            for r in range(max(args.rounds, args.max_rounds)):
                if r >= args.rounds and stable(rec, prepared, impls):
                    break
                start = time.perf_counter()
                for p in prepared:
                    measure_round(p, rec, pathlib.Path(tmp) / "out" / str(r), flow_workers=args.flow_workers, impls=impls if r % 2 == 0 else impls[::-1])
                phases[f"round_{r + 1}"] = time.perf_counter() - start
                print(f"round {r + 1}: {phases[f'round_{r + 1}']:.0f} s, load {os.getloadavg()[0]:.2f}", file=sys.stderr, flush=True)
                results = {p.setting.name: summarise(p, rec) for p in prepared}
                machine = harness.machine_info(PACKAGES) | {"threads": {"torch": None if args.no_torch else args.threads, "jax": "XLA default: one per usable core"}}
                payload = {"config": {k: v for k, v in vars(args).items() if k != "json"} | {"frame_size": list(size), "rounds_run": r + 1},
                           "settings": results, "phase_s": dict(phases), "targets": targets(results), "machine": machine}
                if args.json:  # after every round: a shared machine may end the run before the last
                    harness.write_json(args.json, {**payload, "complete": False})
    return {**payload, "complete": True}


def report(payload: dict[str, Any]) -> str:
    """The printed tables."""
    m = payload["machine"]
    lines = [f"{m['cpu']}, {m['cpu_cores_usable']} cores, load {m['load_average_1m']} at the end; frames/s = pairs/s",
             "phases (s): " + ", ".join(f"{k} {v:.0f}" for k, v in payload["phase_s"].items())]
    for name, s in payload["settings"].items():
        c = s["config"]
        lines.append(f"\n{name}: config {c['config']}, window {c['window']}, width {c['width']}, decoder {c['decoder']}, "
                     f"batch {c['batch_size']}, {c['pairs']} pairs, flow workers {c['e2e_workers']}")
        rows = [{"impl": impl, "e2e": e["per_s"], "model": s["stages"]["model"][impl]["per_s"], "tflops": s["stages"]["model"][impl]["model_tflops_per_s"],
                 "serial": s["overlap"][impl]["sum_over_end_to_end"], "load": statistics.median(e["load_1m_at_start"])} for impl, e in s["end_to_end"].items()]
        lines.append(harness.format_table(rows, [("impl", "impl", "s"), ("e2e", "end-to-end frames/s", ".2f"), ("model", "model alone frames/s", ".2f"),
                                                 ("tflops", "model TFLOP/s", ".3f"), ("serial", "Σ stages ÷ e2e", ".2f"), ("load", "load", ".2f")]))
        lines.append("stages/s: " + ", ".join(f"{k} {v['per_s']:.1f}" for k, v in s["stages"].items() if k != "model"))
    t = payload["targets"]
    if t:
        line = f"\npaper size: JAX {', '.join(f'{k} {v:.2f}' for k, v in t['paper_jax_frames_per_s'].items())} frames/s; "
        line += f"{t['best_jax_fraction_of_kitti_rate']:.0%} of KITTI's {KITTI_RATE_FPS:.0f} frames/s"
        if "torch_fp32_frames_per_s" in t:
            line += f"; torch fp32 {t['torch_fp32_frames_per_s']:.2f}, JAX fp32 ÷ torch fp32 {t['jax_fp32_over_torch_fp32']:.2f}"
        lines.append(line)
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    cores = len(os.sched_getaffinity(0))
    p = harness.parser(__doc__)
    p.add_argument("--frames", type=int, default=200, help="frames of the default setting (the footage is rendered once, this long)")
    p.add_argument("--paper-frames", type=int, default=129, help="frames of the paper setting (the first ones of the same footage)")
    p.add_argument("--paper-model-batches", type=int, default=1, help="batches timed in the paper setting's model-alone stage (0: all)")
    p.add_argument("--settings", nargs="+", choices=("default", "paper"), default=["default", "paper"])
    p.add_argument("--rounds", type=int, default=2, help="interleaved rounds; medians over rounds are reported")
    p.add_argument("--max-rounds", type=int, default=0,
                   help=f"go on past --rounds, up to this many, until a round moves no end-to-end median by more than {STABLE_FRACTION * 100:.0f} %%")
    p.add_argument("--workers", type=int, default=None, help="flow worker processes end to end (default: the config's data.prepare_workers)")
    p.add_argument("--flow-workers", type=int, nargs="+", default=[1, 2], help="worker counts of the decode + flow stage (and --workers)")
    p.add_argument("--threads", type=int, default=cores, help="torch intra-op threads (XLA uses one per core)")
    p.add_argument("--no-torch", action="store_true", help="JAX only")
    p.add_argument("--smoke", action="store_true", help="tiny sizes, one round: checks the benchmark runs (figures mean nothing)")
    return harness.main(p, run, report, argv)


if __name__ == "__main__":
    main()
