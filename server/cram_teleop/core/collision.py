"""The confined space: environments of fixed geometry, and the arm's clearance to them.

An *environment* is a URDF of fixed links in the robot's base frame {1} (its root link is
{1}): each link's `<collision>` elements (box, cylinder, sphere; meshes STL/OBJ/DAE by file
path) are obstacles, and a link without geometry whose name starts with `inspection` is an
inspection point (a place the tip is meant to reach). Shipped environments are generated from
a small TOML data file (:func:`read_environment_spec`, :func:`generate_environment_urdf`), as
the robot's URDF is generated from its DH table.

:class:`CollisionChecker` merges the robot's collision geometry (the `<collision>` elements of
its URDF, see `core.description`) and an environment into one Pinocchio `GeometryModel` and
answers, for a configuration q, the distance of every pair (coal through Pinocchio, signed:
negative when the shapes overlap):

- self pairs: two robot bodies that are not adjacent (see :func:`_adjacent`);
- environment pairs: a moving robot body and an obstacle. The robot's fixed geometry (the
  rail) against the environment does not depend on q: it is checked once, when the checker
  is built, and is not a pair.

A broad phase keeps the cost small: each shape's bounding sphere gives a lower bound of the
pair's distance (centre distance minus both radii), and exact distances are computed in
increasing order of that bound, stopping when the bound exceeds the best distance found
(:meth:`CollisionChecker.clearance`) or the influence distance
(:meth:`CollisionChecker.distances`). The results are exact, not approximations.

Units: metres; points and normals in the base frame {1}.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, NamedTuple

import coal
import numpy as np
import pinocchio as pin

from cram_teleop.core import description
from cram_teleop.core import environment as _environment
from cram_teleop.core._broad_phase import lower_bounds
from cram_teleop.core._reach import MET, NOT_SHOWN, joint_levers, pair_reach, pair_reach_met
from cram_teleop.core._rows import pair_gradients as _pair_gradients
from cram_teleop.core.clearance import Clearance
from cram_teleop.core.damper import REACH_ROUNDING
from cram_teleop.core.environment import Environment, StartInCollision
from cram_teleop.core.robot import Robot
from cram_teleop.errors import InvalidInput, RobotModelError

__all__ = [
    "COAL_TOLERANCE_M",
    "Clearance",
    "CollisionChecker",
    "NearPairs",
    "PairDistance",
    *_environment.__all__,
]
"""The checker's names, and `core.environment`'s (re-exported: `collision.load_environment`
and the others still work)."""


def __getattr__(name: str):
    if name in _environment.__all__:
        return getattr(_environment, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


_INVARIANT_SAMPLES = 32
_INVARIANT_M = 1e-6  # [m]: a pair whose distance moves less than this is invariant
COAL_TOLERANCE_M = 1e-6
"""[m] coal's distance tolerance: its GJK (Pinocchio's default request) stops within a
relative gap of 1e-6 of the distance, so a computed distance of two separate shapes below
1 m is above their true distance less this (the value it returns is the gap's upper end, the
norm of a point of the Minkowski difference: not below the true one but for rounding). The
guard's certificate `least_bound` >= d_s + this (d_s < 1 m) and the damper's test with
bounds (`near_reach(lower=True)`) rest on it; tests/core/test_broad_phase.py checks every
positive tight bound against coal's distances on random configurations."""
_BOUND_MARGIN_M = 1e-4
"""[m] taken off the box and capsule bounds: 100 times coal's GJK tolerance (1e-6 m), so
that a pair whose computed distance is below a threshold is never left out by them."""
_CANDIDATE_M = 0.1
"""[m] the least cutoff of the broad phase's candidate list (`_broad_phase.lower_bounds`):
the searches below it read the few pairs listed instead of masking and sorting all; a
search beyond it (a clearance above it, `distances` with a larger `within_m`) takes the
whole arrays, with the same results."""

# --- the checker ------------------------------------------------------------------------


