"""Fast offscreen RGB rendering of MuJoCo cameras, oriented the way a person would see them.

MetaWorld's built-in `render()` goes through gymnasium's MujocoRenderer with 4x multisampling,
shadows and reflections: 110-190 ms a frame on a laptop CPU. `CameraRenderer` owns one
`mujoco.Renderer` with multisampling off (`model.vis.quality.offsamples = 0`, set before the
GL buffers are created) and the SHADOW and REFLECTION scene flags off: ~8 ms a frame at 128 px,
~12 ms at 256 px (docs/facts.md section 5).

Orientation: MetaWorld's corner cameras are rolled ~180 degrees, so their raw render is upside
down *and* mirrored; flipping rows alone would leave a mirror image, so they are rotated 180
degrees (`img[::-1, ::-1]`). topview and gripperPOV are already upright. `project_points` maps
world points to pixels of the *oriented* image, which is how the tests prove the orientation.
"""

from __future__ import annotations

import atexit
import os
import weakref

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

# Renderers still open at interpreter exit are closed while EGL is alive (otherwise mujoco's
# __del__ runs after the GL library is torn down and prints EGL errors). The hook is registered
# after the first GL context exists, so that it runs before mujoco's own EGL atexit teardown.
_LIVE_RENDERERS: weakref.WeakSet = weakref.WeakSet()
_ATEXIT_REGISTERED = False


def _close_live_renderers() -> None:
    for renderer in list(_LIVE_RENDERERS):
        renderer.close()


# camera name -> does its raw render need a 180-degree rotation to be upright
METAWORLD_CAMERAS: dict[str, bool] = {
    "corner": True,
    "corner2": True,
    "corner3": True,
    "corner4": True,
    "topview": False,
    "gripperPOV": False,
}


def orient_image(image: np.ndarray, rotate_180: bool) -> np.ndarray:
    """Rotate an (h, w, ...) image by 180 degrees (rows and columns reversed) when asked.

    Works for RGB (h, w, 3), depth (h, w) and segmentation (h, w, 2) renders alike. Returns a
    contiguous copy so that callers can hand it to torch / h5py without strides surprises.
    """
    if rotate_180:
        image = image[::-1, ::-1]
    return np.ascontiguousarray(image)


def check_cameras(
    cameras: tuple[str, ...] | list[str], valid: dict[str, bool] | None = None
) -> tuple[str, ...]:
    """Validate camera names; raise ValueError naming the bad one and the valid choices."""
    valid = METAWORLD_CAMERAS if valid is None else valid
    cameras = tuple(cameras)
    if not cameras:
        raise ValueError(f"at least one camera is needed; choose from {sorted(valid)}")
    for cam in cameras:
        if cam not in valid:
            raise ValueError(f"unknown camera {cam!r}; valid cameras: {', '.join(valid)}")
    if len(set(cameras)) != len(cameras):
        raise ValueError(f"camera names repeat: {cameras}")
    return cameras


class CameraRenderer:
    """Renders named cameras of one MuJoCo model at a square resolution with the fast settings.

    The renderer is tied to `model` (the GL context holds its meshes and textures); create one
    per environment and reuse it for every frame and camera.
    """

    def __init__(self, model: mujoco.MjModel, size: int, orientation: dict[str, bool] | None = None):
        if size < 8:
            raise ValueError(f"image size must be >= 8 pixels, got {size=}")
        self.model = model
        self.size = int(size)
        self.orientation = METAWORLD_CAMERAS if orientation is None else orientation
        # Off-screen buffer must hold the image; multisampling off *before* the buffers exist.
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), self.size)
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), self.size)
        model.vis.quality.offsamples = 0
        try:
            self._rgb = mujoco.Renderer(model, self.size, self.size)
        except mujoco.FatalError as err:
            raise RuntimeError(
                f"MuJoCo could not create an offscreen GL context ({err}). Headless rendering needs "
                f"MUJOCO_GL=egl (or osmesa) set before mujoco is first imported; "
                f"MUJOCO_GL is {os.environ.get('MUJOCO_GL')!r} here."
            ) from err
        self._rgb.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        self._rgb.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._seg: mujoco.Renderer | None = None
        global _ATEXIT_REGISTERED
        if not _ATEXIT_REGISTERED:
            atexit.register(_close_live_renderers)
            _ATEXIT_REGISTERED = True
        _LIVE_RENDERERS.add(self)

    def render(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """(size, size, 3) uint8 upright RGB image of `camera`."""
        if self._rgb is None:
            raise RuntimeError("this CameraRenderer was closed")
        self._rgb.update_scene(data, camera=camera)
        return orient_image(self._rgb.render(), self.orientation[camera])

    def render_segmentation(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """(size, size, 2) int32 upright (object id, object type) image; -1 where nothing is hit."""
        if self._seg is None:
            self._seg = mujoco.Renderer(self.model, self.size, self.size)
            self._seg.enable_segmentation_rendering()
        self._seg.update_scene(data, camera=camera)
        return orient_image(self._seg.render(), self.orientation[camera])

    def close(self) -> None:
        for renderer in (self._rgb, self._seg):
            if renderer is not None:
                renderer.close()
        self._rgb = self._seg = None
        _LIVE_RENDERERS.discard(self)


def camera_intrinsics(model: mujoco.MjModel, camera: str, size: int) -> np.ndarray:
    """(3, 3) pinhole intrinsics for a square render: f = (H/2) / tan(fovy/2), centre principal point."""
    fovy = np.deg2rad(model.cam(camera).fovy[0])
    f = 0.5 * size / np.tan(0.5 * fovy)
    c = 0.5 * size
    return np.array([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]])


def project_points(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    camera: str,
    size: int,
    points: np.ndarray,
    orientation: dict[str, bool] | None = None,
) -> np.ndarray:
    """(N, 2) pixel (column, row) coordinates of world `points` (N, 3) in the oriented image.

    MuJoCo cameras look down their local -z with +y up (`data.cam_xpos`, `data.cam_xmat`). Rows
    grow downwards, so camera +y maps to decreasing row; a 180-degree oriented camera mirrors both.
    """
    orientation = METAWORLD_CAMERAS if orientation is None else orientation
    cam = data.cam(camera)
    rot = cam.xmat.reshape(3, 3)  # columns: camera x, y, z axes in world frame
    p_cam = (np.asarray(points, dtype=np.float64) - cam.xpos) @ rot  # (N, 3) in camera frame
    depth = -p_cam[:, 2]  # (N,) positive in front of the camera
    if np.any(depth <= 0):
        raise ValueError(f"points behind camera {camera!r}: depths {depth}")
    k = camera_intrinsics(model, camera, size)
    col = k[0, 2] + k[0, 0] * p_cam[:, 0] / depth  # (N,)
    row = k[1, 2] - k[1, 1] * p_cam[:, 1] / depth  # (N,)
    if orientation.get(camera, False):
        col, row = size - col, size - row
    return np.stack([col, row], axis=1)
