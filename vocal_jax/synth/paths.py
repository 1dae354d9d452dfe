"""Seeded car-like camera trajectories for the synthetic sequences.

A simple vehicle model is integrated at ``SIM_HZ`` and sampled at the KITTI frame rate: the
speed follows a target with limited acceleration and braking, the curvature follows a target
through a steering lag, and the target comes from a shuffled deck of manoeuvres so that every
minute or so of driving holds cruising, gentle curves, turns of both signs, ramps (sharp
curves taken at speed) and a stop. The road has gentle grades; the camera nods with braking
and acceleration, banks a little in turns and carries small smooth suspension jitter. The labels
(docs/conventions.md §2) then look like driving: ``z`` 0–1.5 m/frame, ``pitch`` (heading change) up to about ±0.09 rad/frame, ``x``/``y`` a few
centimetres, ``roll``/``yaw`` about 1e-3 rad.

Poses are 4×4 world-from-camera ``T_w←c`` with world = camera 0 (x right, y down, z forward).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from vocal_jax import geometry

FRAME_HZ = 10.0
"""KITTI's frame rate."""
SIM_HZ = 100.0
"""Integration rate of the vehicle model (a multiple of ``FRAME_HZ``)."""
MAX_SPEED = 15.0
"""Speed limit (m/s): 1.5 m/frame, KITTI's largest forward motion."""
CRUISE_SPEED = (6.0, 14.5)
"""Range of cruising target speeds (m/s)."""
CRUISE_TIME = (4.0, 14.0)
"""Range of the duration (s) of a cruise or curve manoeuvre."""
GENTLE_CURVATURE = (1 / 800, 1 / 200)
"""Range of |curvature| (1/m) of the slight bends while cruising."""
CURVE_CURVATURE = (1 / 150, 1 / 50)
"""Range of |curvature| (1/m) of a curve manoeuvre, before the lateral-acceleration limit."""
TURN_SPEED = (3.0, 6.5)
"""Range of the speed (m/s) at which the car takes an intersection turn."""
TURN_RADIUS = (6.0, 16.0)
"""Range of the radius (m) of an intersection turn."""
TURN_ANGLE = (np.pi / 3, 0.6 * np.pi)
"""Range of the heading change (rad) of an intersection turn."""
RAMP_SPEED = (7.0, 12.0)
"""Range of the speed (m/s) at which the car takes a ramp: a sharp curve at speed."""
RAMP_RADIUS = (20.0, 40.0)
"""Range of a ramp's radius (m) before the lateral-acceleration limit (KITTI's on-ramp in 01:
about 25 m at 10 m/s, 2.3 deg a frame)."""
RAMP_ANGLE = (np.pi / 3, np.pi)
"""Range of the heading change (rad) of a ramp."""
STOP_TIME = (1.0, 6.0)
"""Range of how long (s) the car stands still at a stop."""
ACCEL, BRAKE = 1.8, 2.8
"""Largest acceleration and braking (m/s²)."""
SPEED_TAU, ACCEL_TAU, STEER_TAU = 1.5, 0.5, 0.6
"""Time constants (s): speed towards its target, acceleration (jerk limit), steering lag."""
MAX_LATERAL_ACCEL = 4.0
"""Curvature is capped so that v²·κ stays below this (m/s²)."""
GRADE_MAX = 0.03
"""Largest road grade (rise over run)."""
GRADE_WAVELENGTH = (150.0, 700.0)
"""Range of the wavelengths (m) of the grade's sinusoids."""
NOD_STD, ROLL_STD, JITTER_TAU = 2.5e-3, 1.5e-3, 0.4
"""Suspension jitter: std (rad) about the camera x and z axes, correlation time (s)."""
DIVE_PER_ACCEL = 3e-3
"""Nose-up angle (rad) per m/s² of acceleration (negative under braking)."""
BANK_PER_LATERAL = 2e-3
"""Outward body roll (rad) per m/s² of lateral acceleration."""
STOPPED_SPEED = 0.05
"""Below this speed (m/s), with a stop as the target, the car is standing still."""

# A ramp is the one sharp turn taken fast: without it, every turn sharper than 2 deg a frame was
# taken below 0.8 m/frame, and a model learns that turning means slow (benchmarks/RESULTS.md,
# "Real clips": it read KITTI's on-ramp at half its speed). Four in a deck of ten, not two in
# eight: 4.5 % of the pairs are then such pairs, not 3.7 % (16 drives of 400 frames), and the
# on-ramp is read 12–15 % off instead of 20–26 % ("More ramps").
_DECK = ("cruise", "cruise", "curve", "left", "right", "ramp", "ramp", "ramp", "ramp", "stop")

