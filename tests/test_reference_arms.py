"""The grid's reference arms (encoders/reference.py): `blind` sees nothing of the frames; `frozen-random`
is the Robot-DIFT architecture at a seeded random init, frozen."""

from __future__ import annotations

import pytest
import torch
from helpers import tiny_obs, tiny_policy, tiny_policy_config

from robot_dift.constants import OBS_IMAGES, OBS_STATE
from robot_dift.encoders import build_encoder, get_spec, load_encoder
from robot_dift.encoders.reference import BlindConfig, FrozenRandomConfig
from robot_dift.grid.spec import SpecError, parse_spec


def _actions(policy, obs):
    return policy.predict_action_chunk(obs, generator=torch.Generator().manual_seed(3))  # (B, Ta, Da)


def _with_state(obs, dim, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {**obs, OBS_STATE: torch.rand(len(obs["task"]), 2, dim, generator=g)}


def test_blind_actions_are_bitwise_unchanged_when_its_images_are_noise():
    policy = tiny_policy("blind", "s2fpn", use_state=True, state_dim=4).eval()
    obs = _with_state(tiny_obs(b=2, seed=0), 4)
    noise = {**obs, OBS_IMAGES: torch.randint(0, 256, obs[OBS_IMAGES].shape, dtype=torch.uint8)}
    black = {**obs, OBS_IMAGES: torch.zeros_like(obs[OBS_IMAGES])}
    a = _actions(policy, obs)
    assert torch.equal(a, _actions(policy, noise)) and torch.equal(a, _actions(policy, black))
    # what it does read: the proprioception and the instruction
    assert not torch.equal(a, _actions(policy, _with_state(obs, 4, seed=1)))
    assert not torch.equal(a, _actions(policy, {**obs, "task": ["open the drawer", "close the drawer"]}))


def test_the_same_check_catches_an_encoder_that_reads_its_images():
    # the control: the same swap moves a seeing encoder's actions (so the blind test above can fail)
    policy = tiny_policy("resnet18-gn", "native", encoder_fields={"width": 16}).eval()
    obs = tiny_obs(b=2, seed=0)
    noise = {**obs, OBS_IMAGES: torch.randint(0, 256, obs[OBS_IMAGES].shape, dtype=torch.uint8)}
    assert not torch.equal(_actions(policy, obs), _actions(policy, noise))


def test_blind_has_no_weights_and_one_constant_map(tmp_path):
    encoder = build_encoder(BlindConfig())
    assert sum(p.numel() for p in encoder.parameters()) == 0
    maps = encoder(torch.rand(3, 3, 8, 8))
    assert list(maps) == ["blank"] and maps["blank"].shape == (3, 8, 1, 1) and not maps["blank"].any()
    again = load_encoder(encoder.save_pretrained(tmp_path / "blind"))
    assert again.config.replace(source=None) == encoder.config
    with pytest.raises(ValueError, match="channels=0"):
        BlindConfig(channels=0)
    with pytest.raises(ValueError, match="one map, 'blank'"):
        BlindConfig(maps=("us3",))


def test_frozen_random_is_the_robot_dift_architecture_at_a_seeded_random_init(tmp_path):
    config = tiny_policy_config("frozen-random").encoder
    assert isinstance(config, FrozenRandomConfig) and config.source is not None
    # the tiny preset's folder is itself a seed-0 random init (in a grid the source is the trained teacher)
    config = config.replace(init_seed=5)
    a, b = build_encoder(config), build_encoder(config)
    source = build_encoder(tiny_policy_config("robot-dift").encoder)  # the same folder as Robot-DIFT
    ua, ub, us = (e.student.unet.state_dict() for e in (a, b, source))
    assert ua.keys() == us.keys() and all(ua[k].shape == us[k].shape for k in ua)  # the architecture
    assert all(torch.equal(ua[k], ub[k]) for k in ua)  # seeded: the same random network every build
    assert not all(torch.equal(ua[k], us[k]) for k in ua)  # not the source's weights
    other = build_encoder(config.replace(init_seed=6)).student.unet.state_dict()
    assert not all(torch.equal(ua[k], other[k]) for k in ua)
    # the frozen input stage is the source's own VAE
    va, vs = a.latents.state_dict(), source.latents.state_dict()
    assert all(torch.equal(va[k], vs[k]) for k in va)
    assert a.make_distiller(None) is None and not get_spec("frozen-random").stage1
    assert a.map_channels() == source.map_channels()
    # its export reloads the random weights it saved (not a fresh draw)
    reloaded = load_encoder(a.save_pretrained(tmp_path / "fr")).student.unet.state_dict()
    assert all(torch.equal(ua[k], reloaded[k]) for k in ua)
    with pytest.raises(ValueError, match="frozen-random needs a source"):
        build_encoder(config.replace(source=None))


def test_frozen_random_refuses_a_stage_i_in_a_spec():
    data = {
        "name": "x",
        "tasks": {"target": ["button-press-topdown-v3"], "pretrain": ["drawer-open-v3"]},
        "arms": [{"name": "fr", "encoder": "frozen-random", "stage1": "anneal"}],
    }
    with pytest.raises(SpecError, match="has no Teacher"):
        parse_spec(data)
    data["arms"] = [{"name": "b", "encoder": "blind"}, {"name": "fr", "encoder": "frozen-random"}]
    assert [a.encoder for a in parse_spec(data).arms] == ["blind", "frozen-random"]