@dataclass(frozen=True)
class PairDistance:
    """The distance of one pair at one configuration.

    Attributes:
        distance_m: signed distance [m]; negative when the shapes overlap (penetration depth).
        link: the robot link (URDF link name) of the first shape.
        other: the second shape's robot link (self pair) or obstacle name.
        kind: "self" or "environment".
        p_link_base: closest point on the first shape, base frame [m], (3,).
        p_other_base: closest point on the second shape, base frame [m], (3,).
        normal_base: unit vector from the first shape towards the second, (3,).
        gradient: d(distance_m)/dq, (n,) [m/m or m/rad], when asked for, else None.
    """

    distance_m: float
    link: str
    other: str
    kind: Literal["self", "environment"]
    p_link_base: np.ndarray
    p_other_base: np.ndarray
    normal_base: np.ndarray
    gradient: np.ndarray | None = None


class NearPairs(NamedTuple):
    """The pairs within a distance at one configuration, as arrays, nearest first.

    Attributes:
        distances_m: each pair's signed distance [m], (m,).
        gradients: d(distance)/dq of each pair, (m, n) [m/m or m/rad].
    """

    distances_m: np.ndarray
    gradients: np.ndarray


@dataclass(frozen=True)
class _Pair:
    a: int  # geometry index (robot)
    b: int  # geometry index (robot or environment)
    kind: Literal["self", "environment"]


def _adjacent(model: pin.Model, i: int, j: int) -> bool:
    """Whether robot bodies (joints) i < j touch by construction and are never checked.

    Consecutive bodies share a joint. So do bodies i and j when every joint i+2 .. j has its
    origin on its parent's (a zero-length link: CRAM's universal joints and wrist), since
    body i ends at joint i+1's centre and body j starts at joint j's, the same point.
    """
    if j - i <= 1:
        return True
    return all(
        np.linalg.norm(model.jointPlacements[k].translation) < 1e-12 for k in range(i + 2, j + 1)
    )