# Speed (m/s) at quantiles 0, 5, 10, 25, 50, 75, 90, 95, 100 % of 2,795 frame pairs of KITTI
# odometry's training sequences 00, 02, 08 and 09 (six segments of ~117 frames spread over
# each; ground-truth poses; never the test sequences 03–07, 10). None of those frames stands
# still; |yaw rate| there: median 0.029 rad/s, 90 % 0.27, 95 % 0.42 (the random drives, with
# their ramps: 0.082, 0.33, 0.37).
KITTI_QUANTILES = (0.0, 0.05, 0.1, 0.25, 0.5, 0.75, 0.9, 0.95, 1.0)
KITTI_SPEED = (1.79, 4.21, 5.39, 7.37, 9.67, 11.2, 12.62, 13.79, 14.88)


@dataclasses.dataclass(frozen=True)
class DrivePrior:
    """What drives look like: the manoeuvre deck and how cruising speeds are drawn.

    Attributes:
      name: ``random`` (the original drives) or ``kitti``.
      deck: the manoeuvres of one shuffled deck (cruise, curve, left, right, stop).
      speed_quantiles: (quantiles, speeds m/s) of an empirical distribution that cruising and
        starting speeds are drawn from (inverse CDF); None: uniform in ``CRUISE_SPEED``.
    """

    name: str
    deck: tuple[str, ...] = _DECK
    speed_quantiles: tuple[tuple[float, ...], tuple[float, ...]] | None = None

    def speed(self, rng: np.random.Generator, low: float = CRUISE_SPEED[0]) -> float:
        """A cruising speed (m/s); ``low`` is the uniform draw's lower end."""
        if self.speed_quantiles is None:
            return float(rng.uniform(low, CRUISE_SPEED[1]))
        return float(np.interp(rng.uniform(), *self.speed_quantiles))


KITTI_CRUISE = (0.25, 1.0)
"""Cruising targets come from this quantile range of KITTI's speeds: turns, stops and the
ramps between manoeuvres already make the slowest quarter."""
DRIVES = {
    "random": DrivePrior("random"),
    # A third more cruising than the random drives and one stop in three decks: KITTI's
    # training drives rarely stand still.
    "kitti": DrivePrior(
        "kitti",
        deck=("cruise", "cruise", "cruise", "curve", "left", "right") * 3 + ("stop",),
        speed_quantiles=(KITTI_QUANTILES, tuple(float(v) for v in np.interp(np.linspace(*KITTI_CRUISE, len(KITTI_QUANTILES)), KITTI_QUANTILES, KITTI_SPEED))),
    ),
}
"""The motion priors, by name."""


def _grade(rng: np.random.Generator):
    """A road grade angle (rad) as a function of distance: three sinusoids bounded by ``GRADE_MAX``."""
    wave = (2 * np.pi / rng.uniform(*GRADE_WAVELENGTH, size=3)).tolist()
    amp = rng.uniform(0.2, 1.0, size=3)
    amp = (amp * GRADE_MAX / amp.sum()).tolist()
    phase = rng.uniform(0, 2 * np.pi, size=3).tolist()
    return lambda s: math.atan(sum(a * math.sin(k * s + p) for a, k, p in zip(amp, wave, phase)))


def _manoeuvres(rng: np.random.Generator, prior: DrivePrior):
    """Endless manoeuvres: each shuffled deck of ``prior.deck`` yields its kinds."""
    while True:
        for kind in rng.permutation(prior.deck):
            if kind in ("cruise", "curve"):
                lo, hi = GENTLE_CURVATURE if kind == "cruise" else CURVE_CURVATURE
                sign = rng.choice([-1.0, 1.0])
                yield {"kind": "cruise", "speed": prior.speed(rng), "time": rng.uniform(*CRUISE_TIME), "curvature": sign * rng.uniform(lo, hi)}
            elif kind == "stop":
                yield {"kind": "stop", "time": rng.uniform(*STOP_TIME)}
            elif kind == "ramp":
                sign = rng.choice([-1.0, 1.0])
                yield {
                    "kind": "turn",
                    "speed": rng.uniform(*RAMP_SPEED),
                    "curvature": sign / rng.uniform(*RAMP_RADIUS),
                    "angle": rng.uniform(*RAMP_ANGLE),
                    "started": False,
                    "released": False,
                }
            else:
                yield {
                    "kind": "turn",
                    "speed": rng.uniform(*TURN_SPEED),
                    "curvature": (1.0 if kind == "right" else -1.0) / rng.uniform(*TURN_RADIUS),
                    "angle": rng.uniform(*TURN_ANGLE),
                    "started": False,
                    "released": False,
                }


