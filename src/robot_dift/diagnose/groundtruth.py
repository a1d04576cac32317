"""Simulator ground truth for the diagnostics: object surface points, their pixels, masks, perturbations.

    scene = Scene("peg-insert-side-v3", size=128, episode=0)   # one seeded eval layout
    pts = scene.sample_surface(200, seed=0)                     # SurfacePoints: (geom id, point in geom frame)
    uv = scene.project("corner", scene.world(pts))              # (N, 2) (column, row) pixels, oriented image
    vis = scene.visible("corner", pts)                          # (N,) bool: depth test + segmentation id
    with scene.translate((0.005, 0, 0)):                        # the object's root body moved 5 mm in +x
        frame = scene.render("corner")

The object of a task is a named MuJoCo body (`TASK_OBJECTS`); its *visible* geometry is every geom in
the body's subtree with group 0-2 and rgba alpha > 0 (MetaWorld puts collision-only geoms in group
4). Points are sampled on the visible geoms' surfaces, area-weighted, from the compiled mesh
(`model.mesh_vert` / `mesh_face`, which MuJoCo stores in the geom frame: the compiler moves the mesh
to its inertial frame and folds that offset into `geom_pos` / `geom_quat`; `tests/test_diagnose_
groundtruth.py` checks it by projecting points into the segmentation mask) or analytically for
box / sphere / cylinder / capsule / ellipsoid geoms. A point's identity is (geom id, local point);
its world position is `geom_xpos[g] + geom_xmat[g] @ p` after `mj_forward`.

Pixels: `robot_dift.sim.render.project_points` (pinhole, f = (H/2)/tan(fovy/2), the corner cameras'
180-degree orientation). Pixel (row i, column j) covers [j, j+1) x [i, i+1), so its centre is at
(j + 0.5, i + 0.5). Visibility: the point is in the image, in front of the camera, its camera
depth is within `1.5 mm + 0.75 z / f` of the rendered depth at its pixel, and the segmentation
render there shows a geom of the object.

Perturbations (all restore the state on exit; `mj_forward` alone re-poses the scene, no physics
step): a free joint's qpos, else the root body's `body_pos` / `body_quat`; slide and hinge joints
through their qpos. Rigid moves act on the object's *root* body (the topmost ancestor below the
world: the button box for a button, the cabinet for a drawer), because that is what a layout moves;
joint moves act on the object body's own slide/hinge joint (button travel, drawer slide).
"""

from __future__ import annotations

import contextlib
import difflib
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from robot_dift.sim.base import EnvConfig
from robot_dift.sim.render import (  # noqa: E402
    METAWORLD_CAMERAS,
    CameraRenderer,
    check_cameras,
    orient_image,
    project_points,
)

# task -> the manipulated object's body (its subtree's visible geoms are "the object")
TASK_OBJECTS: dict[str, str] = {
    "assembly-v3": "RoundNut",
    "basketball-v3": "bsktball",
    "button-press-v3": "button",
    "button-press-topdown-v3": "button",
    "coffee-button-v3": "cmbutton",
    "dial-turn-v3": "dial",
    "door-close-v3": "door_link",
    "door-lock-v3": "lock_link",
    "door-open-v3": "door_link",
    "drawer-close-v3": "drawer_link",
    "drawer-open-v3": "drawer_link",
    "faucet-open-v3": "faucet_link2",
    "hammer-v3": "hammerbody",
    "handle-press-v3": "handle_link",
    "lever-pull-v3": "lever_link1",
    "peg-insert-side-v3": "peg",
    "pick-place-v3": "obj",
    "push-v3": "obj",
    "window-open-v3": "windowb_a",
}

VISIBLE_GROUPS = (0, 1, 2)  # MetaWorld's collision-only geoms are group 4
DEPTH_TOL_M = 1.5e-3  # visibility depth tolerance: 1.5 mm + 0.75 px worth of depth (z / f)
DEPTH_TOL_PX = 0.75


def object_body_of(task: str) -> str:
    """The manipulated object's body name for `task`; KeyError naming the task and the known ones."""
    if task not in TASK_OBJECTS:
        hint = difflib.get_close_matches(task, TASK_OBJECTS, n=1)
        raise KeyError(
            f"no object body is registered for task {task!r}"
            f"{f' (did you mean {hint[0]!r}?)' if hint else ''}; known tasks: {', '.join(sorted(TASK_OBJECTS))} "
            "(add one line to robot_dift.diagnose.groundtruth.TASK_OBJECTS)"
        )
    return TASK_OBJECTS[task]


