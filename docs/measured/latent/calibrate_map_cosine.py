"""The scale for the distilled latent encoder's map cosine: the same cosine between two different frames'
VAE latents, and for isotropic noise of the tiny encoder's energy (8.4 %). Run from the repository root:

    python docs/measured/latent/calibrate_map_cosine.py      # needs the grid's teacher and latent jobs
"""

import torch
from safetensors.torch import load_file

from robot_dift.backbone.sd import load_sd_components
from robot_dift.backbone.text import CachedTextEncoder
from robot_dift.latent.distill import map_cosines

torch.set_num_threads(1)
z = load_file("runs/grid/standins/latent-796514b4/targets.safetensors")["z0"]
print(z.shape)
c = load_sd_components("runs/grid/standins/teacher-39b4d738")
g = torch.Generator().manual_seed(0)
idx = torch.randperm(len(z), generator=g)[:64]
za = z[idx]
zb = z[torch.randperm(len(z), generator=g)[:64]]
text = CachedTextEncoder(c.tokenizer, c.text_encoder)(["push the button"] * 64)
maps = ("us3", "us6", "us8")
print("different frames:", map_cosines(c.unet, text, za, zb, maps))
noise = torch.randn(za.shape, generator=g) * za.std() * 0.084
print("VAE + 8.4% noise:", map_cosines(c.unet, text, za + noise, za, maps))
