import pytest
import torch

from robot_dift.readout.language import LanguageReadout, ReadoutConfig
from robot_dift.readout.rope2d import RoPE2D, grid_positions
from robot_dift.readout.s2fpn import S2FPN, FPNConfig

CH = {"us3": 64, "us6": 64, "us8": 48}


def _maps(n):
    return {"us3": torch.randn(n, 64, 4, 4), "us6": torch.randn(n, 64, 8, 8), "us8": torch.randn(n, 48, 8, 8)}


@pytest.mark.parametrize(
    "mode,maps", [("s2fpn", ("us3", "us6", "us8")), ("concat", ("us3", "us6", "us8")), ("single", ("us6",))]
)
def test_fpn_shapes(mode, maps):
    fpn = S2FPN(FPNConfig(maps=maps, width=32, groups=8, mode=mode), CH)
    for n in (1, 3):
        assert fpn(_maps(n)).shape == (n, 32, 8, 8)


def test_fpn_follows_global_to_fine_eq():
    """M_1 = P_1, M_i = rho_i(Concat[Up(M_{i-1}), P_i]), M_v = rho_out(M_L), written out by hand."""
    fpn = S2FPN(FPNConfig(maps=("us3", "us6", "us8"), width=32, groups=8), CH).eval()
    f = _maps(2)
    p = [fpn.laterals[k](f[k]) for k in ("us3", "us6", "us8")]
    m = p[0]
    for rho, p_i in zip(fpn.fusions, p[1:], strict=False):
        up = torch.nn.functional.interpolate(m, size=p_i.shape[-2:], mode="bilinear", align_corners=False)
        m = rho(torch.cat([up, p_i], 1))
    assert torch.allclose(fpn(f), fpn.out_block(m), atol=1e-6)


def test_fpn_errors():
    with pytest.raises(ValueError, match="coarse to fine"):
        S2FPN(FPNConfig(maps=("us8", "us3"), width=32, groups=8), CH)(_maps(1))
    with pytest.raises(ValueError, match="not produced"):
        S2FPN(FPNConfig(maps=("us3", "us9"), width=32, groups=8), CH)
    with pytest.raises(ValueError, match="single"):
        FPNConfig(maps=("us3", "us6"), mode="single")
    with pytest.raises(ValueError, match="mode"):
        FPNConfig(mode="bifpn")


def test_rope_scores_depend_only_on_relative_position():
    rope = RoPE2D(16)
    q, k = torch.randn(16), torch.randn(16)

    def score(p, pk):
        pos = torch.tensor([p, pk], dtype=torch.float32)
        qr = rope(q.expand(2, 16), pos)[0]
        kr = rope(k.expand(2, 16), pos)[1]
        return (qr * kr).sum()

    base = score((1, 2), (4, 7))
    assert torch.allclose(base, score((5, 5), (8, 10)), atol=1e-4)  # same offset (3, 5)
    assert torch.allclose(base, score((0, 0), (3, 5)), atol=1e-4)
    assert not torch.allclose(base, score((0, 0), (3, 4)), atol=1e-3)
    # rotation preserves norms; position (0, 0) is the identity
    x = torch.randn(5, 16)
    assert torch.allclose(rope(x, grid_positions(1, 5)).norm(dim=-1), x.norm(dim=-1), atol=1e-5)
    assert torch.allclose(rope(x[:1], torch.zeros(1, 2)), x[:1])


def _readout(**kw):
    return LanguageReadout(
        ReadoutConfig(width=32, heads=4, mlp_hidden=(64,), out_dim=24, text_tokens=7, **kw),
        visual_dim=16,
        text_dim=12,
    ).eval()


@pytest.mark.parametrize("views", [1, 3])
def test_readout_shapes(views):
    out = _readout()(torch.randn(2, views, 16, 4, 4), torch.randn(2, 7, 12))
    assert out.shape == (2, 24)


def test_view_max_is_permutation_invariant():
    r = _readout()
    vis, text = torch.randn(2, 3, 16, 4, 4), torch.randn(2, 7, 12)
    a = r(vis, text)
    b = r(vis[:, [2, 0, 1]], text)
    assert torch.allclose(a, b, atol=1e-6)
    per_view = r.per_view_tokens(vis, text)
    assert per_view.shape == (2, 3, 7, 32)


def test_readout_uses_positions_and_language():
    r = _readout()
    vis, text = torch.randn(1, 1, 16, 4, 4), torch.randn(1, 7, 12)
    shuffled = vis.flatten(3)[..., torch.randperm(16)].reshape(vis.shape)
    assert not torch.allclose(r(vis, text), r(shuffled, text), atol=1e-5)  # RoPE keys see positions
    assert not torch.allclose(r(vis, text), r(vis, torch.randn(1, 7, 12)), atol=1e-5)
    r_nope = _readout(rope="none")
    assert torch.allclose(
        r_nope.per_view_tokens(vis, text), r_nope.per_view_tokens(shuffled, text), atol=1e-5
    )


@pytest.mark.parametrize("rope", ["keys", "keys_values"])
def test_cross_attention_rotates_keys_and_values_as_configured(rope):
    """keys: SDPA(q, R k, v); keys_values: SDPA(q, R k, R v), with R the 2D RoPE of each token."""
    import torch.nn.functional as F
    from einops import rearrange

    r = _readout(rope=rope)
    attn, heads = r.cross_attn, 4
    q_in, tokens, pos = torch.randn(2, 7, 32), torch.randn(2, 16, 32), grid_positions(4, 4)
    q = rearrange(attn.q(q_in), "n l (h d) -> n h l d", h=heads)
    k, v = rearrange(attn.kv(tokens), "n t (two h d) -> two n h t d", two=2, h=heads)
    k = attn.rope(k, pos)
    v = attn.rope(v, pos) if rope == "keys_values" else v
    expected = attn.out(rearrange(F.scaled_dot_product_attention(q, k, v), "n h l d -> n l (h d)"))
    assert torch.allclose(attn(q_in, tokens, pos), expected, atol=1e-6)
    # values rotated or not makes a difference (so the check above can tell the two apart)
    other = _readout(rope="keys" if rope == "keys_values" else "keys_values")
    other.load_state_dict(r.state_dict())
    assert not torch.allclose(other.cross_attn(q_in, tokens, pos), expected, atol=1e-4)


def test_readout_config_validation():
    with pytest.raises(ValueError, match="keys_values"):
        ReadoutConfig(rope="values")
    with pytest.raises(ValueError, match="divisible"):
        ReadoutConfig(width=30, heads=4)
    with pytest.raises(ValueError, match="text tokens"):
        _readout()(torch.randn(2, 1, 16, 4, 4), torch.randn(2, 5, 12))
