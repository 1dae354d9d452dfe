"""Can the input pipeline keep the training step fed? grain batches/s against steps/s.

Both rates are measured in one run on the built-in default (``configs/synthetic.py``, or any
``--config``): the loader is the one ``vocal-jax train`` uses (``pipeline.train_dataset`` +
``pipeline.train_iterator``, global batch, shuffled, from the memory-mapped flow cache), read
with 0 (in this process), 1 and 2 grain workers; the step is the real jit-compiled step of the
same config (``state.build_model`` + ``train.make_train_step``) on one batch of that loader. The
figure of merit is ``loader batches/s ÷ step steps/s``; the target is at least 3.

The data are the config's own: rendered and flow-prepared on first use exactly as
``vocal-jax train`` does (``loop.prepare_data``), then reused from the cache.

    python benchmarks/pipeline.py --json out.json
    python benchmarks/pipeline.py --config kitti --set data.root=/data/kitti   # real KITTI
"""

from __future__ import annotations

import argparse
import itertools
import pathlib
import sys
from collections.abc import Sequence
from typing import Any

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # run as a script from anywhere

import jax  # noqa: E402

from benchmarks import harness  # noqa: E402
from vocal_jax import config as config_lib  # noqa: E402
from vocal_jax import loop, lowering, train  # noqa: E402
from vocal_jax import state as state_lib  # noqa: E402
from vocal_jax.data import pipeline  # noqa: E402
from vocal_jax.parallel import global_batch, make_mesh  # noqa: E402

PACKAGES = ("jax", "jaxlib", "grain", "numpy")
TARGET = 3.0


def loader_rate(dataset: Any, *, workers: int, batches: int, repeats: int) -> harness.Timing:
    """Seconds to draw ``batches`` batches from a fresh iterator with ``workers`` workers.

    A fresh iterator per repeat would time the worker start-up; instead one iterator is warmed
    (its first batches include the start-up) and consecutive slices of it are timed.
    """
    iterator = pipeline.train_iterator(dataset, workers=workers)

    def draw() -> None:
        for batch in itertools.islice(iterator, batches):
            assert batch["flow"].shape[0] > 0

    return harness.time_call(draw, repeats=repeats, warmup=1, sync=lambda r: r)


def step_rate(config: Any, dataset: Any, *, repeats: int) -> harness.Timing:
    """Seconds per real training step of ``config``, on one batch of its loader."""
    mesh = make_mesh()
    kernels = lowering.for_backend()
    model, _, tx = state_lib.build_model(config, kernels)
    state = state_lib.create_train_state(jax.random.PRNGKey(0), model, tx, input_size=config.model.input_size, mesh=mesh)
    batch = dataset[0]
    flow, label = global_batch(mesh, batch["flow"], batch["label"])
    step = train.make_train_step(
        mesh, model, tx, kernels=kernels, temperature=config.loss.temperature, weight=config.loss.weight, sigma=config.loss.augment_sigma
    )
    box = [state]

    def run() -> Any:
        box[0], metrics = step(box[0], flow, label)
        return metrics

    return harness.time_call(run, repeats=repeats, warmup=2)


def run(args: argparse.Namespace) -> dict[str, Any]:
    config = config_lib.load_config(args.config)
    config_lib.apply_overrides(config, args.set)
    config_lib.resolve_paths(config)
    root, cache_dir = pathlib.Path(config.data.root).expanduser(), pathlib.Path(config.data.cache).expanduser()
    names = tuple(config.data.train_sequences)
    loop.prepare_data(root, cache_dir, names, synthetic=loop.render_options(config), window=config_lib.flow_window(config),
                      workers=config.data.prepare_workers, progress=True)
    batch_size = int(config.train.batch_size)
    dataset = pipeline.train_dataset(pipeline.PairReader(str(cache_dir), names), batch_size=batch_size, seed=0)
    step = step_rate(config, dataset, repeats=args.repeats)
    steps_per_s = 1.0 / step.median_s
    rows, loaders = [], {}
    for workers in args.workers:
        t = loader_rate(dataset, workers=workers, batches=args.batches, repeats=args.repeats)
        rate = args.batches / t.median_s
        loaders[str(workers)] = {"batches_per_s": rate, "ratio_to_step": rate / steps_per_s, "timing": t.as_dict()}
        rows.append({"what": f"loader, {workers} workers", "rate": rate, "x": rate / steps_per_s})
    rows.insert(0, {"what": "training step", "rate": steps_per_s, "x": 1.0})
    return {
        "config": {"config": args.config, "set": args.set, "batch_size": batch_size, "input_size": config.model.input_size,
                   "width": config.model.width, "batches": args.batches, "repeats": args.repeats, "target_ratio": TARGET},
        "step": {"steps_per_s": steps_per_s, "samples_per_s": steps_per_s * batch_size, "timing": step.as_dict()},
        "loader": loaders,
        "table": harness.format_table(rows, [("what", "", "s"), ("rate", "batches/s", ".2f"), ("x", "× step", ".1f")]),
    }


def report(payload: dict[str, Any]) -> str:
    c = payload["config"]
    return f"{c['config']}: batch {c['batch_size']}, {c['input_size']}², width {c['width']}, load {payload['machine']['load_average_1m']}\n{payload['table']}"


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = harness.parser(__doc__)
    p.add_argument("--config", default="synthetic", help="config NAME[:ARG] (default: the built-in default)")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides")
    p.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2], help="grain worker counts to time")
    p.add_argument("--batches", type=int, default=50, help="batches per timed repeat")
    p.add_argument("--repeats", type=int, default=5)
    return harness.main(p, run, report, argv, packages=PACKAGES)


if __name__ == "__main__":
    main()