@dataclass(frozen=True)
class SurfacePoints:
    """N points on an object's surface, named by (geom id, position in that geom's frame)."""

    geom: np.ndarray  # (N,) int
    local: np.ndarray  # (N, 3) float64, metres, geom frame

    def __len__(self) -> int:
        return len(self.geom)

    def subset(self, index) -> SurfacePoints:
        return SurfacePoints(self.geom[index], self.local[index])


class GroundTruthRenderer(CameraRenderer):
    """`CameraRenderer` (same fast settings and orientation) plus a depth render in metres."""

    def __init__(self, model: mujoco.MjModel, size: int):
        super().__init__(model, size)
        self._depth: mujoco.Renderer | None = None

    def render_depth(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """(size, size) float32 upright depth (distance along the camera's view axis, metres)."""
        if self._depth is None:
            self._depth = mujoco.Renderer(self.model, self.size, self.size)
            self._depth.enable_depth_rendering()
        self._depth.update_scene(data, camera=camera)
        return orient_image(self._depth.render(), self.orientation[camera])

    def close(self) -> None:
        if self._depth is not None:
            self._depth.close()
            self._depth = None
        super().close()


def _quat_axis_angle(axis: Sequence[float], degrees: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    half = np.deg2rad(degrees) / 2
    return np.concatenate([[np.cos(half)], np.sin(half) * axis])


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))
    return out


def _quat_inv(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]]) / np.dot(q, q)


def _box_surface(size: np.ndarray, rng: np.random.Generator, n: int) -> np.ndarray:
    hx, hy, hz = size[:3]
    areas = np.array([hy * hz, hy * hz, hx * hz, hx * hz, hx * hy, hx * hy])
    face = rng.choice(6, size=n, p=areas / areas.sum())
    p = rng.uniform(-1, 1, size=(n, 3)) * np.array([hx, hy, hz])
    axis, sign = face // 2, np.where(face % 2 == 0, 1.0, -1.0)
    p[np.arange(n), axis] = sign * np.array([hx, hy, hz])[axis]
    return p


