import torch, numpy as np
from safetensors.torch import load_file
from robot_dift.backbone.sd import load_sd_components
from robot_dift.latent.distill import map_cosines
from robot_dift.backbone.text import CachedTextEncoder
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
