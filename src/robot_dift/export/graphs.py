"""The deployed policy as traceable modules: what `export.onnx` hands to torch's ONNX exporter.

    LatentGraph      images (N, 3, S, S) float [0, 1]              -> z0 (N, c, S/f, S/f)
    BackboneGraph    z0 (M, V, c, h, w), caption embeddings (M, L, D),
                     readout text tokens (M, N_l, C_l)             -> e (M, E)   Student to us8 -> S2-FPN -> readout
    DenoiserGraph    x_k (B, H, Da), k (B,) int64, cond (B, G)     -> eps (B, H, Da)   the 1D U-Net
    SamplerGraph     x_K (B, H, Da) noise, cond (B, G)             -> x_0 (B, H, Da)   DDIM, every step unrolled

The text encoders are not in the graphs: they run once per instruction, their embeddings are
inputs (cached by the caller). The U-Net forward is written out here down to the deepest map the
readout reads (`truncated_unet_maps`): the torch path's early stop is a forward hook that raises
(`backbone.unet_maps`), which tracing exporters cannot follow. It computes exactly what diffusers'
`UNet2DConditionModel.forward` computes up to that map (tests compare it with the hook path), for
U-Nets without class / added embeddings (SD2.1, the tiny teacher).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from diffusers import DDIMScheduler, UNet2DConditionModel
from einops import rearrange
from torch import nn

from robot_dift.backbone.latents import TinyLatentEncoder
from robot_dift.backbone.unet_maps import unet_tap_modules, validate_map_names


def truncated_unet_maps(
    unet: UNet2DConditionModel,
    sample: torch.Tensor,
    timestep: torch.Tensor,
    context: torch.Tensor,
    maps: Sequence[str],
) -> dict[str, torch.Tensor]:
    """sample (N, c, h, w), timestep (N,), context (N, L, D) -> {map: (N, C, H, W)}, nothing computed
    below the deepest requested map (diffusers' forward, written out for SD2.1-style U-Nets)."""
    maps = validate_map_names(maps)
    if any(
        getattr(unet, name, None) is not None
        for name in ("class_embedding", "add_embedding", "encoder_hid_proj")
    ):
        raise ValueError(
            "truncated_unet_maps supports U-Nets without class / added / hidden-projection embeddings"
        )
    taps = unet_tap_modules(unet)
    order = list(taps)
    deepest = max(maps, key=order.index)
    wanted = {id(taps[m]): m for m in maps}
    out: dict[str, torch.Tensor] = {}

    def tap(module: nn.Module, h: torch.Tensor) -> bool:
        """Record h if `module` is a requested tap; True once the deepest map is in."""
        name = wanted.get(id(module))
        if name is not None:
            out[name] = h
        return name == deepest

    emb = unet.time_embedding(unet.get_time_embed(sample=sample, timestep=timestep), None)  # (N, T)
    if unet.time_embed_act is not None:
        emb = unet.time_embed_act(emb)
    h = unet.conv_in(sample)
    skips: tuple[torch.Tensor, ...] = (h,)
    for block in unet.down_blocks:
        if getattr(block, "has_cross_attention", False):
            h, res = block(hidden_states=h, temb=emb, encoder_hidden_states=context)
        else:
            h, res = block(hidden_states=h, temb=emb)
        skips += res
    h = unet.mid_block(h, emb, encoder_hidden_states=context)
    if tap(unet.mid_block, h):
        return {m: out[m] for m in maps}
    for block in unet.up_blocks:
        res = skips[-len(block.resnets) :]
        skips = skips[: -len(block.resnets)]
        attentions = getattr(block, "attentions", None)
        for k, resnet in enumerate(block.resnets):  # CrossAttnUpBlock2D / UpBlock2D, layer by layer
            h = resnet(torch.cat([h, res[-1]], dim=1), emb)
            res = res[:-1]
            if tap(resnet, h):
                return {m: out[m] for m in maps}
            if attentions:
                h = attentions[k](h, encoder_hidden_states=context, return_dict=False)[0]
                if tap(attentions[k], h):
                    return {m: out[m] for m in maps}
        for upsampler in block.upsamplers or ():
            h = upsampler(h)
            if tap(upsampler, h):
                return {m: out[m] for m in maps}
    raise RuntimeError(f"map {deepest} was not reached")  # unreachable for the tap table's names


class LatentGraph(nn.Module):
    """images [0, 1] -> z0, for the VAE (posterior mode x scaling factor) or the tiny encoder."""

    def __init__(self, latents: nn.Module):
        super().__init__()
        self.latents = latents

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images * 2.0 - 1.0  # (N, 3, S, S) in [-1, 1]
        if isinstance(self.latents, TinyLatentEncoder):
            return self.latents.vae.encoder(x) * self.latents.scaling_factor
        vae = self.latents.vae
        moments = vae.quant_conv(vae.encoder(x)) if vae.quant_conv is not None else vae.encoder(x)
        mean = moments[:, : moments.shape[1] // 2]  # the posterior mode of DiagonalGaussianDistribution
        return mean * self.latents.scaling_factor


class BackboneGraph(nn.Module):
    """The policy's per-frame embedding from latents and cached text: Student -> S2-FPN -> readout."""

    def __init__(self, policy: nn.Module):
        super().__init__()
        self.unet, timestep = policy.encoder.deployed_unet()
        self.fpn, self.readout = policy.fpn, policy.readout
        self.maps = tuple(policy.read_maps)
        self.views = len(policy.camera_names)
        self.register_buffer("timestep", timestep.detach().float().reshape(1).clone())

    def forward(self, z0: torch.Tensor, text_emb: torch.Tensor, text_tokens: torch.Tensor) -> torch.Tensor:
        m, v = z0.shape[0], self.views
        z = z0.flatten(0, 1)  # (M V, c, h, w)
        ctx = text_emb.repeat_interleave(v, dim=0).to(z.dtype)  # (M V, L, D): each view its frame's caption
        t = self.timestep.expand(z.shape[0])  # (M V,)
        maps = truncated_unet_maps(self.unet, z, t, ctx, self.maps)
        fused = rearrange(self.fpn(maps), "(m v) c h w -> m v c h w", m=m, v=v)  # M_v
        return self.readout(fused, text_tokens.to(fused.dtype)).float()  # (M, E)


class DenoiserGraph(nn.Module):
    """One evaluation of the action head's 1D U-Net: the epsilon prediction."""

    def __init__(self, head: nn.Module):
        super().__init__()
        self.unet = head.unet

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.unet(sample, timestep, cond)


class SamplerGraph(nn.Module):
    """DDIM (eta = 0) from the initial noise x_K to x_0, its `num_inference_steps` steps unrolled
    (the timesteps are constants of the graph): the head's `sample` with the noise as an input."""

    def __init__(self, head: nn.Module, num_inference_steps: int | None = None):
        super().__init__()
        self.unet = head.unet
        self.scheduler = DDIMScheduler.from_config(head.scheduler.config)
        self.scheduler.set_timesteps(num_inference_steps or head.config.num_inference_steps)
        self.timesteps = [int(t) for t in self.scheduler.timesteps]

    def forward(self, noise: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        x = noise
        for t in self.timesteps:
            k = torch.full((x.shape[0],), t, dtype=torch.int64, device=x.device)
            eps = self.unet(x, k, cond)
            x = self.scheduler.step(eps, t, x).prev_sample
        return x
