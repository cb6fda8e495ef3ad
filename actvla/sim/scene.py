"""Scene geometry the demonstrator plans with: poses and collision boxes read from MuJoCo.

Sizes come from the collision geoms of each object's body tree (axis-aligned world boxes),
so objects of scenes we never saw (composed and OOD BDDL files) get sensible grasp heights
and carry clearances without a hand-written size table.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from actvla.sim.naming import canonical_names


def unplaced_objects(problem: dict) -> set[str]:
    """Objects a parsed BDDL problem declares but no :init predicate puts on or in anything. LIBERO
    samples no placement for them and leaves them at their default pose under the table, so they are
    not part of the scene (every libero_spatial_ood scene declares a ramekin it never places)."""
    placed = {state[1] for state in problem["initial_state"] if state[0] in ("on", "in")}
    return {name for names in problem["objects"].values() for name in names if name not in placed}


@dataclass(frozen=True)
class Box:
    """An axis-aligned world box."""

    lo: np.ndarray
    hi: np.ndarray

    @property
    def center(self) -> np.ndarray:
        return (self.lo + self.hi) / 2

    @property
    def size(self) -> np.ndarray:
        return self.hi - self.lo

    def contains_xy(self, xy: np.ndarray, margin: float = 0.0) -> bool:
        return bool(np.all(xy >= self.lo[:2] - margin) and np.all(xy <= self.hi[:2] + margin))


@dataclass(frozen=True)
class ObjectFrame:
    """An object's collision box in its own body frame, the local axis that points up, and its pose.

    Grasps are planned in this frame so that a bowl resting tilted (e.g. half on a ramekin)
    is pinched where its rim really is, not where its world box suggests.
    """

    box: Box
    up: np.ndarray  # unit vector, local frame
    pos: np.ndarray
    rot: np.ndarray

    def to_world(self, local: np.ndarray) -> np.ndarray:
        return self.pos + self.rot @ local


class Scene:
    """Read-only view of a LIBERO env's objects, fixtures and regions (sites)."""

    def __init__(self, inner):
        self.inner = inner
        self._m = inner.sim.model._model
        self._d = inner.sim.data._data

    # -- what exists ---------------------------------------------------------------------
    def is_object(self, name: str) -> bool:
        return name in self.inner.objects_dict

    def is_fixture(self, name: str) -> bool:
        return name in self.inner.fixtures_dict

    def is_site(self, name: str) -> bool:
        return name in self.inner.object_sites_dict

    def site_parent(self, site: str) -> str | None:
        return getattr(self.inner.object_sites_dict[site], "parent_name", None)

    def category(self, name: str) -> str:
        """BDDL category of an object or fixture ('akita_black_bowl' for 'akita_black_bowl_1')."""
        return getattr(self.inner.get_object(name), "category_name", name.rsplit("_", 1)[0])

    def bodies(self) -> list[str]:
        """Every movable object and fixture but the table (which is everything's floor)."""
        return [n for n in [*self.inner.objects_dict, *self.inner.fixtures_dict] if self.category(n) != "table"]

    def unplaced(self) -> set[str]:
        """The declared objects the scene never placed (see unplaced_objects)."""
        return unplaced_objects(self.inner.parsed_problem)

    @cached_property
    def names(self) -> dict[str, str]:
        """{instance: the name it goes by outside the simulator} (see actvla.sim.naming)."""
        return canonical_names({n: self.category(n) for n in self.bodies()})

    # -- poses -----------------------------------------------------------------------------
    def pos(self, name: str) -> np.ndarray:
        """Body origin of an object or fixture, or a site's position."""
        if self.is_site(name):
            return self._d.site_xpos[self._site_id(name)].copy()
        return self._d.xpos[self.inner.obj_body_id[name]].copy()

    def site_half_size(self, site: str) -> np.ndarray:
        return np.asarray(self.inner.object_sites_dict[site].size, dtype=np.float64)

    def box(self, name: str) -> Box:
        """World box around the collision geoms of a body and all bodies below it."""
        geoms = self._geoms_of(self.inner.obj_body_id[name])
        m, d = self._m, self._d
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for g in geoms:
            rot = d.geom_xmat[g].reshape(3, 3)
            c = d.geom_xpos[g] + rot @ m.geom_aabb[g][:3]
            h = np.abs(rot) @ m.geom_aabb[g][3:]
            lo, hi = np.minimum(lo, c - h), np.maximum(hi, c + h)
        if not geoms:
            p = self.pos(name)
            return Box(p, p)
        return Box(lo, hi)

    def frame(self, name: str) -> ObjectFrame:
        """Body-frame collision box and pose of an object (see ObjectFrame)."""
        m, d = self._m, self._d
        body = self.inner.obj_body_id[name]
        pos, rot = d.xpos[body].copy(), d.xmat[body].reshape(3, 3).copy()
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for g in self._geoms_of(body):
            grot = rot.T @ d.geom_xmat[g].reshape(3, 3)
            c = rot.T @ (d.geom_xpos[g] - pos) + grot @ m.geom_aabb[g][:3]
            h = np.abs(grot) @ m.geom_aabb[g][3:]
            lo, hi = np.minimum(lo, c - h), np.maximum(hi, c + h)
        k = int(np.argmax(np.abs(rot[2])))  # the local axis closest to world up
        up = np.zeros(3)
        up[k] = np.sign(rot[2, k])
        return ObjectFrame(Box(lo, hi), up, pos, rot)

    def geom_boxes(self, exclude: set[str]) -> list[Box]:
        """World boxes of every collision geom of the objects and fixtures (but the table and `exclude`)."""
        m, d = self._m, self._d
        out = []
        for name in self.bodies():
            if name in exclude:
                continue
            for g in self._geoms_of(self.inner.obj_body_id[name]):
                rot = d.geom_xmat[g].reshape(3, 3)
                c = d.geom_xpos[g] + rot @ m.geom_aabb[g][:3]
                h = np.abs(rot) @ m.geom_aabb[g][3:]
                out.append(Box(c - h, c + h))
        return out

    def surface_z(self, name: str, xy: np.ndarray) -> float:
        """Height of the highest collision geom of `name` that lies under the point xy."""
        m, d = self._m, self._d
        tops = []
        for g in self._geoms_of(self.inner.obj_body_id[name]):
            rot = d.geom_xmat[g].reshape(3, 3)
            c = d.geom_xpos[g] + rot @ m.geom_aabb[g][:3]
            h = np.abs(rot) @ m.geom_aabb[g][3:]
            if np.all(np.abs(xy - c[:2]) <= h[:2]):
                tops.append(c[2] + h[2])
        return float(max(tops)) if tops else float(self.box(name).hi[2])

    def in_contact(self, a: str, b: str) -> bool:
        return bool(self.inner.check_contact(self.inner.get_object(a), self.inner.get_object(b)))

    def robot_shoulder(self) -> np.ndarray:
        """Position of the arm's shoulder joint (link 2), the centre of its reach."""
        return np.asarray(self.inner.sim.data.get_body_xpos("robot0_link2"), dtype=np.float64).copy()

    def is_grasped(self, name: str) -> bool:
        """Both fingers (pad or finger body: a bowl rim sits deep between them) touch the object."""
        gripper = self.inner.robots[0].gripper
        fingers = [gripper.important_geoms["left_finger"], gripper.important_geoms["right_finger"]]
        return bool(self.inner._check_grasp(fingers, self.inner.get_object(name)))

    def highest_along(self, start_xy: np.ndarray, end_xy: np.ndarray, margin: float, exclude: set[str]) -> float:
        """Top of the tallest body whose box comes within `margin` of the segment start→end."""
        top = 0.0
        points = [start_xy + (end_xy - start_xy) * s for s in np.linspace(0.0, 1.0, 25)]
        for name in self.bodies():
            if name in exclude:
                continue
            b = self.box(name)
            if any(b.contains_xy(p, margin) for p in points):
                top = max(top, float(b.hi[2]))
        return top

    # -- internals ------------------------------------------------------------------------
    def _site_id(self, site: str) -> int:
        return self.inner.sim.model.site_name2id(site)

    def _geoms_of(self, root: int) -> list[int]:
        return self._collision_geoms_by_root.get(root, [])

    @cached_property
    def _collision_geoms_by_root(self) -> dict[int, list[int]]:
        m = self._m
        roots = {self.inner.obj_body_id[n] for n in [*self.inner.objects_dict, *self.inner.fixtures_dict]}
        out: dict[int, list[int]] = {r: [] for r in roots}
        for g in range(m.ngeom):
            if not (m.geom_contype[g] or m.geom_conaffinity[g]):
                continue
            b = int(m.geom_bodyid[g])
            while b not in roots and b != 0:
                b = int(m.body_parentid[b])
            if b in roots:
                out[b].append(g)
        return out
