"""The built-in default: VOCAL on rendered KITTI-layout sequences of six world families, on a CPU.

On first use it renders the thirteen drives below into the user cache folder
(``~/.cache/vocal-jax/<data.synthetic.name>/``; the training and validation drives only as the
window the flow reads, docs/conventions.md §1), computes their Farneback flow on that window
plus a margin (§3: the centre 352 crop, nearly the frames' full height, at half resolution,
then resized to ``model.input_size``) and trains six narrow ResNet-18 heads. It trains on eight
drives of four world families (street, downtown, suburb, highway: §10) and tests on two of them
(05 street, 06 suburb) and on two families it never saw (07 parking, 08 countryside); the
report's "Drift by world family" compares them. Everything downstream (labels, loss,
checkpoints, evaluation) is the code path that real KITTI takes.

Run::

    vocal-jax train --out runs/synthetic          # this config is the default
    vocal-jax eval runs/synthetic

Expected on a 2-core CPU: the whole first run (rendering, flow, training, eval) in seven to ten
minutes (407 s on a Zen 5 AMD EPYC with every pyramid level, rendering done at 186 s and the flow
at 227: benchmarks/RESULTS.md, "First run": "Every pyramid level"; before it, 434–484 s with huge
pages on a 2-core Zen 3 and a Zen 5 AMD EPYC: benchmarks/RESULTS.md,
"Huge pages"; 403–590 s with 4 KiB pages on the Zen 5 in a day whose machine speed moved by a
third: "First run": "900 training steps"; with 800 steps, in one run,
602 s against 638 for the 224 window of ``synthetic:narrow``, "The wide window at half
resolution", and 551 s once the step compiled during the rendering, "The step compiled while
the data is made"). Both frames of a pair are contrast-equalised before the flow
(``data.equalize``, docs/conventions.md §3), so Farneback follows faint asphalt and dark trees,
real or rendered, and Farneback runs at half the frames' resolution (``data.flow_scale``): the
window is resized from 352 to 64 px anyway, and the flow costs a quarter; the half-resolution
region is grown so that OpenCV builds all three of Farneback's pyramid levels (docs/conventions.md
§3; without it OpenCV ran two). With 900 training steps, over the four test drives t_rel is
3.1–3.7 % and r_rel 2.3–2.8 deg/100 m over three seeds (means 3.34 % / 2.50; 3.10 % / 2.41 with
seed 0, on a Zen 5 AMD EPYC), every drive within 2.3–4.8 %, the suburb drive's two sharp turns
included (benchmarks/RESULTS.md, "Real clips": "Every pyramid level": with two levels the suburb
drive drifted 10–13 %). The worlds' asphalt is as faint as real asphalt, with lane markings on it,
their skies are as flat as real KITTI's (renderer 6's look), four manoeuvres in ten are ramps,
sharp curves at speed, and two of the drives are highways (verges, guard rails, dark
treelines). On the two real clips of ``../shared/data/kitti-real`` the forward speed is then off
by 6.9–8.3 % (highway on-ramp, path ratio 0.95–1.01) and 6.0–7.5 % (residential street, read
fast, path 1.04–1.08), the heading by 0.07–0.10° and 0.025–0.034° (the classical baseline's:
0.017° and 0.010°), three seeds. Seen from the renders' level mount (``eval --camera-pitch``: the
clips' cameras look 0.86° and 1.22° below their travel) both are read slow, by 11 % and 6 %,
the on-ramp because Farneback reads the road nearest the car short in its sharp turn (0.56 of
the ground plane's flow in the window's bottom rows, 0.26 with two pyramid levels). Each measured run (stage times, drift, machine, commit) is in
benchmarks/RESULTS.md, "First run"; ``configs/synthetic_worlds.py`` trains on more.

``--config synthetic:runlocal``: a seconds-long smoke variant (tiny data and network).

``--config synthetic:narrow``: the default until 2026-12-25, the same but for the window: the
centre 224 crop at full resolution (the paper's window, still resized to 64, so the same network
and step), and 800 steps. Three seeds on one machine (2-core AMD EPYC; benchmarks/RESULTS.md, "Real clips": "The
wide window, equalised"): over the four test drives t_rel 8.6–11.3 % (mean 9.80) and r_rel
6.0–6.8, the suburb drive 22–27 %, since its fast turns show the 224 window nothing but a
repeating facade or a flat sky; on the real on-ramp the forward speed is 5.4–6.6 % off (path
ratio 0.94–0.99), on the real residential street 6.4–13.4 % (mean 9.3 %, against the default's
11.3), read fast. Its drives are its own (``synthetic-v2-narrow``), since the training drives are
rendered as the window::

    vocal-jax train --config synthetic:narrow --out runs/narrow && vocal-jax eval runs/narrow
"""

import ml_collections

from vocal_jax.config import base_config


# docs/conventions.md §10: train on four families, test on two of them and on two never seen.
# Two of the eight training drives are highways (open verges, guard rails, dark treelines: the
# real on-ramp's scenery), which read the real clips better over three seeds, at the same cost
# (benchmarks/RESULTS.md, "Real clips": "A highway family").
WORLDS = (
    "00=street", "01=downtown", "02=suburb", "03=highway", "04=street", "05=street", "06=suburb", "07=parking", "08=countryside",
    "09=street", "10=downtown", "11=suburb", "12=highway",
)


