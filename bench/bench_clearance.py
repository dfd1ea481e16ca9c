"""Benchmark of the clearance query for the sample wing bay, against unfiltered computeDistances.

Times, on the same configurations in the same run, per call:

- `CollisionChecker.clearance(q)`: the bounding-sphere broad phase, then exact coal
  distances in order of the lower bound until it exceeds the best;
- `CollisionChecker.distances(q, d_i)` and `distances(q, d_i, gradients=True)`: every pair
  within the influence distance d_i (0.05 m), the second with the gradient rows the
  controller's velocity damper uses;
- `CollisionChecker.distances(q)`: every pair, each as a `PairDistance`;
- the peer: Pinocchio's `pin.computeDistances(model, data, geom_model, geom_data, q)` on a
  GeometryModel and GeometryData of its own, built here from the two URDFs, with every
  checked pair added and no broad phase (the call alone, and then the minimum of its
  results); and, for scale, the same call on every pair `addAllCollisionPairs` gives
  (adjacent bodies included, which touch: its minimum is not comparable).

Configurations, two sets: poses drawn within the joint limits with a positive clearance
("free"), and poses drawn the same way whose clearance is within d_i of an obstacle ("near a
wall": the case where the damper's rows are built). Prints the median and p99 [µs], the
ratio of each median to the peer's (computeDistances then the minimum), and, over every
pose, the largest |clearance - the peer's minimum| and the largest per-pair difference of
`distances(q)` from the peer's.

BLAS and OpenMP are pinned to one thread before numpy is imported, as in the control loop.

    python bench/bench_clearance.py [--repeats 5000] [--poses 200]
"""

from __future__ import annotations

import os

os.environ["OMP_NUM_THREADS"] = "1"
os.environ["OPENBLAS_NUM_THREADS"] = "1"

import argparse
import gc
import platform
import time

import numpy as np
import pinocchio as pin

from cram_teleop.core import collision, description
from cram_teleop.core.robot import load_robot

D_I = 0.05  # [m] the controller's default influence distance
MAX_DRAWS = 200_000  # give up drawing poses after this many


def time_calls(fn, qs: np.ndarray, repeats: int) -> np.ndarray:
    """Wall time [ns] of `repeats` calls fn(q), q cycling through `qs`, GC off, warmed up."""
    for q in qs[: min(len(qs), 200)]:
        fn(q)
    samples = np.empty(repeats, dtype=np.int64)
    gc.disable()
    try:
        for i in range(repeats):
            q = qs[i % len(qs)]
            t0 = time.perf_counter_ns()
            fn(q)
            samples[i] = time.perf_counter_ns() - t0
    finally:
        gc.enable()
    return samples


def draw_poses(robot, checker, obstacles: set[str], poses: int, rng) -> tuple[np.ndarray, ...]:
    """(free, near): `poses` each, drawn within the limits with the carriage under the port
    (q_1 in [0.6, 1.3] m); free: clearance > 0; near: 0 < clearance < D_I, nearest pair an
    obstacle."""
    free, near = [], []
    for _ in range(MAX_DRAWS):
        if len(free) >= poses and len(near) >= poses:
            break
        q = robot.random_q(rng)
        q[0] = rng.uniform(0.6, 1.3)
        c = checker.clearance(q)
        if c.min_m <= 0.0:
            continue
        if len(free) < poses:
            free.append(q)
        if c.min_m < D_I and c.pair[1] in obstacles and len(near) < poses:
            near.append(q)
    if len(near) < poses or len(free) < poses:
        raise SystemExit(f"drew only {len(free)} free and {len(near)} near poses")
    return np.array(free), np.array(near)


def peer_geometry(robot, env) -> tuple[pin.GeometryModel, pin.GeometryModel]:
    """The peer's own GeometryModels from the URDFs: (the checker's pairs, every pair)."""
    gm = pin.buildGeomFromUrdf(robot.model, str(description.default_urdf_path()), pin.COLLISION)
    for obj in env.geometry.geometryObjects:
        gm.addGeometryObject(pin.GeometryObject(obj))
    every = gm.copy()
    every.addAllCollisionPairs()
    return gm, every


