"""Simulator ground truth: surface points project onto the object's mask; perturbations restore the scene."""

import numpy as np
import pytest
from scipy.ndimage import binary_dilation

from robot_dift.diagnose.groundtruth import TASK_OBJECTS, Scene, object_body_of


@pytest.fixture(scope="module")
def peg():
    with Scene("peg-insert-side-v3", size=96) as scene:
        yield scene


@pytest.mark.parametrize(
    "task, cameras",
    [
        ("peg-insert-side-v3", ("corner", "gripperPOV", "topview")),  # free joint, primitive geom
        ("button-press-v3", ("corner", "topview")),  # mesh geoms on a slide joint
        ("drawer-open-v3", ("corner3", "gripperPOV")),  # mesh geoms, nested fixed bodies
    ],
)
def test_visible_points_project_within_one_pixel_of_the_object_mask(task, cameras):
    with Scene(task, size=96) as scene:
        pts = scene.sample_surface(1500, seed=0)
        for cam in cameras:
            # visibility by the depth test alone, so the segmentation check below is not circular
            world = scene.world(pts)
            uv, z = scene.project(cam, world), scene.camera_depth(cam, world)
            inside = np.isfinite(uv).all(1) & (uv >= 0).all(1) & (uv < scene.size).all(1)
            col = np.clip(np.nan_to_num(uv[:, 0]).astype(int), 0, scene.size - 1)
            row = np.clip(np.nan_to_num(uv[:, 1]).astype(int), 0, scene.size - 1)
            depth = scene.render_depth(cam)
            tol = 1.5e-3 + 0.75 * z / scene.focal(cam)
            seen = inside & (np.abs(depth[row, col] - z) <= tol)
            assert seen.sum() > 50, (task, cam, int(seen.sum()))
            near_mask = binary_dilation(scene.mask(cam), iterations=1)
            assert near_mask[row[seen], col[seen]].mean() == 1.0, (task, cam)
            # the full test (depth + segmentation) keeps most depth-visible points
            assert scene.visible(cam, pts).sum() >= 0.75 * seen.sum()


def test_surface_sampling_is_reproducible_and_on_the_surface(peg):
    a, b = peg.sample_surface(100, seed=3), peg.sample_surface(100, seed=3)
    assert np.array_equal(a.geom, b.geom) and np.array_equal(a.local, b.local)
    assert not np.array_equal(a.local, peg.sample_surface(100, seed=4).local)
    # the peg is one box geom: every local point lies on one of its faces
    half = peg.model.geom_size[a.geom[0]]
    on_face = np.isclose(np.abs(a.local), half, atol=1e-9).any(1) & (np.abs(a.local) <= half + 1e-9).all(1)
    assert on_face.all()


def test_perturbations_move_points_rigidly_and_restore_the_state(peg):
    pts = peg.sample_surface(50, seed=0)
    before, qpos, body_pos = peg.world(pts), peg.data.qpos.copy(), peg.model.body_pos.copy()
    with peg.translate((0.004, -0.002, 0.001)):
        assert np.allclose(peg.world(pts) - before, [0.004, -0.002, 0.001], atol=1e-9)
    with peg.rotate((0, 0, 1), 5.0):
        after = peg.world(pts)
        pairwise = lambda p: np.linalg.norm(p[:, None] - p[None], axis=-1)  # noqa: E731
        assert np.allclose(pairwise(after), pairwise(before), atol=1e-9)
        assert not np.allclose(after, before)
    assert np.array_equal(peg.data.qpos, qpos) and np.array_equal(peg.model.body_pos, body_pos)
    assert np.allclose(peg.world(pts), before)


def test_fixed_body_and_joint_perturbations_restore():
    with Scene("button-press-v3", size=64) as scene:
        pts = scene.sample_surface(30, seed=0)
        before = scene.world(pts)
        with scene.translate((0.0, 0.0, 0.01)):  # the button box has no joint: body_pos is edited
            assert np.allclose(scene.world(pts) - before, [0, 0, 0.01], atol=1e-9)
        step = scene.joint_step(0.005)
        with scene.move_joint(step):
            moved = np.linalg.norm(scene.world(pts) - before, axis=1)
            assert np.allclose(moved, 0.005, atol=1e-9)  # a slide joint moves every point 5 mm
        assert scene.joint_kind() == "slide"
        assert np.allclose(scene.world(pts), before)


def test_clear_errors_for_unknown_task_body_and_blind_camera():
    with pytest.raises(KeyError, match="no object body is registered for task 'no-such-task'"):
        object_body_of("no-such-task")
    with pytest.raises(KeyError, match="did you mean 'button-press-v3'"):
        object_body_of("button-pres-v3")
    with pytest.raises(KeyError, match="task 'button-press-v3' has no body 'nonexistent'"):
        Scene("button-press-v3", size=32, body="nonexistent")
    with Scene("button-press-v3", size=64) as scene:
        with pytest.raises(ValueError, match="camera 'gripperPOV' does not see the object 'button'"):
            scene.require_visible("gripperPOV")
        with pytest.raises(ValueError, match="camera 'gripperPOV' does not see"):
            scene.sample_visible("gripperPOV", 5, seed=0)
        with pytest.raises(ValueError, match="unknown camera 'nope'"):
            scene.render("nope")


@pytest.mark.slow
def test_every_registered_task_has_its_body_and_visible_geoms():
    for task, body in TASK_OBJECTS.items():
        with Scene(task, size=32) as scene:
            assert scene.body_name == body and len(scene.geoms) > 0
