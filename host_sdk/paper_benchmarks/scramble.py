"""Scramble (the paper's benchmark): from rest, cross a course with two tall obstacles as
fast as possible; score = time to complete (s, lower is better).

The paper gives no dimensions ("a set of relatively tall obstacles", "clambering over two
tall obstacles"). Ours, chosen for Pupper's size (legs 0.08 + 0.11 m, body 0.14 m above the
feet, reference step height 0.08 m) and for a blind (proprioceptive) trot:

- two boxes lying across the whole lane (1.0 m wide, the Sprint's lane), so they must be
  climbed, not walked around, each 0.30 m long in x (longer than the 0.21 m between a
  leg's front and rear feet, so every leg steps up onto it and down off it);
- the first 0.03 m high with its front face at x = 1.0 m, the second 0.04 m high at x = 2.2
  m: 16 % and 21 % of the leg length, the second half the reference swing apex (0.08 m),
  so a blind trot's foot clears its edge only in the middle part of a swing and a toe can
  catch. "Tall" is what this blind controller can just manage: the reference gait fails
  the course (it rears up and flips backward), the tuned gait (``gaits/scramble_tuned.json``,
  stance shifted back under the centre of mass) completes it, and still flips on a 0.05 m
  second box (passes 0.045 m);
- the finish line at x = 3.5 m (1.0 m after the second box), timeout 60 s.

Failures as in the Sprint (``host_sdk.paper_benchmarks.sprint``): fall (body height < 0.07 m above the
floor, or tilt > 45 deg), leaving the lane (|y| > 0.5 m), a firmware fault, or the timeout.
The obstacles are static boxes in the MuJoCo scene (``sim_hil.plant.Plant(obstacles=...)``).
"""
from host_sdk.paper_benchmarks.common import BenchmarkError
from host_sdk.paper_benchmarks.sprint import LANE_HALF_WIDTH_M, run_course
from host_sdk.locomotion import GaitParams, is_sim_port

COURSE_LENGTH_M = 3.5
TIMEOUT_S = 60.0
LANE_WIDTH_M = 2 * LANE_HALF_WIDTH_M
# Obstacles: front face x, length along x, height; centred on the lane, spanning its width.
OBSTACLES = (
    {"name": "scramble_step1", "x_front_m": 1.0, "length_m": 0.30, "height_m": 0.03},
    {"name": "scramble_step2", "x_front_m": 2.2, "length_m": 0.30, "height_m": 0.04},
)


def course(obstacles=OBSTACLES, lane_width_m=LANE_WIDTH_M):
    """The obstacles as footprints for plots: dicts with x_m (centre), y_m, length_m,
    width_m, height_m, name."""
    return [{"name": o["name"], "x_m": o["x_front_m"] + o["length_m"] / 2, "y_m": 0.0,
             "length_m": o["length_m"], "width_m": lane_width_m, "height_m": o["height_m"]}
            for o in obstacles]


def scene_geoms(obstacles=OBSTACLES, lane_width_m=LANE_WIDTH_M):
    """The obstacles as ``sim_hil`` box geoms (centre ``pos``, half extents ``size``, m)."""
    return [{"name": c["name"], "pos": (c["x_m"], c["y_m"], c["height_m"] / 2),
             "size": (c["length_m"] / 2, c["width_m"] / 2, c["height_m"] / 2)}
            for c in course(obstacles, lane_width_m)]


def make_plant(seed=0, obstacles=OBSTACLES):
    """The emulator's plant with the Scramble obstacles in its MuJoCo scene."""
    from host_sdk import extensions
    scramble_plant = extensions.load("scramble_plant")
    try:
        return scramble_plant(seed, scene_geoms(obstacles))
    except TypeError as e:  # an emulator without the obstacle hook
        raise BenchmarkError("this emulator's Plant does not accept obstacles (%s)" % e) from e


def run_scramble(gait=None, port="sim", seed=0, distance_m=COURSE_LENGTH_M,
                 timeout_s=TIMEOUT_S, obstacles=OBSTACLES, **kwargs):
    """Scramble: returns ``(result, trajectory)``; ``result["score_s"]`` is the time to
    complete (None when failed). On a robot (a serial port) build the course physically;
    the finish is then judged by leg odometry (time it externally for a score)."""
    gait = GaitParams() if gait is None else gait
    plant = make_plant(seed, obstacles) if is_sim_port(port) else None
    extra = {"course": {"length_m": distance_m, "lane_width_m": LANE_WIDTH_M,
                        "obstacles": course(obstacles)}}
    return run_course("scramble", gait=gait, distance_m=distance_m, port=port, seed=seed,
                      timeout_s=timeout_s, plant=plant, extra=extra, **kwargs)