def main(repeats: int = 5000, poses: int = 200) -> None:
    robot = load_robot()
    env = collision.load_environment(
        collision.default_environments_dir() / "wing_bay.urdf", allow_meshes=False
    )
    checker = collision.CollisionChecker(robot, env)
    gm, every = peer_geometry(robot, env)
    names = [o.name for o in gm.geometryObjects]
    for cp in checker.geometry.collisionPairs:
        gm.addCollisionPair(
            pin.CollisionPair(
                names.index(checker.geometry.geometryObjects[cp.first].name),
                names.index(checker.geometry.geometryObjects[cp.second].name),
            )
        )
    model, data = robot.model, robot.model.createData()
    gdata, gdata_every = pin.GeometryData(gm), pin.GeometryData(every)

    def peer(q):
        pin.computeDistances(model, data, gm, gdata, q)
        return min(r.min_distance for r in gdata.distanceResults)

    def peer_call(q):
        pin.computeDistances(model, data, gm, gdata, q)

    def peer_every(q):
        pin.computeDistances(model, data, every, gdata_every, q)

    rng = np.random.default_rng(0)
    obstacles = {o.name for o in env.obstacles}
    free, near = draw_poses(robot, checker, obstacles, poses, rng)
    sets = {"free": free, "near a wall": near}

    worst_min = worst_pair = 0.0
    for qs in sets.values():
        for q in qs:
            worst_min = max(worst_min, abs(checker.clearance(q).min_m - peer(q)))
            # both sorted: the k-th nearest pair of one against the other's (the pair sets
            # are the same; names do not tell a link's sphere from its cylinder)
            mine = np.array([d.distance_m for d in checker.distances(q)])
            pin.computeDistances(model, data, gm, gdata, q)
            theirs = np.sort([r.min_distance for r in gdata.distanceResults])
            worst_pair = max(worst_pair, float(np.max(np.abs(mine - theirs))))

    print(f"# {platform.processor() or platform.machine()}, load average {os.getloadavg()[0]:.1f}")
    print(
        f"# wing bay: {len(env.obstacles)} obstacles, {gm.ngeoms} shapes, "
        f"{checker.n_pairs} pairs checked (addAllCollisionPairs: {len(every.collisionPairs)}); "
        f"{poses} poses per set; {repeats} calls each; d_i = {D_I} m"
    )
    rows = [
        ("CollisionChecker.clearance", checker.clearance),
        (f"CollisionChecker.distances(q, {D_I})", lambda q: checker.distances(q, D_I)),
        (
            f"CollisionChecker.distances(q, {D_I}, gradients=True)",
            lambda q: checker.distances(q, D_I, gradients=True),
        ),
        ("CollisionChecker.distances(q), every pair", checker.distances),
        ("pin.computeDistances, checked pairs, then the minimum (peer)", peer),
        ("pin.computeDistances, checked pairs (the call alone)", peer_call),
        ("pin.computeDistances, addAllCollisionPairs (the call alone)", peer_every),
    ]
    print("| poses | query | median µs | p99 µs | median / peer |")
    print("|---|---|---|---|---|")
    for set_name, qs in sets.items():
        times = {name: time_calls(fn, qs, repeats) / 1e3 for name, fn in rows}
        ref = float(np.median(times[rows[4][0]]))
        for name, t in times.items():
            med = float(np.median(t))
            print(
                f"| {set_name} | {name} | {med:.1f} | {np.percentile(t, 99):.1f} | "
                f"{med / ref:.2f} |"
            )
    print(f"# largest |clearance - peer's minimum| over the poses: {worst_min:.2e} m")
    print(f"# largest |distances(q) - peer's distances| (sorted, per pair): {worst_pair:.2e} m")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5000)
    parser.add_argument("--poses", type=int, default=200)
    main(**vars(parser.parse_args()))
