"""MetaWorld adapter: observation contract, orientation, layouts, experts, unavailable simulators."""

import sys

import mujoco
import numpy as np
import pytest

from robot_dift.sim.base import EnvConfig, SimulatorUnavailableError
from robot_dift.sim.instructions import METAWORLD_INSTRUCTIONS, task_of_instruction
from robot_dift.sim.layouts import SPLIT_SPAN, layout_seed, split_of_seed
from robot_dift.sim.registry import make_env
from robot_dift.sim.render import METAWORLD_CAMERAS, orient_image, project_points


@pytest.fixture(scope="module")
def env():
    env = make_env(EnvConfig("button-press-topdown-v3", image_size=64, max_steps=5))
    yield env
    env.close()


def test_reset_step_shapes_and_dtypes(env):
    obs, info = env.reset(options={"episode": 0})
    assert env.observation_space.contains(obs)
    assert set(obs["images"]) == {"corner", "gripperPOV"}
    for img in obs["images"].values():
        assert img.shape == (64, 64, 3) and img.dtype == np.uint8 and img.flags.c_contiguous
        assert img.std() > 5  # a real render, not a blank buffer
    assert obs["state"].shape == (4,) and obs["state"].dtype == np.float32
    np.testing.assert_allclose(obs["state"], env.full_observation[:4].astype(np.float32))
    assert obs["instruction"] == "press the button down from above"
    assert info["success"] is False and info["split"] == "train"
    assert env.sim_state().shape == (env.mujoco_model.nq + env.mujoco_model.nv,)
    for t in range(5):
        obs, reward, terminated, truncated, info = env.step(np.zeros(4, np.float32))
        assert isinstance(info["success"], bool) and terminated is False
        assert truncated == (t == 4)
    with pytest.raises(RuntimeError, match="truncated at max_steps=5"):
        env.step(np.zeros(4))
    env.reset()
    with pytest.raises(ValueError, match=r"\(4,\)"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="non-finite"):
        env.step(np.array([np.nan, 0, 0, 0]))


def test_gymnasium_env_checker_passes():
    from gymnasium.utils.env_checker import check_env

    e = make_env(EnvConfig("reach-v3", image_size=32))
    check_env(e)
    e.close()


def test_orient_image_rotates_180():
    img = np.arange(6).reshape(2, 3)
    np.testing.assert_array_equal(orient_image(img, True), [[5, 4, 3], [2, 1, 0]])
    np.testing.assert_array_equal(orient_image(img, False), img)


@pytest.mark.parametrize("camera", ["corner", "topview"])
def test_rendered_geoms_land_where_the_camera_model_projects_them(env, camera):
    """Segmentation pixels of each geom vs the pinhole projection of its centre: only the
    correct orientation (rotated for corner, as-is for topview) makes them agree."""
    env.reset(options={"episode": 1})
    model, data, size = env.mujoco_model, env.mujoco_data, env.image_size
    seg = env._renderer.render_segmentation(data, camera)
    errors, errors_if_flipped = [], []
    for geom in range(model.ngeom):
        mask = (seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM) & (seg[..., 0] == geom)
        if not 10 <= mask.sum() <= 0.05 * size * size:
            continue
        rows, cols = np.nonzero(mask)
        centroid = np.array([cols.mean() + 0.5, rows.mean() + 0.5])
        projected = project_points(model, data, camera, size, data.geom_xpos[geom][None])[0]
        errors.append(np.linalg.norm(projected - centroid))
        errors_if_flipped.append(np.linalg.norm((size - projected) - centroid))
    assert len(errors) >= 8
    assert np.median(errors) < 0.08 * size
    assert np.median(errors_if_flipped) > 4 * np.median(errors)
    assert METAWORLD_CAMERAS[camera] == (camera == "corner")


def test_layout_seeds_lie_in_disjoint_ranges():
    for index in range(200):
        assert 0 <= layout_seed("pick-place-v3", "train", index, 7) < SPLIT_SPAN
        assert SPLIT_SPAN <= layout_seed("pick-place-v3", "eval", index, 7) < 2 * SPLIT_SPAN
    assert layout_seed("a", "train", 3) == layout_seed("a", "train", 3)
    assert layout_seed("a", "train", 3) != layout_seed("b", "train", 3)
    assert split_of_seed(layout_seed("a", "eval", 0)) == "eval"
    with pytest.raises(ValueError, match="unknown layout split 'test'"):
        layout_seed("a", "test", 0)