class CollisionChecker:
    """The pairs of a robot and an environment, and their distances at a configuration.

    Holds Pinocchio and coal workspaces: one checker must not be used from two threads.

    Attributes:
        robot: the robot (its model; the checker has its own Data).
        environment: the environment, or None (self pairs only).
        geometry: the merged collision GeometryModel; its `collisionPairs` are exactly the
            checked pairs (so `pin.computeDistances` computes the same set, unfiltered).
        pair_names: (link, other) per pair, in the order of `geometry.collisionPairs`.
    """

    def __init__(
        self,
        robot: Robot,
        environment: Environment | None = None,
        urdf_path: str | Path | None = None,
    ):
        """Build the pairs.

        Args:
            robot: the robot.
            environment: the environment, or None.
            urdf_path: the robot's URDF with `<collision>` elements (CRAM's when None).

        Raises:
            RobotModelError: the robot's URDF has no collision geometry.
            InvalidInput: an obstacle's name is a robot link's, or an obstacle overlaps the
                robot's fixed geometry (the rail), which no motion can fix.
        """
        self.robot = robot
        self.environment = environment
        urdf = Path(urdf_path) if urdf_path is not None else description.default_urdf_path()
        model = robot.model
        self._model = model
        self._data = model.createData()
        gm = pin.buildGeomFromUrdf(model, str(urdf), pin.COLLISION)
        n_robot = gm.ngeoms
        if n_robot == 0:
            raise RobotModelError(f"{urdf.name}: no <collision> geometry")
        names = {model.frames[o.parentFrame].name for o in gm.geometryObjects}
        self._link = [model.frames[o.parentFrame].name for o in gm.geometryObjects]
        if environment is not None:
            for ob, obj in zip(
                environment.obstacles, environment.geometry.geometryObjects, strict=True
            ):
                if ob.name in names or gm.existGeometryName(ob.name):
                    raise InvalidInput(
                        f"environment {environment.name!r}: obstacle {ob.name!r} has the name "
                        "of a robot link"
                    )
                gm.addGeometryObject(pin.GeometryObject(obj))
                self._link.append(ob.name)
        self.geometry = gm
        pairs: list[_Pair] = []
        joint = [o.parentJoint for o in gm.geometryObjects]
        for a in range(n_robot):
            for b in range(a + 1, n_robot):
                i, j = sorted((joint[a], joint[b]))
                if not _adjacent(model, i, j):
                    pairs.append(_Pair(a, b, "self"))
        static: list[tuple[int, int]] = []
        for a in range(n_robot):
            for b in range(n_robot, gm.ngeoms):
                if joint[a] == 0:
                    static.append((a, b))
                else:
                    pairs.append(_Pair(a, b, "environment"))
        for p in pairs:
            gm.addCollisionPair(pin.CollisionPair(p.a, p.b))
        pairs = self._drop_invariant_pairs(gm, pairs)
        self._pairs = tuple(pairs)
        self.pair_names = tuple((self._link[p.a], self._link[p.b]) for p in pairs)
        self._gdata = pin.GeometryData(gm)
        # The broad phase: each shape's bounding sphere (centre in its joint's frame, radius).
        centres, radii = [], []
        for o in gm.geometryObjects:
            o.geometry.computeLocalAABB()
            centres.append(o.placement.act(np.array(o.geometry.aabb_center, dtype=float)))
            radii.append(float(o.geometry.aabb_radius))
        # Each fixed shape's bounding box (obstacles and the rail, in the base frame), for a
        # tighter bound of their pairs: the sphere of a 0.89 m plate or of the rail lets
        # nearly every link through.
        box_R, box_c, box_h, box_index = [], [], [], {}
        for g, o in enumerate(gm.geometryObjects):
            if joint[g] != 0:
                continue
            aabb = o.geometry.aabb_local
            lo_, hi_ = np.array(aabb.min_, dtype=float), np.array(aabb.max_, dtype=float)
            box_index[g] = len(box_R)
            box_R.append(np.array(o.placement.rotation, dtype=float))
            box_c.append(o.placement.act((lo_ + hi_) / 2))
            box_h.append((hi_ - lo_) / 2)
        # Each moving shape's capsule (a segment in its joint's frame, a radius): a
        # cylinder's axis, a sphere's centre; any other shape, its bounding sphere. A
        # cylinder is flagged: against a fixed box it is also bounded by its own support.
        seg_local, seg_r, seg_cylinder = [], [], []
        for o, c, r in zip(gm.geometryObjects, centres, radii, strict=True):
            shape = o.geometry
            seg_cylinder.append(isinstance(shape, coal.Cylinder))
            if isinstance(shape, coal.Cylinder):
                half = o.placement.rotation[:, 2] * float(shape.halfLength)
                t = np.array(o.placement.translation, dtype=float)
                seg_local.append([t - half, t + half])
                seg_r.append(float(shape.radius))
            elif isinstance(shape, coal.Sphere):
                t = np.array(o.placement.translation, dtype=float)
                seg_local.append([t, t])
                seg_r.append(float(shape.radius))
            else:
                seg_local.append([c, c])
                seg_r.append(r)
        box_of_pair, moving = [], []
        for p in pairs:  # at most one shape of a pair is fixed
            fixed, other = (p.b, p.a) if joint[p.b] == 0 else (p.a, p.b)
            box_of_pair.append(box_index.get(fixed, -1))
            moving.append(other)
        chain = robot.chain
        self._kernel_args = (
            np.ascontiguousarray(chain.placements),
            np.ascontiguousarray(chain.axes),
            np.ascontiguousarray(chain.revolute),
            _readonly(np.array(joint, dtype=np.int64)),
            _readonly(np.array(centres, dtype=float)),
            _readonly(np.array([p.a for p in pairs], dtype=np.int64)),
            _readonly(np.array([p.b for p in pairs], dtype=np.int64)),
            _readonly(np.array([radii[p.a] + radii[p.b] for p in pairs], dtype=float).reshape(-1)),
            _readonly(np.array(box_of_pair, dtype=np.int64).reshape(-1)),
            _readonly(np.array(moving, dtype=np.int64).reshape(-1)),
            _readonly(np.array([radii[g] for g in moving], dtype=float).reshape(-1)),
            _readonly(np.array(box_R, dtype=float).reshape(-1, 3, 3)),
            _readonly(np.array(box_c, dtype=float).reshape(-1, 3)),
            _readonly(np.array(box_h, dtype=float).reshape(-1, 3)),
            _readonly(np.array(seg_local, dtype=float).reshape(-1, 2, 3)),
            _readonly(np.array(seg_r, dtype=float)),
            _readonly(np.array(seg_cylinder, dtype=np.bool_)),
            _BOUND_MARGIN_M,
        )
        self._lower = np.empty(len(pairs))
        self._tight = np.empty(len(pairs))
        self._candidates = np.empty(len(pairs), dtype=np.int64)
        self._n_candidates, self._k_min = 0, -1
        self._cutoff_m = _CANDIDATE_M  # raised to the largest `within_m` of `near_rows`
        self._listed_m = math.nan  # the cutoff of the candidates listed at `_placed_at`
        # The bounds of `_update`'s last q (its bytes; None: unknown) and the exact results
        # computed at it, per pair: the guard's clearance of a tick's new configuration and
        # the next tick's damper rows are at the same q. The shapes are placed at it (for
        # coal) only when a first exact distance is asked for (`_place`).
        self._placed_at: bytes | None = None
        self._shapes_at: bytes | None = None  # the q of `_gdata`'s placements
        self._jacobians_at: bytes | None = None  # the q of `_data`'s joint Jacobians
        self._joint_of = [o.parentJoint for o in gm.geometryObjects]
        # Each shape's joint's support: 1 in the columns of the joints that move it (none
        # for a fixed shape), so that its points' Jacobians are rows of the world Jacobian.
        support = np.zeros((gm.ngeoms, model.nv))
        for g, j in enumerate(self._joint_of):
            for m in list(model.supports[j])[1:] if j != 0 else []:
                idx, nv = model.joints[m].idx_v, model.joints[m].nv
                support[g, idx : idx + nv] = 1.0
        self._support = _readonly(support)
        self._lever = joint_levers(model, joint, np.array(centres), np.array(radii))
        if self._lever is not None:
            self._lever = _readonly(self._lever)
        self._pa = self._kernel_args[5]
        self._pb = self._kernel_args[6]
        self._exact: dict[int, object] = {}
        self._exact_m = np.full(len(pairs), np.nan)  # their distances (NaN: not computed)
        self._reach_out = (np.empty(len(pairs)), np.empty(len(pairs)))
        self._missing = np.empty(max(1, len(pairs)), dtype=np.int64)
        self.near_reach_lowered = False  # `near_reach` listed a bound (its last call)
        # The compiled entries' arguments checked once through the dispatchers, which
        # reject any other type than their signature's (the entries do not check them).
        q0 = np.zeros(model.nq)
        lower_bounds(q0, *self._kernel_args, 0.0, self._lower, self._tight, self._candidates)
        if self._lever is not None:
            tail = (0.0, math.nan, 0.0, 1.0, 0.0, 1.0, self._missing)
            ks = self._candidates, 0, self._tight, self._exact_m, self._lever, self._pa, self._pb
            pair_reach_met(*ks, np.zeros(model.nv), *tail)
        # The robot's fixed geometry against the environment: checked once.
        if static:
            pin.updateGeometryPlacements(model, self._data, gm, self._gdata, pin.neutral(model))
            for a, b in static:
                result = _distance(gm, self._gdata, a, b)
                if result.min_distance <= 0.0:
                    raise InvalidInput(
                        f"environment {environment.name!r}: obstacle {self._link[b]!r} overlaps "
                        f"the robot's fixed {self._link[a]!r} by "
                        f"{-result.min_distance * 1e3:.1f} mm"
                    )

    def _drop_invariant_pairs(self, gm: pin.GeometryModel, pairs: list[_Pair]) -> list[_Pair]:
        """Remove the pairs whose distance no motion changes (e.g. the rail and the sphere of
        the first universal joint, which the carriage carries along the rail): their distance
        varies by less than `_INVARIANT_M` over `_INVARIANT_SAMPLES` configurations drawn
        (seeded) within the joint limits. They are checked here, once.

        Raises:
            RobotModelError: such a pair overlaps (in every configuration).
        """
        rng = np.random.default_rng(0)
        gdata = pin.GeometryData(gm)
        lo, hi = self.robot.limits.q_min, self.robot.limits.q_max
        samples = np.array(
            [
                [r.min_distance for r in _all_distances(self._model, self._data, gm, gdata, q)]
                for q in rng.uniform(lo, hi, size=(_INVARIANT_SAMPLES, len(lo)))
            ]
        )
        spread = samples.max(axis=0) - samples.min(axis=0)
        keep = []
        gm.removeAllCollisionPairs()
        for k, p in enumerate(pairs):
            if spread[k] >= _INVARIANT_M:
                keep.append(p)
                gm.addCollisionPair(pin.CollisionPair(p.a, p.b))
            elif samples[0, k] <= 0.0:
                raise RobotModelError(
                    f"collision model: {self._link[p.a]!r} and {self._link[p.b]!r} overlap in "
                    "every configuration; make them adjacent or shrink them"
                )
        return keep

    @property
    def n_pairs(self) -> int:
        """Number of checked pairs."""
        return len(self._pairs)

    # --- queries ----------------------------------------------------------------------

    def _update(self, q: np.ndarray) -> np.ndarray:
        """The broad phase at q; returns each pair's lower bound of the distance [m] by
        the bounding spheres (the tighter one, with the obstacles' boxes, in `_tight`).
        The shapes are placed at q for coal by the first exact distance (`_place`).

        Nothing is recomputed when q is bit for bit the last q: the placements, the bounds
        and the exact distances already computed at it stay (they are functions of q
        alone)."""
        q = _vector(q)
        key = q.tobytes()
        if key != self._placed_at:
            self._placed_at = self._jacobians_at = None  # until both are done
            self._exact.clear()
            self._exact_m.fill(np.nan)
            self._bounds(q)
            self._placed_at = key
        elif self._listed_m != self._cutoff_m:  # the cutoff was raised: listed anew
            self._bounds(q)
        return self._lower

    def _bounds(self, q: np.ndarray) -> None:
        """The broad phase's bounds and candidate list at q (placed)."""
        self._n_candidates, self._k_min = _lower_bounds(
            q, *self._kernel_args, self._cutoff_m, self._lower, self._tight, self._candidates
        )
        self._listed_m = self._cutoff_m

    def _place(self) -> None:
        """Place every shape at `_update`'s q (for coal), unless they are already."""
        if self._shapes_at != self._placed_at:
            q = np.frombuffer(self._placed_at, dtype=float)  # `_update`'s q, bit for bit
            pin.updateGeometryPlacements(self._model, self._data, self.geometry, self._gdata, q)
            self._shapes_at = self._placed_at

    def _exact_distance(self, k: int):
        """Pair k's coal distance result at `_update`'s q, computed once."""
        r = self._exact.get(k)
        if r is None:
            self._place()
            r = self._exact[k] = pin.computeDistance(self.geometry, self._gdata, k)
            self._exact_m[k] = r.min_distance
        return r

    def _exact_distances(self, ks: list[int]) -> None:
        """The coal distances of pairs `ks` at `_update`'s q that are not computed yet, in
        that order (as `_exact_distance` one by one, with the shapes placed once)."""
        exact = self._exact
        todo = [k for k in ks if k not in exact]
        if not todo:
            return
        self._place()
        gm, gdata, exact_m, distance = (
            self.geometry,
            self._gdata,
            self._exact_m,
            pin.computeDistance,
        )
        for k in todo:
            r = exact[k] = distance(gm, gdata, k)
            exact_m[k] = r.min_distance

    def _near(self, q: np.ndarray, within_m: float) -> tuple[list[int], list]:
        """The pairs nearer than `within_m` at q, nearest first (ties in pair order): their
        indices and coal results."""
        self._update(q)
        tight = self._tight
        if within_m <= self._cutoff_m:
            # every pair that can be within: the listed ones (tight < cutoff, or <= 0)
            listed = self._candidates[: self._n_candidates]
            pairs = zip(listed.tolist(), tight[listed].tolist(), strict=True)
            maybe = [k for k, t in pairs if t < within_m or t <= 0.0]
        else:  # the spheres' bound as before; a positive tighter bound leaves out more
            maybe = np.flatnonzero(
                (self._lower < within_m) & ((tight < within_m) | (tight <= 0.0))
            ).tolist()
        near = []
        self._exact_distances(maybe)
        exact = self._exact
        for k in maybe:
            r = exact[k]
            if r.min_distance < within_m:
                near.append((r.min_distance, k, r))
        near.sort(key=lambda e: e[:2])
        return [e[1] for e in near], [e[2] for e in near]

    def _gradients(self, q: np.ndarray, ks: list[int], results: list) -> np.ndarray:
        """d(distance)/dq of pairs `ks` with coal results `results` at q (placed), (m, n):

            g = n' (J_b(p_b) - J_a(p_a)),    n' J(p) = n' J_v + (p x n)' J_w

        with the nearest points p_a, p_b and the normal n (from a towards b) in the base
        frame, and J(p) = J_v - [p]x J_w the Jacobian of the point p fixed on a shape's
        body: (J_v; J_w) Pinocchio's world Jacobian (`data.J`, the velocity of the body
        point at the base origin) restricted to the joints that move the shape (none for
        an obstacle). All pairs in one compiled call (`core._rows`)."""
        if self._jacobians_at != self._placed_at:
            pin.computeJointJacobians(self._model, self._data, q)
            self._jacobians_at = self._placed_at
        if not ks:
            return np.zeros((0, self._model.nv))
        flat = []  # p_a, p_b, n of each pair: one conversion of 3 m vectors (3,)
        for r in results:
            flat += (r.getNearestPoint1(), r.getNearestPoint2(), r.normal)
        geo = np.array(flat, dtype=float).reshape(len(results), 3, 3)
        out = np.empty((len(ks), self._model.nv))
        _pair_gradients(geo, self._data.J, self._support, self._pa, self._pb, np.array(ks), out)
        return out

    def _pair_distance(self, k: int, r, gradient: np.ndarray | None) -> PairDistance:
        """Pair k's `PairDistance` from its coal result `r`."""
        p = self._pairs[k]
        p_a = np.array(r.getNearestPoint1(), dtype=float)
        p_b = np.array(r.getNearestPoint2(), dtype=float)
        normal = np.array(r.normal, dtype=float)
        p_a.setflags(write=False)
        p_b.setflags(write=False)
        normal.setflags(write=False)
        return PairDistance(
            distance_m=float(r.min_distance),
            link=self._link[p.a],
            other=self._link[p.b],
            kind=p.kind,
            p_link_base=p_a,
            p_other_base=p_b,
            normal_base=normal,
            gradient=gradient,
        )

    def clearance(self, q: np.ndarray) -> Clearance:
        """The minimum distance over all pairs at q, exact (broad phase: bounding spheres).

        Args:
            q: joint vector (n,) [m or rad]; trusted (validate with `Robot.check_q`).
        """
        lower = self._update(q)
        best_k, best = -1, math.inf
        best_r = None
        if lower.shape[0] == 0:
            return Clearance(math.inf, ("", ""), np.full((2, 3), np.nan))
        # The result is the first pair in this order (the spheres' bound) whose distance is
        # the least. A pair whose tighter bound exceeds some pair's exact distance cannot
        # be it: those are left out first, the rest visited in order; a pair whose tighter
        # bound is not below the best so far cannot replace it (strictly less). Only a
        # positive tighter bound is trusted: coal's penetration depths (EPA) can exceed
        # what a bounding shape allows (a cylinder through a sphere: 82 mm where the
        # bounding spheres allow 72 mm).
        tights = self._tight
        upper = self._exact_distance(self._k_min).min_distance
        if upper < self._cutoff_m:  # the pairs kept are among the listed ones, in order
            order = self._candidates[: self._n_candidates]
        else:  # (only the few pairs kept are sorted, ties by index)
            order = np.flatnonzero((tights <= upper) | (tights <= 0.0))
            order = order[np.argsort(lower[order], kind="stable")]
        for k, bound, tight in zip(
            order.tolist(), lower[order].tolist(), tights[order].tolist(), strict=True
        ):
            if tight > upper and tight > 0.0:
                continue  # not kept: its distance exceeds `upper`
            if bound >= best:
                break
            if tight >= best and tight > 0.0:
                continue
            r = self._exact_distance(k)
            if r.min_distance < best:
                best, best_k, best_r = r.min_distance, k, r
        if best_r is None:  # no pairs at all
            return Clearance(math.inf, ("", ""), np.full((2, 3), np.nan))
        pts = np.array([best_r.getNearestPoint1(), best_r.getNearestPoint2()], dtype=float)
        pts.setflags(write=False)
        return Clearance(float(best), self.pair_names[best_k], pts)

    def distances(
        self, q: np.ndarray, within_m: float = math.inf, *, gradients: bool = False
    ) -> tuple[PairDistance, ...]:
        """Every pair nearer than `within_m` at q, nearest first.

        Args:
            q: joint vector (n,) [m or rad]; trusted.
            within_m: the influence distance [m] (inf: every pair).
            gradients: also compute each distance's gradient d(distance)/dq, (n,).
        """
        ks, results = self._near(q, within_m)
        G = self._gradients(q, ks, results) if gradients else None
        return tuple(
            self._pair_distance(k, r, None if G is None else G[i])
            for i, (k, r) in enumerate(zip(ks, results, strict=True))
        )

    def near_rows(self, q: np.ndarray, within_m: float) -> NearPairs:
        """The distances and gradients of every pair nearer than `within_m` at q, nearest
        first, as arrays (the damper's rows; no `PairDistance` built): the same values as
        `distances(q, within_m, gradients=True)`.

        Args:
            q: joint vector (n,) [m or rad]; trusted.
            within_m: the influence distance [m], finite.
        """
        self._raise_cutoff(within_m)
        ks, results = self._near(q, within_m)
        d = self._exact_m[ks]  # each result's `min_distance`, stored at `_exact_distance`
        return NearPairs(d, self._gradients(q, ks, results))

    def near_reach(
        self, q: np.ndarray, dq: np.ndarray, within_m: float, *, lower: bool = False
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """The distances of the pairs nearer than `within_m` at q, the pairs of `near_rows`
        in the broad phase's order, and for each a bound of |(dd/dq) . dq| [m] without its
        gradient: the first-order motion of its two shapes' points under the step `dq`,
        sum_j |dq_j| lever_j (`core._reach`).

        With `lower`, a pair whose exact distance is not known at q yet and whose tight
        bound t is positive is not given to coal: it is listed with t - `COAL_TOLERANCE_M`
        instead (a lower bound of coal's distance, see `least_bound`; the pair may be one
        that is not within `within_m` at all), so that the distances are lower bounds of
        those of the pairs they stand for, and the pairs a superset. `near_reach_lowered`
        says whether any bound was listed.

        Returns:
            (distances (m,), bounds (m,)), or None when the robot's levers are not bounded.
        """
        if self._lever is None:
            return None
        self._raise_cutoff(within_m)
        self._update(q)
        d, reach = self._reach_out
        args = (self._candidates, self._n_candidates, self._tight, self._exact_m, self._lever)
        while True:
            by = COAL_TOLERANCE_M if lower else math.nan
            m = pair_reach(*args, self._pa, self._pb, dq, within_m, by, d, reach, self._missing)
            if m >= 0:
                self.near_reach_lowered = lower and bool(self._missing[0])
                return d[:m].copy(), reach[:m].copy()
            self._exact_distances(self._missing[:-m].tolist())

    def reach_met(
        self, q: np.ndarray, dq: np.ndarray, damper: tuple[float, float, float, float]
    ) -> bool | None:
        """Whether the step `dq` meets every damper row at q, shown without the rows'
        gradients: `core.damper.met_within_rows` of `near_reach(q, dq, d_i)` in one compiled
        call (`core._reach.pair_reach_met`, the same operations in the same order), tried
        first with the tight bounds of the pairs coal has not measured (`near_reach`'s
        `lower`: what they meet, the exact distances meet) and with the exact distances
        only where a bound fails. The pairs measured at q are those `near_reach` measures.

        Args:
            q: joint vector (n,); trusted.
            dq: the step (n,).
            damper: (d_i, d_s, xi, dt): influence and security distances [m], gain [m/s],
                period [s].

        Returns:
            True: met (the rows would be); False: not shown; None: the robot's levers are
            not bounded.
        """
        if self._lever is None:
            return None
        d_i, d_s, xi, dt = damper
        self._raise_cutoff(d_i)
        self._update(q)
        args = (self._candidates, self._n_candidates, self._tight, self._exact_m, self._lever)
        rest = (-xi * dt, d_i - d_s, d_s, 1.0 + REACH_ROUNDING, self._missing)
        by = COAL_TOLERANCE_M
        dq = _vector(dq)
        while True:
            r = _pair_reach_met(*args, self._pa, self._pb, dq, d_i, by, *rest)
            if r == NOT_SHOWN:
                by = math.nan  # the exact distances of every near pair
                continue
            if r >= 0:
                return r == MET
            self._exact_distances(self._missing[:-r].tolist())

    def least_bound(self, q: np.ndarray) -> float:
        """The least of the broad phase's tight bounds over every pair at q [m] (inf: no
        pairs), without coal. When positive it is at most the clearance (the exact minimum)
        plus coal's tolerance `COAL_TOLERANCE_M`: each tight bound is a lower bound of its
        pair's true distance (the shapes lie inside their spheres, boxes and capsules, a
        cylinder inside its box in a fixed box's frame; the box, capsule and cylinder bounds
        are also lowered by `_BOUND_MARGIN_M`), and coal's
        distance of separate shapes is above the true one less its tolerance. Not a bound
        of a penetration depth (a negative value says only that some pair may touch).

        Args:
            q: joint vector (n,) [m or rad]; trusted.
        """
        self._update(q)
        return math.inf if self._k_min < 0 else float(self._tight[self._k_min])

    def _raise_cutoff(self, within_m: float) -> None:
        """The candidates' cutoff raised to `within_m` (finite): the damper's d_i, whose
        pairs are then listed on every placement."""
        if not math.isfinite(within_m):
            raise ValueError(f"within_m must be finite, not {within_m}")
        self._cutoff_m = max(self._cutoff_m, within_m)

    def distances_unfiltered(self, q: np.ndarray) -> np.ndarray:
        """Every pair's distance through `pin.computeDistances` (no broad phase), (n_pairs,)
        [m]: the reference the broad phase is measured against."""
        self._placed_at = self._jacobians_at = self._shapes_at = None  # overwritten here
        self._exact.clear()
        self._exact_m.fill(np.nan)
        pin.computeDistances(self._model, self._data, self.geometry, self._gdata, q)
        return np.array([r.min_distance for r in self._gdata.distanceResults])

    def check_start(self, q: np.ndarray, min_clearance_m: float = 0.0) -> Clearance:
        """Raise unless q's clearance exceeds `min_clearance_m`; returns the clearance.

        Raises:
            StartInCollision: the nearest pair is at or below `min_clearance_m` (named).
        """
        c = self.clearance(q)
        if c.min_m <= min_clearance_m:
            raise StartInCollision(
                f"start configuration in collision: {c.pair[0]} and {c.pair[1]} at "
                f"{c.min_m * 1e3:.1f} mm (at least {min_clearance_m * 1e3:.1f} mm needed)"
            )
        return c


def _all_distances(model, data, gm, gdata, q):
    pin.computeDistances(model, data, gm, gdata, q)
    return gdata.distanceResults


def compiled_entry(kernel):
    """The machine code of a kernel compiled for one explicit signature, called through
    its own Python wrapper (the arguments unboxed as the signature's types) without the
    dispatcher's matching of each argument's type to the signature first (about 0.2 us an
    argument: 3-4 us of the broad phase's 22). The caller passes exactly those types: the
    checker's arrays are built with them, and `_update` and `reach_met` convert q and dq
    to 1-D float64 (and check their dimension) before the call."""
    (signature,) = kernel.signatures
    try:  # numba's compile result; not a documented interface: the dispatcher if it moves
        return kernel.overloads[signature].entry_point
    except (AttributeError, KeyError):
        return kernel  # the same results, 3-4 us slower


_lower_bounds = compiled_entry(lower_bounds)
_pair_reach_met = compiled_entry(pair_reach_met)


def _vector(x: np.ndarray) -> np.ndarray:
    """x as a 1-D float64 array (itself when it is one), for the compiled entries."""
    x = np.asarray(x, dtype=float)
    if x.ndim != 1:
        raise ValueError(f"expected a 1-D joint vector, got shape {x.shape}")
    return x


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _distance(gm: pin.GeometryModel, gdata: pin.GeometryData, a: int, b: int):
    """coal distance of two shapes of `gm` at the placements in `gdata` (not a pair)."""
    req = coal.DistanceRequest()
    res = coal.DistanceResult()
    coal.distance(
        gm.geometryObjects[a].geometry,
        gdata.oMg[a],
        gm.geometryObjects[b].geometry,
        gdata.oMg[b],
        req,
        res,
    )
    return res
