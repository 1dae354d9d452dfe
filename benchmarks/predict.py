"""End-to-end frames/s of ``vocal-jax predict`` (decode + flow + six heads + writing), against a
PyTorch twin of the heads in the same pipeline, and where the time goes.

The JAX side is the code ``vocal-jax predict`` runs: :func:`vocal_jax.predict.load_run` on a run
folder, :func:`vocal_jax.data.footage.kitti_footage` / ``video_footage`` and
:func:`vocal_jax.predict.predict_footage` (streamed Farneback flow on worker processes, fixed-size
batches, the jitted six-head program, metres and radians, chaining, the four output files). The
run folders are built without training: ``config.json`` of a resolved config plus an orbax
checkpoint of a freshly initialised train state (speed does not depend on the weights). The
torch side reuses the same frame and flow stream (``stream_flows``), batching (``flow_batches``),
metric conversion, chaining and writers, with the heads of ``benchmarks/torch_twin.py`` (eval-mode
batch norm, ``torch.inference_mode()``, channels-last) in float32 or under
``torch.autocast("cpu", dtype=torch.bfloat16)`` in place of the JAX program.

Two settings, on the same rendered footage (1241×376, ``vocal_jax.synth.dataset``):

- ``default``: config ``synthetic`` (centre 224 crop resized to 64, six width-8 heads, decoder
  (64, 32));
- ``paper``: config ``kitti``'s model (centre 224 crop, width 64, decoder (256, 128)), on fewer
  frames (``--paper-frames``): on two CPU cores it is slow.

Measured, each stage alone and then end to end, in rounds that interleave JAX and torch (the
order reversed every other round) so both see the same machine load; medians over rounds:

- decode: frames/s of reading the frames only (PNG sequence; MJPG video);
- decode + flow: pairs/s of ``stream_flows`` with 1 worker (which runs in this process) and with
  2 worker processes;
- model: pairs/s of the model alone on batches of ready flow windows, JAX float32, JAX with
  ``model.dtype=bfloat16``, torch float32, torch bf16 autocast, and model TFLOP/s;
- writing: pairs/s of ``write_sequence`` (KITTI, TUM, CSV, trajectory PNG);
- end to end, flow and model overlapping as the library lets them: all four implementations with
  ``--workers`` flow processes (default: the usable cores); plus two probes for JAX float32: a
  deeper flow queue (``frames.PAIRS_PER_WORKER`` raised for the run, so a whole batch of pairs is
  in flight while the model runs: what a fix would give) and, in the default setting, the CLI's
  default ``--workers`` (cores − 1, i.e. 1 here: flow in the main process, no overlap at all).

``Σ stages ÷ e2e`` compares the stages timed alone (decode + flow with ``--workers``, the model
scaled to all pairs, writing) with the end-to-end time: 1.0 is no overlap at all, 2.0 the most
two equal stages could gain.

Also a 2048² matrix product in both frameworks and both dtypes, each round, and a probe of the
XLA:CPU options that reach oneDNN / YNNPACK (the HLO they produce and the rate they give), with a
child process under ``ONEDNN_DEFAULT_FPMATH_MODE=BF16`` and ``ONEDNN_VERBOSE=1`` to see which
oneDNN kernel XLA's oneDNN fusion runs.

A pair yields one pose, so end-to-end "frames/s" is pairs/s (N frames give N − 1 pairs). With
``--json`` the figures are written after every round (``"complete": false`` until the last), so a
run ended early on a shared machine still leaves its rounds. A round takes about 4 minutes on a
quiet 2-core machine (twice that under other work), plus about 2 minutes to render and build.

    python benchmarks/predict.py --frames 200 --json benchmarks/results/predict.json
    python benchmarks/predict.py --frames 200 --rounds 2 --max-rounds 4 --json out.json   # until medians settle
    python benchmarks/predict.py --settings paper --paper-frames 193 --no-probes
    python benchmarks/predict.py --smoke             # tiny sizes, one round, well under a minute
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import itertools
import json
import os
import pathlib
import re
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

SCRIPT = pathlib.Path(__file__).resolve()
sys.path.insert(0, str(SCRIPT.parents[1]))  # run as a script from anywhere

import cv2  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import ml_collections  # noqa: E402
import numpy as np  # noqa: E402
from jax import lax  # noqa: E402

from benchmarks import harness  # noqa: E402
from benchmarks.train_step import forward_flops, jax_param_count  # noqa: E402
from vocal_jax import DOF_NAMES, geometry, lowering, models  # noqa: E402
from vocal_jax import config as config_lib  # noqa: E402
from vocal_jax.data import footage as footage_lib  # noqa: E402
from vocal_jax.synth.dataset import synthesize  # noqa: E402
from vocal_jax.inference import predict_rows, to_metric  # noqa: E402
from vocal_jax.parallel import global_batch, make_mesh  # noqa: E402
from vocal_jax.predict import LoadedRun, Trajectory, flow_batches, load_run, predict_footage, write_sequence  # noqa: E402
from vocal_jax.state import build_model, create_train_state  # noqa: E402
from vocal_jax.checkpoints import make_manager, save  # noqa: E402

PACKAGES = ("jax", "jaxlib", "flax", "orbax-checkpoint", "numpy", "opencv-python-headless", "torch")
FRAME_SIZE = (1241, 376)  # KITTI's grey camera, (width, height)
KITTI_RATE_FPS = 10.0  # KITTI's own frame rate: the "toward real time" target
MATMUL_SIZE = 2048
MATMUL_REPEATS = 5
SEQUENCE = "00"
SEED = 0
CHECKPOINT_STEP = 1
VIDEO_CODEC = "MJPG"
VIDEO_FPS = footage_lib.DEFAULT_FPS
# Label statistics stored in the checkpoint (metres, radians per pair): plausible car motion.
LABEL_MEAN = (0.0, 0.0, 0.8, 0.0, 0.0, 0.0)
LABEL_STD = (0.02, 0.01, 0.3, 0.002, 0.01, 0.002)
# The XLA-option probe's convolution: ResNet-18's 56² 3×3 64→64 layer at 224² input, batch 8.
PROBE_CONV = {"batch": 8, "side": 56, "channels": 64, "window": 3}
PROBE_REPEATS = 3
FPMATH_CHILD_TIMEOUT_S = 300
STABLE_FRACTION = 0.05  # --max-rounds: stop once a round moves no end-to-end median by more
ONEDNN_FUSION = {"xla_cpu_use_onednn": True, "xla_cpu_experimental_onednn_fusion_type": "LIBRARY_FUSION_TYPE_DOT"}
JAX_IMPLS = ("jax_fp32", "jax_bf16")
TORCH_IMPLS = ("torch_fp32", "torch_bf16")
MODEL_IMPLS = ("jax_fp32", "torch_fp32", "jax_bf16", "torch_bf16")  # the interleaving order

SMOKE = {
    "frames": 9, "paper_frames": 9, "size": (160, 120), "rounds": 1, "matmul": 256,
    "probe_conv": {"batch": 1, "side": 14, "channels": 16, "window": 3},
    "probe_options": ("project (lowering.CPU)", "oneDNN fusion: dot"),
    "default_sets": ("model.width=4", "model.decoder=(8, 4)", "model.input_size=16", "data.crop=64", "eval.batch_size=4"),
    "paper_sets": ("model.width=4", "model.decoder=(8, 4)", "model.input_size=64", "data.crop=64", "eval.batch_size=4"),
}


@dataclasses.dataclass(frozen=True)
class Setting:
    """One size: the config it starts from, its overrides, the frames it runs on."""

    name: str
    config: str
    overrides: tuple[str, ...]
    frames: int
    model_batches: int  # batches timed in the model-alone stage (0: every batch of the footage)


# ---------------------------------------------------------------------------------------------
# Footage and run folders.


def render_footage(root: pathlib.Path, *, frames: int, size: tuple[int, int]) -> tuple[pathlib.Path, float]:
    """A synthetic KITTI-layout sequence and the same frames as an MJPG .avi; returns (video, render s)."""
    start = time.perf_counter()
    synthesize(root, [SEQUENCE], frames=frames, seed=SEED, size=size, progress=False)
    seconds = time.perf_counter() - start
    video = root / f"{SEQUENCE}.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*VIDEO_CODEC), VIDEO_FPS, size, isColor=False)
    try:
        for frame, _ in footage_lib.kitti_footage(root, SEQUENCE).frames():
            writer.write(frame)
    finally:
        writer.release()
    return video, seconds


def first_frames(footage: footage_lib.Footage, n: int) -> footage_lib.Footage:
    """The same source, stopped after ``n`` frames (the library's own reader underneath)."""
    if n >= footage.count:
        return footage
    read = footage.frames
    return dataclasses.replace(footage, count=n, frames=lambda: itertools.islice(read(), n))


def setting_config(setting: Setting, root: pathlib.Path, size: tuple[int, int], dtype: str) -> ml_collections.ConfigDict:
    """The resolved config of one setting at one compute dtype."""
    cfg = config_lib.load_config(setting.config)
    sets = [f"model.dtype={dtype}", *setting.overrides]
    if cfg.data.synthetic.enabled:
        sets.append(f"data.synthetic.size={size[0]}x{size[1]}")
    else:
        sets.append(f"data.root={root}")  # so predict knows the training frame size
    config_lib.apply_overrides(cfg, sets)
    return config_lib.resolve_paths(cfg)


def initial_state(cfg: ml_collections.ConfigDict) -> Any:
    """The train state ``vocal-jax train`` starts from (as vocal_jax/loop.py builds it)."""
    model, _, tx = build_model(cfg, lowering.for_backend())
    return create_train_state(jax.random.PRNGKey(SEED), model, tx, input_size=cfg.model.input_size, mesh=make_mesh())


def make_run(folder: pathlib.Path, cfg: ml_collections.ConfigDict, state: Any) -> pathlib.Path:
    """A run folder as training leaves it: config.json and one orbax checkpoint of ``state``."""
    folder.mkdir(parents=True)
    config_json = config_lib.to_json(cfg)
    (folder / "config.json").write_text(config_json)
    manager = make_manager(folder, keep=1)
    meta = {"label_mean": list(LABEL_MEAN), "label_std": list(LABEL_STD), "config": json.loads(config_json), "dof": list(DOF_NAMES)}
    save(manager, CHECKPOINT_STEP, state, loader={}, meta=meta)
    manager.wait_until_finished()
    manager.close()
    return folder


def compile_predict(run: LoadedRun) -> float:
    """Compile the run's prediction program on one batch of zeros; returns the seconds it took."""
    size = int(run.config.model.input_size)
    (x,) = global_batch(run.mesh, np.zeros((run.batch_size, size, size, 2), np.float32))
    start = time.perf_counter()
    jax.block_until_ready(run.predict(run.variables, x))
    return time.perf_counter() - start


# ---------------------------------------------------------------------------------------------
# The PyTorch twin of the heads, inference only.


class TorchHeads:
    """The six heads of ``benchmarks/torch_twin.py`` in eval mode: ``(B, S, S, 2) → (6, B)`` predictions."""

    def __init__(self, cfg: ml_collections.ConfigDict, *, bf16: bool) -> None:
        import torch

        from benchmarks import torch_twin

        torch.manual_seed(SEED)
        self.torch = torch
        self.bf16 = bf16
        twin = torch_twin.TorchTwin(width=int(cfg.model.width), decoder=tuple(cfg.model.decoder), heads=models.NUM_HEADS)
        self.twin = twin.eval().to(memory_format=torch.channels_last)
        self.params_per_head = torch_twin.parameter_count(twin.heads[0])

    def __call__(self, flow: np.ndarray) -> np.ndarray:
        torch = self.torch
        x = torch.from_numpy(flow).permute(0, 3, 1, 2).contiguous(memory_format=torch.channels_last)
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):
            _, predictions = self.twin(x)  # features are computed too, as in the JAX program
        return predictions.float().numpy()