def car_path(n_frames: int, *, seed: int, prior: DrivePrior = DRIVES["random"]) -> np.ndarray:
    """A seeded car-like camera trajectory at 10 Hz.

    Args:
      n_frames: number of poses (≥ 1).
      seed: the random seed; equal seeds give equal paths.
      prior: the motion prior (:data:`DRIVES`): the original random drives, or drives whose
        speeds follow KITTI's training sequences.

    Returns:
      (n_frames, 4, 4) world-from-camera poses, the first the identity.

    >>> poses = car_path(50, seed=0)
    >>> poses.shape, bool(np.allclose(poses[0], np.eye(4)))
    ((50, 4, 4), True)
    >>> bool((geometry.relative_6dof(poses)[:, 2] <= MAX_SPEED / FRAME_HZ + 1e-9).all())
    True
    """
    if n_frames < 1:
        raise ValueError(f"car_path needs n_frames >= 1; got {n_frames}")
    rng, jitter_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    steps_per_frame = int(round(SIM_HZ / FRAME_HZ))
    dt = 1.0 / SIM_HZ
    n_steps = (n_frames - 1) * steps_per_frame + 1
    kicks = (jitter_rng.normal(size=(n_steps, 2)) * np.sqrt(2 * dt / JITTER_TAU) * (NOD_STD, ROLL_STD)).tolist()
    grade_at = _grade(rng)
    plan = _manoeuvres(rng, prior)
    task = next(plan)
    task_time = turned = 0.0

    speed, accel, curvature = prior.speed(rng, low=0.0), 0.0, 0.0
    heading = distance = 0.0
    px = py = pz = 0.0
    nod = roll = 0.0
    poses = np.empty((n_frames, 4, 4))
    for step in range(n_steps):
        if step % steps_per_frame == 0:
            grade_angle = grade_at(distance)
            shake = min(1.0, 0.2 + speed / 5.0)
            angles = np.array(
                [
                    grade_angle + DIVE_PER_ACCEL * accel + shake * nod,
                    heading,
                    -BANK_PER_LATERAL * speed**2 * curvature + shake * roll,
                ]
            )
            frame = np.eye(4)
            # Heading about the world vertical, then the body's nod, then its roll.
            frame[:3, :3] = geometry.rotation_from_euler([0, angles[1], 0]) @ geometry.rotation_from_euler([angles[0], 0, 0]) @ geometry.rotation_from_euler([0, 0, angles[2]])
            frame[:3, 3] = (px, py, pz)
            poses[step // steps_per_frame] = frame

        # The manoeuvre sets the targets; it ends when its goal is met.
        target_curv = 0.0
        if task["kind"] == "cruise":
            target_speed, target_curv = task["speed"], task["curvature"]
            task_time += dt
            done = task_time >= task["time"]
        elif task["kind"] == "stop":
            target_speed = 0.0
            if speed < STOPPED_SPEED:
                speed = accel = 0.0
                task_time += dt
            done = task_time >= task["time"]
        else:
            target_speed = task["speed"]
            if speed <= task["speed"] + 0.5 or task["started"]:
                task["started"] = True
                # Release the wheel early enough that the steering lag finishes the turn.
                if turned + abs(curvature) * speed * STEER_TAU >= task["angle"]:
                    task["released"] = True
                if not task["released"]:
                    target_curv = task["curvature"]
                turned += abs(curvature) * speed * dt
            done = turned >= task["angle"] or (task["released"] and abs(curvature) < 0.02 * abs(task["curvature"]))
        if done:
            task, task_time, turned = next(plan), 0.0, 0.0

        cap = MAX_LATERAL_ACCEL / max(speed, 1.0) ** 2
        target_curv = min(max(target_curv, -cap), cap)
        wanted = min(max((target_speed - speed) / SPEED_TAU, -BRAKE), ACCEL)
        accel += (wanted - accel) * dt / ACCEL_TAU
        speed = min(max(speed + accel * dt, 0.0), MAX_SPEED)
        curvature += (target_curv - curvature) * dt / STEER_TAU
        heading += speed * curvature * dt
        g = grade_at(distance)
        step_len = speed * dt
        px += step_len * math.sin(heading) * math.cos(g)
        py -= step_len * math.sin(g)
        pz += step_len * math.cos(heading) * math.cos(g)
        distance += speed * dt
        # Ornstein–Uhlenbeck jitter with stationary std NOD_STD / ROLL_STD.
        nod += -nod * dt / JITTER_TAU + kicks[step][0]
        roll += -roll * dt / JITTER_TAU + kicks[step][1]
    poses = geometry.invert_se3(poses[0]) @ poses
    poses[0] = np.eye(4)  # exactly, not up to rounding: world = camera 0
    return poses
