"""Fast latent encoders: distil a TAESD-style encoder from a latent-diffusion model's VAE."""