def stream_times(stamps: list[float | None], fps: float) -> np.ndarray:
    """The timestamps ``predict_footage`` writes: the stream's own, else index ÷ fps."""
    if any(s is None for s in stamps):
        return np.arange(len(stamps)) / fps
    return np.asarray(stamps, np.float64)


def torch_predict_footage(heads: TorchHeads, run: LoadedRun, footage: footage_lib.Footage, out: pathlib.Path, *, workers: int) -> int:
    """``predict_footage`` with the torch heads in place of the JAX program; returns the pairs."""
    stamps: list[float | None] = []
    flows = footage_lib.stream_flows(footage, spec=run.window, workers=workers, times=stamps)
    predictions = np.concatenate([heads(batch["flow"])[:, :valid] for batch, valid in flow_batches(flows, run.batch_size)], axis=1)
    motion = to_metric(predictions, run.label_mean, run.label_std)
    trajectory = Trajectory(motion=motion, poses=geometry.chain(geometry.se3_from_6dof(motion)), rows={"predictions": predictions})
    write_sequence(out, footage.name, trajectory, stream_times(stamps, footage.fps))
    return len(motion)


@contextlib.contextmanager
def cli_like_workers() -> Iterator[None]:
    """Spawned flow workers import what the CLI's import, not what this script imports.

    A "spawn" child runs the parent's main script (``__main__.__file__``, or its module
    ``__spec__``) before its first task. ``vocal-jax predict``'s main is the console script,
    which imports ``vocal_jax.cli`` (0.2 s: numpy, cv2, the config); this script's imports
    JAX, flax, orbax and the model, seconds per worker that the real command does not pay.
    The workers need nothing from this module (they run ``vocal_jax.flow.pair_flow``), so
    while the pipelines run, the main module is hidden from them.
    """
    main_module = sys.modules["__main__"]
    saved = {k: main_module.__dict__[k] for k in ("__file__", "__spec__") if k in main_module.__dict__}
    main_module.__dict__.pop("__file__", None)
    main_module.__spec__ = None
    try:
        yield
    finally:
        main_module.__dict__.update(saved)


