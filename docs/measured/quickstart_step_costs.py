"""Per-step CPU seconds of the tiny teacher's kernels (one torch thread, fp32): the quickstart's calibration.

Run: nice -n 10 .venv/bin/python docs/measured/quickstart_step_costs.py > docs/measured/quickstart_step_costs.txt
CPU seconds (time.process_time), not wall: on a machine under load they estimate what one step costs a
lane that has its core to itself. The models are the quickstart's (build_tiny_components at 64 px, the
16x16 latent); the VAE step is the teacher's loss (reconstruction MSE + 1e-6 KL) on batch 8, the U-Net
step its denoising loss on batch 64.
"""

import os
import time

import torch

from robot_dift.backbone.sd import build_tiny_components
from robot_dift.teacher.diffusion import denoising_loss


def main() -> None:
    torch.set_num_threads(1)
    c = build_tiny_components(0, unet_config={"sample_size": 16}, vae_config={"sample_size": 64})
    vae, unet, sched = c.vae, c.unet, c.scheduler
    x = torch.rand(64, 3, 64, 64) * 2 - 1
    t = time.process_time()
    with torch.no_grad():
        vae.encode(x).latent_dist.mode()
    print("vae_encode_per_frame_cpu_s", (time.process_time() - t) / 64, flush=True)
    opt = torch.optim.AdamW(vae.parameters(), 1e-3)
    for _ in range(3):
        t = time.process_time()
        xb = x[:8]
        post = vae.encode(xb).latent_dist
        rec = vae.decode(post.sample()).sample
        loss = ((rec - xb) ** 2).mean() + 1e-6 * post.kl().mean()
        loss.backward()
        opt.step()
        opt.zero_grad()
        print("vae_step_b8_cpu_s", time.process_time() - t, flush=True)
    cond = torch.randn(64, 77, unet.config.cross_attention_dim)
    opt = torch.optim.AdamW(unet.parameters(), 1e-3)
    z0 = torch.randn(64, 4, 16, 16)
    for _ in range(3):
        t = time.process_time()
        noise, tt = torch.randn_like(z0), torch.randint(0, 1000, (64,))
        loss = denoising_loss(unet, sched, z0, noise, tt, cond)
        loss.backward()
        opt.step()
        opt.zero_grad()
        print("unet_step_b64_cpu_s", time.process_time() - t, flush=True)
    with torch.no_grad():
        t = time.process_time()
        unet(z0[:16], torch.full((16,), 261), cond[:16])
        print("unet_fwd_per_latent_cpu_s", (time.process_time() - t) / 16, flush=True)
    print("load", os.getloadavg())


if __name__ == "__main__":
    main()