def _unit_sphere(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _cylinder_surface(r: float, h: float, rng: np.random.Generator, n: int, caps: str) -> np.ndarray:
    """Side of a z-axis cylinder (half length h) plus flat ("flat") or hemispherical ("round") caps."""
    side, cap = 2 * np.pi * r * 2 * h, (np.pi * r**2 if caps == "flat" else 2 * np.pi * r**2)
    on_side = rng.uniform(size=n) < side / (side + 2 * cap)
    theta = rng.uniform(0, 2 * np.pi, size=n)
    p = np.stack([r * np.cos(theta), r * np.sin(theta), rng.uniform(-h, h, size=n)], axis=1)
    top = rng.uniform(size=n) < 0.5
    k = ~on_side
    if caps == "flat":
        rad = r * np.sqrt(rng.uniform(size=n))
        p[k, 0], p[k, 1] = rad[k] * np.cos(theta[k]), rad[k] * np.sin(theta[k])
        p[k, 2] = np.where(top[k], h, -h)
    else:
        s = _unit_sphere(rng, n) * r
        s[:, 2] = np.abs(s[:, 2]) * np.where(top, 1, -1)
        p[k] = s[k] + np.stack([np.zeros(n), np.zeros(n), np.where(top, h, -h)], axis=1)[k]
    return p


def _primitive_area(geom_type: int, size: np.ndarray) -> float:
    t = mujoco.mjtGeom
    if geom_type == t.mjGEOM_BOX:
        hx, hy, hz = size[:3]
        return 8 * (hx * hy + hy * hz + hx * hz)
    if geom_type == t.mjGEOM_SPHERE:
        return 4 * np.pi * size[0] ** 2
    if geom_type == t.mjGEOM_CYLINDER:
        return 2 * np.pi * size[0] * 2 * size[1] + 2 * np.pi * size[0] ** 2
    if geom_type == t.mjGEOM_CAPSULE:
        return 2 * np.pi * size[0] * 2 * size[1] + 4 * np.pi * size[0] ** 2
    if geom_type == t.mjGEOM_ELLIPSOID:  # Knud Thomsen's approximation
        a, b, c = size[:3]
        pw = 1.6075
        return 4 * np.pi * (((a * b) ** pw + (a * c) ** pw + (b * c) ** pw) / 3) ** (1 / pw)
    raise ValueError(f"cannot sample the surface of geom type {mujoco.mjtGeom(geom_type).name}")


class Scene:
    """One MetaWorld task at one seeded layout, with the ground truth a diagnostic needs.

    task:     a MetaWorld v3 task with an entry in `TASK_OBJECTS` (or pass `body=`)
    size:     square render side in pixels
    episode:  layout index in `split` (`robot_dift.sim.layouts`: the same layouts evaluation uses)
    body:     override the task's object body
    """

    def __init__(
        self,
        task: str,
        size: int = 128,
        episode: int = 0,
        split: str = "eval",
        seed: int = 0,
        body: str | None = None,
    ):
        # lazy: keeps 'diagnose --help' free of gymnasium
        from robot_dift.sim.metaworld_env import MetaWorldEnv

        self.task, self.size, self.episode, self.split, self.seed = task, int(size), episode, split, seed
        self.body_name = body if body is not None else object_body_of(task)
        self.env = MetaWorldEnv(EnvConfig(task, image_size=size, split=split, seed=seed, render_images=False))
        self.env.reset(options={"episode": episode})
        self.layout_seed = self.env.layout_seed
        self.model: mujoco.MjModel = self.env.mujoco_model
        self.data: mujoco.MjData = self.env.mujoco_data
        # MetaWorld's reset writes fixed bodies' layout poses (model.body_pos) after its last
        # mj_forward, so the reset frame shows them where the previous layout had them; re-pose.
        mujoco.mj_forward(self.model, self.data)
        self.body = self.body_id(self.body_name)
        self.root = self._root_of(self.body)
        self.geoms = self.visible_geoms(self.body)  # the object's visible geoms
        self.root_geoms = self.visible_geoms(self.root)
        self._renderer = GroundTruthRenderer(self.model, self.size)

    # ---------------------------------------------------------------- model lookup
    def body_id(self, name: str) -> int:
        names = [self.model.body(i).name for i in range(self.model.nbody)]
        if name not in names or not name:
            hint = difflib.get_close_matches(name, [n for n in names if n], n=1)
            raise KeyError(
                f"task {self.task!r} has no body {name!r}{f' (did you mean {hint[0]!r}?)' if hint else ''}; "
                f"its named bodies: {', '.join(n for n in names if n)}"
            )
        return names.index(name)

    def _root_of(self, body: int) -> int:
        while self.model.body_parentid[body] != 0:
            body = int(self.model.body_parentid[body])
        return body

    def subtree(self, body: int) -> list[int]:
        out = []
        for b in range(self.model.nbody):
            c = b
            while c > 0 and c != body:
                c = int(self.model.body_parentid[c])
            if c == body and b > 0:
                out.append(b)
        return out

    def visible_geoms(self, body: int) -> np.ndarray:
        """Geom ids of `body`'s subtree that render: group 0-2, rgba alpha > 0."""
        bodies = set(self.subtree(body))
        m = self.model
        geoms = [
            g
            for g in range(m.ngeom)
            if m.geom_bodyid[g] in bodies and m.geom_group[g] in VISIBLE_GROUPS and m.geom_rgba[g][3] > 0
        ]
        if not geoms:
            raise ValueError(f"body {m.body(body).name!r} of task {self.task!r} has no visible geoms")
        return np.asarray(geoms, dtype=np.int64)

    def object_joint(self) -> int:
        """The object body's own slide or hinge joint (button travel, drawer slide, door hinge)."""
        m = self.model
        adr, num = m.body_jntadr[self.body], m.body_jntnum[self.body]
        for j in range(adr, adr + num):
            if m.jnt_type[j] in (mujoco.mjtJoint.mjJNT_SLIDE, mujoco.mjtJoint.mjJNT_HINGE):
                return int(j)
        raise ValueError(
            f"object body {self.body_name!r} of task {self.task!r} has no slide or hinge joint to move"
        )

    def _free_joint(self, body: int) -> int | None:
        m = self.model
        adr, num = m.body_jntadr[body], m.body_jntnum[body]
        for j in range(adr, adr + num):
            if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
                return int(j)
        return None

    # ---------------------------------------------------------------- rendering
    def check_camera(self, camera: str) -> str:
        check_cameras((camera,), METAWORLD_CAMERAS)
        return camera

    def render(self, camera: str) -> np.ndarray:
        """(size, size, 3) uint8 upright RGB."""
        return self._renderer.render(self.data, self.check_camera(camera))

    def render_depth(self, camera: str) -> np.ndarray:
        """(size, size) float32 depth along the view axis, metres."""
        return self._renderer.render_depth(self.data, self.check_camera(camera))

    def render_segmentation(self, camera: str) -> np.ndarray:
        """(size, size) int64 geom id per pixel; -1 where no geom is hit."""
        seg = self._renderer.render_segmentation(self.data, self.check_camera(camera))
        return np.where(seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1).astype(np.int64)

    def mask(self, camera: str, geoms: np.ndarray | None = None) -> np.ndarray:
        """(size, size) bool: pixels showing `geoms` (default: the object's visible geoms)."""
        return np.isin(self.render_segmentation(camera), self.geoms if geoms is None else geoms)

    def require_visible(self, camera: str, min_pixels: int = 4) -> np.ndarray:
        """The object's mask; ValueError naming task, body and camera if it covers < min_pixels."""
        mask = self.mask(camera)
        if mask.sum() < min_pixels:
            raise ValueError(
                f"camera {camera!r} does not see the object {self.body_name!r} of task {self.task!r} "
                f"(layout episode {self.episode}, {self.size} px): {int(mask.sum())} object pixels, "
                f"need >= {min_pixels}; try another camera or a larger size"
            )
        return mask

    # ---------------------------------------------------------------- surface points
    def sample_surface(self, n: int, seed: int, geoms: np.ndarray | None = None) -> SurfacePoints:
        """n points, area-weighted over the visible geoms' surfaces; reproducible from `seed`."""
        m = self.model
        geoms = self.geoms if geoms is None else np.asarray(geoms)
        rng = np.random.default_rng(seed)
        areas, samplers = [], []
        for g in geoms:
            if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
                mesh = m.geom_dataid[g]
                verts = m.mesh_vert[m.mesh_vertadr[mesh] : m.mesh_vertadr[mesh] + m.mesh_vertnum[mesh]]
                faces = m.mesh_face[m.mesh_faceadr[mesh] : m.mesh_faceadr[mesh] + m.mesh_facenum[mesh]]
                tri = verts[faces].astype(np.float64)  # (F, 3 corners, 3)
                tri_area = 0.5 * np.linalg.norm(
                    np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1
                )
                areas.append(tri_area.sum())
                samplers.append(("mesh", tri, tri_area))
            else:
                areas.append(_primitive_area(int(m.geom_type[g]), m.geom_size[g]))
                samplers.append(("primitive", int(m.geom_type[g]), m.geom_size[g].astype(np.float64)))
        areas = np.asarray(areas)
        which = rng.choice(len(geoms), size=n, p=areas / areas.sum())
        local = np.zeros((n, 3))
        for i, sampler in enumerate(samplers):
            idx = np.flatnonzero(which == i)
            if len(idx):
                local[idx] = self._sample_geom(sampler, rng, len(idx))
        return SurfacePoints(geoms[which].astype(np.int64), local)

    @staticmethod
    def _sample_geom(sampler, rng: np.random.Generator, n: int) -> np.ndarray:
        t = mujoco.mjtGeom
        if sampler[0] == "mesh":
            _, tri, tri_area = sampler
            f = rng.choice(len(tri), size=n, p=tri_area / tri_area.sum())
            u, v = rng.uniform(size=n), rng.uniform(size=n)
            flip = u + v > 1  # uniform on the triangle: fold the upper half back
            u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
            a, b, c = tri[f, 0], tri[f, 1], tri[f, 2]
            return a + u[:, None] * (b - a) + v[:, None] * (c - a)
        _, geom_type, size = sampler
        if geom_type == t.mjGEOM_BOX:
            return _box_surface(size, rng, n)
        if geom_type == t.mjGEOM_SPHERE:
            return _unit_sphere(rng, n) * size[0]
        if geom_type == t.mjGEOM_ELLIPSOID:  # not exactly area-uniform; fine for diagnostics
            return _unit_sphere(rng, n) * size[:3]
        if geom_type == t.mjGEOM_CYLINDER:
            return _cylinder_surface(size[0], size[1], rng, n, "flat")
        if geom_type == t.mjGEOM_CAPSULE:
            return _cylinder_surface(size[0], size[1], rng, n, "round")
        raise ValueError(f"cannot sample geom type {t(geom_type).name}")

    def world(self, points: SurfacePoints) -> np.ndarray:
        """(N, 3) world positions of `points` in the current state."""
        xpos = self.data.geom_xpos[points.geom]  # (N, 3)
        xmat = self.data.geom_xmat[points.geom].reshape(-1, 3, 3)  # (N, 3, 3)
        return xpos + np.einsum("nij,nj->ni", xmat, points.local)

    def camera_depth(self, camera: str, world: np.ndarray) -> np.ndarray:
        """(N,) depth of world points along `camera`'s view axis (positive in front)."""
        cam = self.data.cam(camera)
        return -((np.asarray(world) - cam.xpos) @ cam.xmat.reshape(3, 3))[:, 2]

    def project(self, camera: str, world: np.ndarray) -> np.ndarray:
        """(N, 2) (column, row) pixel coordinates in the oriented image; NaN behind the camera."""

        world = np.asarray(world, dtype=np.float64)
        out = np.full((len(world), 2), np.nan)
        front = self.camera_depth(camera, world) > 1e-6
        if front.any():
            out[front] = project_points(self.model, self.data, camera, self.size, world[front])
        return out

    def focal(self, camera: str) -> float:
        return 0.5 * self.size / np.tan(0.5 * np.deg2rad(self.model.cam(camera).fovy[0]))

    def visible(
        self,
        camera: str,
        points: SurfacePoints,
        depth: np.ndarray | None = None,
        segmentation: np.ndarray | None = None,
        same_geom: bool = False,
    ) -> np.ndarray:
        """(N,) bool: in the image, unoccluded (depth test) and on the object in the segmentation.

        `same_geom` demands the pixel show the point's own geom rather than any object geom.
        Pass `depth` / `segmentation` renders of the current state to skip re-rendering.
        """
        world = self.world(points)
        uv = self.project(camera, world)
        z = self.camera_depth(camera, world)
        inside = np.isfinite(uv).all(1) & (uv >= 0).all(1) & (uv < self.size).all(1)
        col = np.clip(np.floor(np.nan_to_num(uv[:, 0])).astype(int), 0, self.size - 1)
        row = np.clip(np.floor(np.nan_to_num(uv[:, 1])).astype(int), 0, self.size - 1)
        depth = self.render_depth(camera) if depth is None else depth
        seg = self.render_segmentation(camera) if segmentation is None else segmentation
        tol = DEPTH_TOL_M + DEPTH_TOL_PX * z / self.focal(camera)
        unoccluded = np.abs(depth[row, col] - z) <= tol
        on_object = seg[row, col] == points.geom if same_geom else np.isin(seg[row, col], self.geoms)
        return inside & unoccluded & on_object

    def sample_visible(self, camera: str, n: int, seed: int, oversample: int = 20) -> SurfacePoints:
        """Up to n surface points visible from `camera` (candidates drawn `oversample` x n at a time)."""
        candidates = self.sample_surface(max(n * oversample, 64), seed)
        keep = candidates.subset(np.flatnonzero(self.visible(camera, candidates)))
        if len(keep) == 0:
            self.require_visible(camera)  # names the camera if it does not see the object at all
            raise ValueError(
                f"no sampled surface point of {self.body_name!r} ({self.task!r}) is visible from {camera!r}"
            )
        return keep.subset(np.arange(min(n, len(keep))))

    # ---------------------------------------------------------------- perturbations
    @contextlib.contextmanager
    def restored(self) -> Iterator[None]:
        """Restore qpos, qvel, mocap and the model's body poses on exit (then mj_forward)."""
        m, d = self.model, self.data
        saved = (d.qpos.copy(), d.qvel.copy(), d.mocap_pos.copy(), d.mocap_quat.copy())
        body_pos, body_quat = m.body_pos.copy(), m.body_quat.copy()
        try:
            yield
        finally:
            d.qpos[:], d.qvel[:], d.mocap_pos[:], d.mocap_quat[:] = saved
            m.body_pos[:], m.body_quat[:] = body_pos, body_quat
            mujoco.mj_forward(m, d)

    @contextlib.contextmanager
    def translate(self, delta_m: Sequence[float], body: int | None = None) -> Iterator[None]:
        """Move `body` (default: the object's root) by `delta_m` (3,) metres in world axes."""
        body = self.root if body is None else body
        delta = np.asarray(delta_m, dtype=np.float64)
        with self.restored():
            free = self._free_joint(body)
            if free is not None:
                adr = self.model.jnt_qposadr[free]
                self.data.qpos[adr : adr + 3] += delta
            else:
                parent = self.model.body_parentid[body]
                self.model.body_pos[body] += self.data.xmat[parent].reshape(3, 3).T @ delta
            mujoco.mj_forward(self.model, self.data)
            yield

    @contextlib.contextmanager
    def rotate(self, axis: Sequence[float], degrees: float, body: int | None = None) -> Iterator[None]:
        """Rotate `body` (default: the object's root) by `degrees` about a world axis through its origin."""
        body = self.root if body is None else body
        q_delta = _quat_axis_angle(axis, degrees)
        with self.restored():
            free = self._free_joint(body)
            if free is not None:
                adr = self.model.jnt_qposadr[free]
                q = self.data.qpos[adr + 3 : adr + 7].copy()
                self.data.qpos[adr + 3 : adr + 7] = _quat_mul(q_delta, q)
            else:
                q_parent = self.data.xquat[self.model.body_parentid[body]].copy()
                # world = q_parent * q_body  ->  q_body' = q_parent^-1 * q_delta * q_parent * q_body
                q_local = _quat_mul(_quat_inv(q_parent), _quat_mul(q_delta, q_parent))
                self.model.body_quat[body] = _quat_mul(q_local, self.model.body_quat[body].copy())
            mujoco.mj_forward(self.model, self.data)
            yield

    def joint_step(self, amount: float) -> float:
        """A joint displacement of |amount| (metres or radians) that stays inside the joint range."""
        j = self.object_joint()
        q = self.data.qpos[self.model.jnt_qposadr[j]]
        lo, hi = self.model.jnt_range[j]
        if not self.model.jnt_limited[j] or q + abs(amount) <= hi + 1e-9:
            return abs(amount)
        if q - abs(amount) >= lo - 1e-9:
            return -abs(amount)
        raise ValueError(
            f"joint {self.model.joint(j).name!r} of {self.task!r} cannot move {amount} within its range "
            f"[{lo}, {hi}] from {q}"
        )

    @contextlib.contextmanager
    def move_joint(self, delta: float) -> Iterator[None]:
        """Displace the object's slide (metres) or hinge (radians) joint by `delta`."""
        j = self.object_joint()
        with self.restored():
            self.data.qpos[self.model.jnt_qposadr[j]] += delta
            mujoco.mj_forward(self.model, self.data)
            yield

    def joint_kind(self) -> str:
        return "slide" if self.model.jnt_type[self.object_joint()] == mujoco.mjtJoint.mjJNT_SLIDE else "hinge"

    # ---------------------------------------------------------------- state, demonstrations
    def get_state(self) -> np.ndarray:
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, state, spec)
        return state

    def set_state(self, state: np.ndarray) -> None:
        mujoco.mj_setState(self.model, self.data, state, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(self.model, self.data)

    def expert_rollout(self, steps: int) -> list[np.ndarray]:
        """States [s_0 .. s_steps] of the scripted expert from this layout (the scene is left at s_0)."""
        start = self.get_state()
        states = [start]
        for _ in range(steps):
            self.env.step(self.env.expert_action())
            states.append(self.get_state())
        self.env.reset(options={"episode": self.episode})  # the env's own bookkeeping back at step 0
        self.set_state(start)
        return states

    def proprio(self) -> np.ndarray:
        """(4,) float32 hand xyz + gripper opening of the current state (what MetaWorldEnv's "state" holds)."""
        from robot_dift.sim.metaworld_env import STATE_DIM  # lazy: keeps 'diagnose --help' free of gymnasium

        return np.asarray(self.env._env._get_obs()[:STATE_DIM], dtype=np.float32)

    def describe(self) -> dict:
        return {
            "task": self.task,
            "body": self.body_name,
            "root": self.model.body(self.root).name,
            "episode": self.episode,
            "split": self.split,
            "layout_seed": self.layout_seed,
            "size": self.size,
        }

    def close(self) -> None:
        self._renderer.close()
        self.env.close()

    def __enter__(self) -> Scene:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