@contextlib.contextmanager
def flow_queue(pairs_per_worker: int) -> Iterator[None]:
    """Temporarily raise ``frames.PAIRS_PER_WORKER`` (the flow pairs in flight per worker)."""
    saved = footage_lib.PAIRS_PER_WORKER
    footage_lib.PAIRS_PER_WORKER = pairs_per_worker
    try:
        yield
    finally:
        footage_lib.PAIRS_PER_WORKER = saved


# ---------------------------------------------------------------------------------------------
# Matrix products and XLA options.


def jax_matmul_rate(dtype: str, *, n: int, compiler_options: dict[str, Any] | None) -> tuple[float, list[str]]:
    """(FLOP/s of an n³ JAX product, the library kinds and ops its compiled HLO holds)."""
    a = jax.random.normal(jax.random.key(0), (n, n), jnp.dtype(dtype))
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.dtype(dtype))
    compiled = jax.jit(lambda a, b: a @ b, compiler_options=compiler_options).lower(a, b).compile()
    t = harness.time_call(lambda: compiled(a, b), repeats=MATMUL_REPEATS, warmup=1)
    return 2.0 * n**3 / t.min_s, hlo_kinds(compiled.as_text())


def torch_matmul_rate(dtype: str, *, n: int) -> float:
    """FLOP/s of an n³ torch product (float32, or bfloat16 tensors) under inference mode."""
    import torch

    torch_dtype = torch.bfloat16 if dtype == "bfloat16" else torch.float32
    a, b = torch.randn(n, n, dtype=torch_dtype), torch.randn(n, n, dtype=torch_dtype)
    with torch.inference_mode():
        t = harness.time_call(lambda: a @ b, repeats=MATMUL_REPEATS, warmup=1, sync=lambda r: r)
    return 2.0 * n**3 / t.min_s


def hlo_kinds(text: str) -> list[str]:
    """What the compiled HLO runs on: library fusions, custom calls, plain dots and convolutions, converts."""
    kinds = set(re.findall(r'"kind":"(__\w+)"', text)) | set(re.findall(r'custom_call_target="([^"]+)"', text))
    kinds |= {op for op in ("dot", "convolution", "convert") if re.search(rf"= \S+ {op}\(", text)}
    return sorted(kinds)