def test_train_and_eval_layouts_never_coincide():
    """Object and goal positions of 40 train vs 40 eval resets: all distinct, deterministic."""

    def layouts(split):
        e = make_env(EnvConfig("pick-place-v3", split=split, render_images=False))
        out = []
        for i in range(40):
            e.reset(options={"episode": i})
            obj, goal = e.object_and_goal()
            out.append(np.concatenate([obj, goal]))
        e.reset(options={"episode": 3})
        again = np.concatenate(e.object_and_goal())
        e.close()
        return np.stack(out), again

    train, train_again = layouts("train")
    evals, _ = layouts("eval")
    np.testing.assert_array_equal(train[3], train_again)  # same episode -> same layout
    gaps = np.linalg.norm(train[:, None, :] - evals[None, :, :], axis=-1)  # (40, 40)
    assert gaps.min() > 1e-3
    assert np.unique(train.round(6), axis=0).shape[0] == 40  # episodes differ within a split


def test_raw_seed_must_belong_to_the_split():
    e = make_env(EnvConfig("reach-v3", split="eval", render_images=False))
    with pytest.raises(ValueError, match="belongs to the 'train' split"):
        e.reset(seed=5)
    e.reset(seed=SPLIT_SPAN + 5)
    e.close()


def test_scripted_expert_solves_its_task():
    e = make_env(EnvConfig("button-press-topdown-v3", render_images=False, max_steps=200))
    e.reset(options={"episode": 0})
    success = False
    for _ in range(200):
        _, _, _, truncated, info = e.step(e.expert_action())
        success |= info["success"]
        if success or truncated:
            break
    e.close()
    assert success


def test_every_metaworld_task_has_a_distinct_instruction():
    import metaworld

    assert set(METAWORLD_INSTRUCTIONS) == set(metaworld.MT1.ENV_NAMES)
    assert len(set(METAWORLD_INSTRUCTIONS.values())) == 50
    for task, text in METAWORLD_INSTRUCTIONS.items():
        assert task_of_instruction(text) == task


def test_bad_config_values_are_named():
    with pytest.raises(ValueError, match="image_size"):
        EnvConfig("reach-v3", image_size=4)
    with pytest.raises(ValueError, match="Did you mean 'drawer-open-v3'"):
        EnvConfig("drawer-opn-v3")
    with pytest.raises(ValueError, match="unknown camera 'wrist'.*gripperPOV"):
        make_env(EnvConfig("reach-v3", cameras=("corner", "wrist"), render_images=False))


@pytest.mark.parametrize(
    "task, module, words",
    [
        (
            "libero_10/KITCHEN_SCENE8_put_both_moka_pots_on_the_stove",
            "libero",
            ["LIBERO", "'libero'", "pip install libero"],
        ),
        ("robocasa/OpenDrawer", "robosuite", ["RoboCasa", "'robosuite'", "pip install robosuite"]),
    ],
)
def test_unavailable_simulators_say_what_is_missing(monkeypatch, task, module, words):
    monkeypatch.setitem(sys.modules, module, None)  # makes `import module` fail as if absent
    with pytest.raises(SimulatorUnavailableError) as err:
        make_env(EnvConfig(task))
    for word in words:
        assert word in str(err.value)


def test_reset_frame_shows_the_new_layout():
    """MetaWorld moves the objects after its last mj_forward: the first frame must show the new layout."""
    import mujoco

    from robot_dift.sim.base import EnvConfig
    from robot_dift.sim.metaworld_env import MetaWorldEnv

    env = MetaWorldEnv(EnvConfig("peg-insert-side-v3", cameras=("corner",), image_size=64, split="eval"))
    try:
        for episode in (0, 1):
            obs, _ = env.reset(options={"episode": episode})
            before = env.mujoco_data.geom_xpos.copy()
            mujoco.mj_forward(env.mujoco_model, env.mujoco_data)
            assert np.allclose(before, env.mujoco_data.geom_xpos)  # nothing left to update
            assert np.array_equal(obs["images"]["corner"], env.render_camera("corner"))
    finally:
        env.close()