# The flow window: nearly the frames' full height (376), resized to 64 (docs/conventions.md §3).
# Against the centre 224 crop (the ``narrow`` variant, the paper's window) it shows the suburb
# drive's fast turns something beside the repeating facade or flat sky that fills the 224 window:
# over three seeds the own drift falls from 9.80 % to 6.21, the real on-ramp's speed error from
# 6.1 % to 4.7, and the real residential street is read 10.7 % fast instead of 9.3
# (benchmarks/RESULTS.md, "Real clips": "The wide window, equalised").
CROP = 352
NARROW_CROP = 224


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
    c = base_config()
    c.data.update(
        # Eight drives: rendering only the flow window (docs/conventions.md §1) and computing the
        # flow on it (§3) made them cheap, and the sharp turns where the drift is made are rare.
        train_sequences=("00", "01", "02", "03", "09", "10", "11", "12"),
        # 05, 06: families seen in training (street, suburb); 07, 08: families never seen.
        test_sequences=("05", "06", "07", "08"),
        # Its own held-out sequence, so checkpoint selection never sees the test drives.
        val_sequences=("04",),
        flow_mode="crop_resize",  # the centre crop (docs/conventions.md §3), then resized to 64
        crop=CROP,
        # Farneback at half resolution (§3): the flow stage a quarter of the cost, and over three
        # seeds every figure within the seeds' spread of the full resolution's: own drift 6.40 %
        # against 6.21, the on-ramp 4.9 % against 4.7, the residential street 11.3 % against 10.7
        # (benchmarks/RESULTS.md, "Real clips": "Farneback at half resolution in the wide window").
        # Then it ran two pyramid levels, not three; with all three the own drift falls to 3.34 %
        # ("Every pyramid level").
        flow_scale=2,
        prepare_workers=2,
        loader_workers=0,
        # Half the pairs mirrored (docs/conventions.md §9): oncoming traffic drives only on the
        # left, the mirror shows it on both sides (measured: benchmarks/RESULTS.md, "Synthetic worlds").
        mirror=0.5,
        # Both frames' contrast equalised before the flow (CLAHE, clip 4; docs/conventions.md §3):
        # Farneback then follows real asphalt and dark trees as it follows our renders. Over three
        # seeds the own test drift falls from 17.75 % to 10.09, the on-ramp's heading error from
        # 0.144° to 0.086°; then without the speed scale (§9, 1.3 before, which was there to stop the
        # residential clip being read slow on the old flow) the on-ramp's speed is read 5.9 % off
        # instead of 10.0, the residential clip's 8.9 % instead of 11.2 (it is read fast), the own
        # drift 9.51 % (benchmarks/RESULTS.md, "Real clips": "Contrast equalised before the flow").
        equalize=4.0,
    )
    c.data.synthetic.update(enabled=True, name="synthetic-v2", frames=400, size="1241x376", seed=0, worlds=WORLDS)
    # λ 0.5 for the forward-speed head (z), the paper's 2 for the others (docs/conventions.md §5):
    # over three seeds the real clips' forward speed is read better (on-ramp 10.3 % against 13.1,
    # residential street 5.1 against 7.1), every heading as before, the own test drift 17.75 %
    # against 17.30 (benchmarks/RESULTS.md, "Real clips": "λ for the forward-speed head alone").
    c.loss.head_weights = (2.0, 2.0, 0.5, 2.0, 2.0, 2.0)
    # Width 8 (64-d features): on a 2-core CPU a step of six width-16 heads costs ~2×, and the
    # narrow heads already meet the learning target (z, pitch |error| < 0.5 × the mean's).
    c.model.update(width=8, input_size=64, decoder=(64, 32))
    # 900 steps, not 800: over three seeds the own test drift falls from 6.40 % to 5.23, the
    # on-ramp's forward speed from 4.9 % to 4.4 off, the residential street's from 11.3 to 9.5, for
    # about half a minute more of the first run (benchmarks/RESULTS.md, "Real clips": "900
    # training steps"). Validation with every checkpoint (200 steps), not twice as often: the
    # lowest validation loss was one of the last two steps', and each validation costs seconds.
    c.train.update(
        steps=900, batch_size=32, learning_rate=2e-3, warmup_steps=50, checkpoint_every=200,
        log_every=20, eval_every=200, keep_checkpoints=2, val_pairs=512, pca_fit_pairs=512,
    )
    if arg == "runlocal":
        c.data.synthetic.update(name="synthetic-runlocal", frames=40, size="621x188")
        c.data.synthetic.worlds = ("00=street", "01=suburb", "02=parking")
        c.data.update(train_sequences=("00", "01"), test_sequences=("02",), val_sequences=("02",), crop=112, prepare_workers=1)
        c.model.update(width=8, input_size=32, decoder=(16, 8))
        c.train.update(steps=6, batch_size=8, warmup_steps=1, checkpoint_every=3, log_every=1, eval_every=3, val_pairs=32, pca_fit_pairs=32)
        c.eval.batch_size = 8
    elif arg == "narrow":
        c.data.synthetic.name = "synthetic-v2-narrow"
        c.data.update(crop=NARROW_CROP, flow_scale=1)
        c.train.steps = 800  # as its figures were measured
    elif arg:
        raise ValueError(f"unknown variant {arg!r} (known: runlocal, narrow)")
    return c