def probe_conv_rate(dtype: str, compiler_options: dict[str, Any] | None, shape: dict[str, int]) -> tuple[float, list[str]]:
    """(FLOP/s, HLO kinds) of one 3×3 convolution of ``shape`` (``PROBE_CONV``: ResNet-18's), forward."""
    n, side, c, k = (shape[key] for key in ("batch", "side", "channels", "window"))
    x = jax.random.normal(jax.random.key(0), (n, side, side, c), jnp.dtype(dtype))
    w = jax.random.normal(jax.random.key(1), (k, k, c, c), jnp.dtype(dtype))
    conv = lambda x, w: lax.conv_general_dilated(x, w, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC"))
    compiled = jax.jit(conv, compiler_options=compiler_options).lower(x, w).compile()
    t = harness.time_call(lambda: compiled(x, w), repeats=PROBE_REPEATS, warmup=1)
    return 2.0 * n * side * side * k * k * c * c / t.min_s, hlo_kinds(compiled.as_text())


def xla_option_sets() -> dict[str, dict[str, Any] | None]:
    """The XLA:CPU option sets tried (every one exists in this jaxlib; see RESULTS.md "predict")."""
    project = lowering.CPU.compiler_options or {}
    ynn = project.get("xla_cpu_experimental_ynn_fusion_type", "")
    return {
        "none (XLA defaults)": None,
        "project (lowering.CPU)": dict(project),
        "YNNPACK also for convolutions": {"xla_cpu_experimental_ynn_fusion_type": ynn + ",LIBRARY_FUSION_TYPE_INDIVIDUAL_CONVOLUTION"},
        "oneDNN custom call": {**project, "xla_cpu_use_onednn": True, "xla_cpu_experimental_onednn_custom_call": True},
        "oneDNN fusion: dot": {**project, **ONEDNN_FUSION},
        "oneDNN fusion: individual convolution": {
            **project, "xla_cpu_use_onednn": True, "xla_cpu_experimental_onednn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_CONVOLUTION",
        },
    }


def probe_xla_options(*, n: int, conv_shape: dict[str, int], only: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Matmul and convolution rate and HLO under each option set (or those named), float32 and bfloat16."""
    rows = []
    for name, options in xla_option_sets().items():
        if only is not None and name not in only:
            continue
        for dtype in ("float32", "bfloat16"):
            row: dict[str, Any] = {"options": name, "compiler_options": options, "dtype": dtype, "load_1m_at_start": round(os.getloadavg()[0], 2)}
            calls = {
                "matmul": lambda: jax_matmul_rate(dtype, n=n, compiler_options=options),
                "conv": lambda: probe_conv_rate(dtype, options, conv_shape),
            }
            for what, fn in calls.items():
                try:
                    rate, kinds = fn()
                    row[f"{what}_tflops_per_s"], row[f"{what}_hlo"] = rate / 1e12, kinds
                except Exception as err:  # noqa: BLE001 - an option this jaxlib refuses is a finding
                    row[f"{what}_error"] = str(err).splitlines()[0][:200]
            rows.append(row)
    return rows


def fpmath_child(n: int) -> dict[str, Any]:
    """In a child under ONEDNN_DEFAULT_FPMATH_MODE=BF16: float32 matmuls, plain and on XLA's oneDNN fusion.

    oneDNN reads the variable once, at its first primitive, and torch's own oneDNN would read
    it too (its float32 would then be bf16), so it is set only in a child process that never
    imports torch. ``ONEDNN_VERBOSE=1`` names each kernel oneDNN runs.
    """
    env = {**os.environ, "ONEDNN_DEFAULT_FPMATH_MODE": "BF16", "ONEDNN_VERBOSE": "1"}
    cmd = [sys.executable, str(SCRIPT), "--fpmath-child", "--matmul-size", str(n)]
    try:
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=FPMATH_CHILD_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {FPMATH_CHILD_TIMEOUT_S} s"}
    lines = out.stdout.splitlines()
    result = next((json.loads(line[len("RESULT "):]) for line in lines if line.startswith("RESULT ")), {"error": out.stderr[-500:]})
    kernels = sorted({m.group(1) for line in lines + out.stderr.splitlines() if (m := re.search(r",exec,cpu,matmul,([^,]+),", line))})
    return {**result, "onednn_matmul_kernels": kernels, "env": {"ONEDNN_DEFAULT_FPMATH_MODE": "BF16"}, "load_1m_at_end": round(os.getloadavg()[0], 2)}


def run_fpmath_child(n: int) -> None:
    """The child's body: prints ``RESULT {json}``."""
    plain, plain_hlo = jax_matmul_rate("float32", n=n, compiler_options=lowering.CPU.compiler_options)
    fused, fused_hlo = jax_matmul_rate("float32", n=n, compiler_options={**(lowering.CPU.compiler_options or {}), **ONEDNN_FUSION})
    print("RESULT " + json.dumps({
        "float32_project_tflops_per_s": plain / 1e12, "float32_project_hlo": plain_hlo,
        "float32_onednn_fusion_tflops_per_s": fused / 1e12, "float32_onednn_fusion_hlo": fused_hlo,
    }), flush=True)


# ---------------------------------------------------------------------------------------------
# The measurements.


class Recorder:
    """Seconds (and the 1-minute load average at the start) of every timed call, by key."""

    def __init__(self) -> None:
        self.seconds: dict[str, list[float]] = {}
        self.loads: dict[str, list[float]] = {}

    def time(self, key: str, fn: Callable[[], Any]) -> Any:
        self.loads.setdefault(key, []).append(round(os.getloadavg()[0], 2))
        start = time.perf_counter()
        result = harness.block(fn())
        self.seconds.setdefault(key, []).append(time.perf_counter() - start)
        return result

    def median(self, key: str) -> float:
        return statistics.median(self.seconds[key])


def count(iterator: Iterator[Any]) -> int:
    return sum(1 for _ in iterator)


@dataclasses.dataclass
class Prepared:
    """Everything one setting needs, built before the timed rounds."""

    setting: Setting
    footage: footage_lib.Footage
    video: footage_lib.Footage
    runs: dict[str, LoadedRun]
    torch_heads: dict[str, TorchHeads]
    compile_s: dict[str, float]
    batches: list[tuple[dict[str, np.ndarray], int]] = dataclasses.field(default_factory=list)
    trajectory: Trajectory | None = None

    @property
    def pairs(self) -> int:
        return self.footage.count - 1

    @property
    def model_pairs(self) -> int:
        return sum(valid for _, valid in self.batches)

    @property
    def model_rows(self) -> int:
        return sum(len(b["flow"]) for b, _ in self.batches)


def prepare(setting: Setting, root: pathlib.Path, video: pathlib.Path, size: tuple[int, int], runs_dir: pathlib.Path, *, torch_on: bool) -> Prepared:
    footage = first_frames(footage_lib.kitti_footage(root, SEQUENCE), setting.frames)
    clip = first_frames(footage_lib.video_footage(video), setting.frames)
    runs, heads, compile_s = {}, {}, {}
    state = None  # one initial state serves both dtypes: parameters are float32 in either
    for impl, dtype in zip(JAX_IMPLS, ("float32", "bfloat16")):
        cfg = setting_config(setting, root, size, dtype)
        state = state if state is not None else initial_state(cfg)
        runs[impl] = load_run(make_run(runs_dir / f"{setting.name}_{impl}", cfg, state))
        compile_s[impl] = compile_predict(runs[impl])
    if torch_on:
        cfg = runs["jax_fp32"].config
        heads = {impl: TorchHeads(cfg, bf16=impl == "torch_bf16") for impl in TORCH_IMPLS}
        jax_params = jax_param_count(size=int(cfg.model.input_size), width=int(cfg.model.width), decoder=tuple(cfg.model.decoder))
        if heads["torch_fp32"].params_per_head != jax_params:
            raise SystemExit(f"parameter counts of one head differ: torch {heads['torch_fp32'].params_per_head}, JAX {jax_params}")
        side = int(cfg.model.input_size)
        for impl, h in heads.items():  # oneDNN creates its kernels on the first call of each shape
            start = time.perf_counter()
            h(np.zeros((runs["jax_fp32"].batch_size, side, side, 2), np.float32))
            compile_s[impl] = time.perf_counter() - start
    return Prepared(setting, footage, clip, runs, heads, compile_s)


def model_call(p: Prepared, impl: str) -> Callable[[], Any]:
    """The model alone over the prepared batches of ready flow windows."""
    if impl in p.runs:
        run = p.runs[impl]
        return lambda: predict_rows(run.predict, run.variables, run.mesh, p.batches, keep_features=False)
    heads = p.torch_heads[impl]
    return lambda: [heads(b["flow"]) for b, _ in p.batches]


def measure_stages(p: Prepared, rec: Recorder, out: pathlib.Path, *, workers: Sequence[int], impls: Sequence[str]) -> None:
    """One round of each stage alone."""
    name, spec = p.setting.name, p.runs["jax_fp32"].window
    rec.time(f"{name}/decode_png", lambda: count(p.footage.frames()))
    rec.time(f"{name}/decode_video", lambda: count(p.video.frames()))
    for k in workers:
        flows = rec.time(f"{name}/flow_w{k}", lambda: list(footage_lib.stream_flows(p.footage, spec=spec, workers=k)))
    if not p.batches:
        batches = list(flow_batches(flows, p.runs["jax_fp32"].batch_size))
        p.batches = batches[: p.setting.model_batches] if p.setting.model_batches else batches
        run = p.runs["jax_fp32"]
        rows = predict_rows(run.predict, run.variables, run.mesh, p.batches, keep_features=False)
        motion = to_metric(rows["predictions"], run.label_mean, run.label_std)
        p.trajectory = Trajectory(motion=motion, poses=geometry.chain(geometry.se3_from_6dof(motion)), rows=rows)
        write_sequence(out / "warm", p.footage.name, p.trajectory, np.arange(len(motion) + 1) / p.footage.fps)  # imports the plotting
    for impl in impls:
        rec.time(f"{name}/model_{impl}", model_call(p, impl))
    times = np.arange(p.model_pairs + 1) / p.footage.fps
    rec.time(f"{name}/write", lambda: write_sequence(out / "write", p.footage.name, p.trajectory, times))


def measure_end_to_end(p: Prepared, rec: Recorder, out: pathlib.Path, *, workers: int, impls: Sequence[str], probes: bool) -> None:
    """One round of the whole pipeline per implementation (and the probes)."""
    name = p.setting.name
    for impl in impls:
        target = out / f"{name}_{impl}"
        if impl in p.runs:
            rec.time(f"{name}/e2e_{impl}", lambda: predict_footage(p.runs[impl], p.footage, target, workers=workers, progress=False))
        else:
            rec.time(f"{name}/e2e_{impl}", lambda: torch_predict_footage(p.torch_heads[impl], p.runs["jax_fp32"], p.footage, target, workers=workers))
    if not probes:
        return
    run = p.runs["jax_fp32"]
    if name == "default":  # at the paper's size the in-process flow is the sum of the stages (slow model)
        cli = out / f"{name}_cli"
        rec.time(f"{name}/e2e_jax_fp32_cli_workers", lambda: predict_footage(run, p.footage, cli, workers=cli_default_workers(), progress=False))
    deep = -(-run.batch_size // workers) + footage_lib.PAIRS_PER_WORKER
    with flow_queue(deep):
        rec.time(f"{name}/e2e_jax_fp32_deep_queue", lambda: predict_footage(run, p.footage, out / f"{name}_deep", workers=workers, progress=False))


def stable(rec: Recorder, names: Sequence[str], impls: Sequence[str]) -> bool:
    """True when the last round moved no end-to-end median by more than ``STABLE_FRACTION``."""
    for name in names:
        for impl in impls:
            seconds = rec.seconds[f"{name}/e2e_{impl}"]
            before, now = statistics.median(seconds[:-1]), statistics.median(seconds)
            if abs(now - before) > STABLE_FRACTION * before:
                return False
    return True


def enable_compilation_cache() -> None:
    """As ``vocal-jax`` does (vocal_jax/cli.py): compiled programs kept on disk, in the same place."""
    if not jax.config.jax_compilation_cache_dir:
        base = pathlib.Path(os.environ.get("XDG_CACHE_HOME", pathlib.Path.home() / ".cache"))
        jax.config.update("jax_compilation_cache_dir", str(base / "vocal-jax" / "xla"))


def cli_default_workers() -> int:
    """``vocal-jax predict``'s default ``--workers`` (vocal_jax/cli.py): cores − 1."""
    return max(1, (os.cpu_count() or 2) - 1)


def summarise(p: Prepared, rec: Recorder, *, workers: Sequence[int], e2e_workers: int) -> dict[str, Any]:
    """Medians → frames/s per stage and end to end, model TFLOP/s, the overlap check."""
    name, cfg = p.setting.name, p.runs["jax_fp32"].config
    size, width, decoder = int(cfg.model.input_size), int(cfg.model.width), tuple(cfg.model.decoder)
    flops_per_row = models.NUM_HEADS * forward_flops(size=size, width=width, decoder=decoder)

    def entry(key: str, units: int) -> dict[str, Any]:
        med = rec.median(key)
        return {"per_s": units / med, "seconds_median": med, "seconds_rounds": rec.seconds[key], "load_1m_at_start": rec.loads[key]}

    stages: dict[str, Any] = {
        "decode_png": entry(f"{name}/decode_png", p.footage.count),
        "decode_video": entry(f"{name}/decode_video", p.video.count),
        **{f"decode_flow_w{k}": entry(f"{name}/flow_w{k}", p.pairs) for k in workers},
        "write": entry(f"{name}/write", p.model_pairs),
        "model": {},
    }
    for impl in MODEL_IMPLS:
        key = f"{name}/model_{impl}"
        if key in rec.seconds:
            e = entry(key, p.model_pairs)
            e["model_tflops_per_s"] = flops_per_row * p.model_rows / e["seconds_median"] / 1e12
            stages["model"][impl] = e
    e2e = {key.split("/e2e_", 1)[1]: entry(key, p.pairs) for key in rec.seconds if key.startswith(f"{name}/e2e_")}
    # If flow and model did not overlap at all, the end-to-end time is the sum of the stages.
    flow_s = stages[f"decode_flow_w{e2e_workers}"]["seconds_median"] if f"decode_flow_w{e2e_workers}" in stages else None
    overlap = {}
    for impl, model in stages["model"].items():
        if impl in e2e and flow_s is not None:
            model_s = model["seconds_median"] * p.pairs / p.model_pairs
            write_s = stages["write"]["seconds_median"]
            serial = flow_s + model_s + write_s
            e2e_s = e2e[impl]["seconds_median"]
            overlap[impl] = {"sum_of_stages_s": serial, "end_to_end_s": e2e_s, "sum_over_end_to_end": serial / e2e_s}
    return {
        "config": {
            "config": p.setting.config, "overrides": list(p.setting.overrides), "frames": p.footage.count, "pairs": p.pairs,
            "window": dataclasses.asdict(p.runs["jax_fp32"].window), "width": width, "decoder": list(decoder),
            "batch_size": p.runs["jax_fp32"].batch_size, "model_pairs": p.model_pairs, "model_rows": p.model_rows,
            "forward_gflop_per_pair_six_heads": flops_per_row / 1e9, "compile_s": p.compile_s, "e2e_workers": e2e_workers,
        },
        "stages": stages, "end_to_end": e2e, "overlap": overlap,
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Render, build the runs, time everything in interleaved rounds; returns the JSON payload."""
    size = SMOKE["size"] if args.smoke else FRAME_SIZE
    enable_compilation_cache()
    torch_on = not args.no_torch
    if torch_on:
        import torch

        torch.set_num_threads(args.threads)
    paper_sets = tuple(SMOKE["paper_sets"]) if args.smoke else ()
    default_sets = tuple(SMOKE["default_sets"]) if args.smoke else ()
    settings = [
        Setting("default", "synthetic", default_sets, args.frames, 0),
        Setting("paper", "kitti", paper_sets, args.paper_frames, args.paper_model_batches),
    ]
    settings = [s for s in settings if s.name in args.settings]
    impls = [i for i in MODEL_IMPLS if torch_on or i in JAX_IMPLS]
    workers = sorted(set(args.flow_workers))
    rec = Recorder()
    matmul: dict[str, list[float]] = {}
    phases: dict[str, float] = {}
    extra: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="vocal-predict-bench-") as tmp:
        tmp_path = pathlib.Path(tmp)
        video, render_s = render_footage(tmp_path / "data", frames=max(s.frames for s in settings), size=size)
        phases["render"] = render_s
        start = time.perf_counter()
        prepared = [prepare(s, tmp_path / "data", video, size, tmp_path / "runs", torch_on=torch_on) for s in settings]
        phases["build_runs_and_compile"] = time.perf_counter() - start
        if not args.no_xla_probe:
            start = time.perf_counter()
            conv_shape, only = (SMOKE["probe_conv"], SMOKE["probe_options"]) if args.smoke else (PROBE_CONV, None)
            extra["xla_options"] = probe_xla_options(n=args.matmul_size, conv_shape=conv_shape, only=only)
            extra["onednn_fpmath_bf16_child"] = fpmath_child(args.matmul_size)
            phases["xla_probe"] = time.perf_counter() - start
        payload: dict[str, Any] = {}
        with cli_like_workers():
            for r in range(max(args.rounds, args.max_rounds)):
                if r >= args.rounds and stable(rec, [p.setting.name for p in prepared], impls):
                    break
                start = time.perf_counter()
                order = impls if r % 2 == 0 else impls[::-1]
                for dtype in ("float32", "bfloat16"):
                    rate, _ = jax_matmul_rate(dtype, n=args.matmul_size, compiler_options=lowering.CPU.compiler_options)
                    matmul.setdefault(f"jax_{dtype}", []).append(rate / 1e12)
                    if torch_on:
                        matmul.setdefault(f"torch_{dtype}", []).append(torch_matmul_rate(dtype, n=args.matmul_size) / 1e12)
                for p in prepared:
                    measure_stages(p, rec, tmp_path / "out" / str(r), workers=workers, impls=order)
                    measure_end_to_end(p, rec, tmp_path / "out" / str(r), workers=args.workers, impls=order, probes=not args.no_probes)
                phases[f"round_{r + 1}"] = time.perf_counter() - start
                print(f"round {r + 1}: {phases[f'round_{r + 1}']:.0f} s, load {os.getloadavg()[0]:.2f}", file=sys.stderr, flush=True)
                payload = assemble(args, prepared, rec, matmul, phases, extra, size=size, workers=workers, torch_on=torch_on)
                if args.json:  # after every round: a shared machine may end the run before the last
                    harness.write_json(args.json, {**payload, "complete": False})
    return {**payload, "complete": True}


def assemble(
    args: argparse.Namespace, prepared: Sequence[Prepared], rec: Recorder, matmul: dict[str, list[float]], phases: dict[str, float],
    extra: dict[str, Any], *, size: tuple[int, int], workers: Sequence[int], torch_on: bool,
) -> dict[str, Any]:
    """The JSON payload from the rounds so far."""
    results = {p.setting.name: summarise(p, rec, workers=workers, e2e_workers=args.workers) for p in prepared}
    config = {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items()}
    machine = harness.machine_info(PACKAGES)
    machine["threads"] = {"torch": args.threads if torch_on else None, "jax": "XLA default: one per usable core"}
    return {
        "config": {**config, "frame_size": list(size), "cli_default_workers": cli_default_workers(), "kitti_rate_fps": KITTI_RATE_FPS,
                   "rounds_run": len(next(iter(matmul.values())))},
        "settings": results,
        "matmul_tflops_per_s": {k: {"median": statistics.median(v), "rounds": v, "n": args.matmul_size} for k, v in matmul.items()},
        **extra,
        "phase_s": dict(phases),
        "targets": targets(results),
        "machine": machine,
    }


def targets(results: dict[str, Any]) -> dict[str, Any]:
    """The issue's targets at the paper's size: JAX ≥ the float32 twin pipeline; toward 10 frames/s."""
    paper = results.get("paper", {}).get("end_to_end", {})
    if "jax_fp32" not in paper:
        return {}
    jax_fps = {impl: paper[impl]["per_s"] for impl in JAX_IMPLS if impl in paper}
    best = max(jax_fps.values())
    out: dict[str, Any] = {"paper_jax_frames_per_s": jax_fps, "kitti_rate_fps": KITTI_RATE_FPS, "best_jax_fraction_of_kitti_rate": best / KITTI_RATE_FPS}
    if "torch_fp32" in paper:
        torch_fps = paper["torch_fp32"]["per_s"]
        out["torch_fp32_frames_per_s"] = torch_fps
        out["jax_fp32_over_torch_fp32"] = jax_fps["jax_fp32"] / torch_fps
        out["jax_at_least_torch_fp32"] = best >= torch_fps
    return out


# ---------------------------------------------------------------------------------------------
# Report.


def report(payload: dict[str, Any]) -> str:
    """The printed tables."""
    m = payload["machine"]
    lines = [f"{m['cpu']}, {m['cpu_cores_usable']} cores, load {m['load_average_1m']} at the end; frames/s = pairs/s"]
    mm = payload["matmul_tflops_per_s"]
    lines.append("matmul " + ", ".join(f"{k} {v['median']:.3f}" for k, v in mm.items()) + f" TFLOP/s ({next(iter(mm.values()))['n']}³)")
    lines.append("phases (s): " + ", ".join(f"{k} {v:.0f}" for k, v in payload["phase_s"].items()))
    for name, s in payload["settings"].items():
        c = s["config"]
        lines.append(f"\n{name}: config {c['config']}, window {c['window']}, width {c['width']}, decoder {c['decoder']}, "
                     f"batch {c['batch_size']}, {c['pairs']} pairs, flow workers {c['e2e_workers']}")
        rows = []
        for impl, e in s["end_to_end"].items():
            model = s["stages"]["model"].get(impl, {})
            ov = s["overlap"].get(impl, {})
            rows.append({"impl": impl, "e2e": e["per_s"], "model": model.get("per_s"), "tflops": model.get("model_tflops_per_s"),
                         "serial": ov.get("sum_over_end_to_end"), "load": statistics.median(e["load_1m_at_start"])})
        lines.append(harness.format_table(rows, [("impl", "impl", "s"), ("e2e", "end-to-end frames/s", ".2f"), ("model", "model alone frames/s", ".2f"),
                                                 ("tflops", "model TFLOP/s", ".3f"), ("serial", "Σ stages ÷ e2e", ".2f"), ("load", "load", ".2f")]))
        st = s["stages"]
        lines.append("stages/s: " + ", ".join(f"{k} {v['per_s']:.1f}" for k, v in st.items() if k != "model"))
    t = payload.get("targets")
    if t:
        jax_fps = ", ".join(f"{k} {v:.2f}" for k, v in t["paper_jax_frames_per_s"].items())
        line = f"\npaper size: JAX {jax_fps} frames/s; {t['best_jax_fraction_of_kitti_rate']:.0%} of KITTI's {t['kitti_rate_fps']:.0f} frames/s"
        if "torch_fp32_frames_per_s" in t:
            line += f"; torch fp32 {t['torch_fp32_frames_per_s']:.2f}, JAX fp32 ÷ torch fp32 {t['jax_fp32_over_torch_fp32']:.2f}"
        lines.append(line)
    for row in payload.get("xla_options", []):
        cells = [
            f"{w} {row[f'{w}_tflops_per_s']:.3f} TFLOP/s {row[f'{w}_hlo']}" if f"{w}_tflops_per_s" in row else f"{w} error: {row.get(f'{w}_error')}"
            for w in ("matmul", "conv")
        ]
        lines.append(f"  {row['options']:<40s} {row['dtype']:<9s} " + " | ".join(cells))
    child = payload.get("onednn_fpmath_bf16_child")
    if child:
        lines.append(f"  ONEDNN_DEFAULT_FPMATH_MODE=BF16 child: {json.dumps(child)}")
    return "\n".join(lines)


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    cores = len(os.sched_getaffinity(0))
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=200, help="frames of the default setting (the footage is rendered once, this long)")
    p.add_argument("--paper-frames", type=int, default=129, help="frames of the paper setting (the first ones of the same footage)")
    p.add_argument("--paper-model-batches", type=int, default=1, help="batches timed in the paper setting's model-alone stage (0: all)")
    p.add_argument("--settings", nargs="+", choices=("default", "paper"), default=["default", "paper"])
    p.add_argument("--rounds", type=int, default=2, help="interleaved rounds; medians over rounds are reported")
    p.add_argument("--max-rounds", type=int, default=0,
                   help=f"go on past --rounds, up to this many, until a round moves no end-to-end median by more than {STABLE_FRACTION * 100:.0f} %%")
    p.add_argument("--workers", type=int, default=cores, help="flow worker processes end to end (default: the usable cores)")
    p.add_argument("--flow-workers", type=int, nargs="+", default=[1, 2], help="worker counts of the decode+flow stage")
    p.add_argument("--threads", type=int, default=cores, help="torch intra-op threads (XLA uses one per core)")
    p.add_argument("--matmul-size", type=int, default=MATMUL_SIZE)
    p.add_argument("--no-torch", action="store_true", help="JAX only")
    p.add_argument("--no-probes", action="store_true", help="skip the JAX float32 end-to-end probes (deep flow queue, CLI workers)")
    p.add_argument("--no-xla-probe", action="store_true", help="skip the XLA-option and oneDNN fpmath probes")
    p.add_argument("--smoke", action="store_true", help="tiny sizes, one round: checks the benchmark runs (figures mean nothing)")
    p.add_argument("--fpmath-child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--json", type=pathlib.Path, help="write the figures here")
    args = p.parse_args(argv)
    if args.smoke:
        args.frames, args.paper_frames, args.matmul_size = SMOKE["frames"], SMOKE["paper_frames"], SMOKE["matmul"]
        args.rounds, args.max_rounds = SMOKE["rounds"], 0
    if args.workers not in args.flow_workers:
        args.flow_workers = [*args.flow_workers, args.workers]
    return args


def main(argv: Sequence[str] | None = None) -> dict[str, Any] | None:
    args = parse_args(argv)
    if args.fpmath_child:
        run_fpmath_child(args.matmul_size)
        return None
    payload = run(args)
    print(report(payload))
    if args.json:
        harness.write_json(args.json, payload)
    return payload


if __name__ == "__main__":
    main()
