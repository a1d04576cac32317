"""DINO's multi-crop augmentation (Caron et al. 2021, Sec. 3.1 and appendix), on batched tensors.

No torchvision (it does not load beside this machine's torch build, docs/facts.md section 8): every
operation is written here on (B, 3, H, W) float tensors in [0, 1], with per-sample parameters
keyed by (seed, step, sample, view) (`teacher.phase.keyed_uniform`), so a batch's crops are a
pure function of its key. The views, as DINO's `DataAugmentationDINO`:

    global 1   random resized crop (scale `global_scale`) -> flip + colour jitter + grayscale -> blur (p 1.0)
    global 2   the same, blur p 0.1, then solarize (p 0.2)
    local i    random resized crop (scale `local_scale`) at `local_size` -> flip + jitter + grayscale -> blur (p 0.5)

Differences from torchvision's transforms, all for batching: the crop's side is clamped to the
image instead of re-drawn (RandomResizedCrop's 10 retries), resampling is bilinear (DINO: bicubic),
and colour jitter applies brightness, contrast, saturation, hue in this fixed order (torchvision
shuffles the order per call). Blur sigma is DINO's (0.1, 2.0) px at its crop sides (224 / 96 px),
scaled to ours.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from robot_dift.config import Config, set_frozen
from robot_dift.teacher.phase import keyed_uniform

DINO_GLOBAL_SIDE, DINO_LOCAL_SIDE = 224, 96  # the crop sides DINO's blur sigmas refer to
N_PARAMS = 16  # uniforms drawn per sample and view
_GRAY = (0.299, 0.587, 0.114)  # ITU-R 601-2 luma, as PIL / torchvision


@dataclass(frozen=True)
class MultiCropConfig(Config):
    global_size: int = 64
    local_size: int = 32
    n_local: int = 6
    global_scale: tuple[float, float] = (0.4, 1.0)  # fraction of the image area
    local_scale: tuple[float, float] = (0.05, 0.4)
    ratio: tuple[float, float] = (3 / 4, 4 / 3)  # aspect ratio range of the crops
    flip_p: float = 0.5
    jitter_p: float = 0.8
    brightness: float = 0.4
    contrast: float = 0.4
    saturation: float = 0.2
    hue: float = 0.1
    gray_p: float = 0.2
    blur_p: tuple[float, float, float] = (1.0, 0.1, 0.5)  # global 1, global 2, local
    blur_sigma: tuple[float, float] = (0.1, 2.0)  # px at DINO's sides (224 global, 96 local)
    solarize_p: float = 0.2  # global 2 only

    def __post_init__(self):
        for name in ("global_scale", "local_scale", "ratio", "blur_p", "blur_sigma"):
            set_frozen(self, name, tuple(float(v) for v in getattr(self, name)))
        if self.global_size < 8 or self.local_size < 8:
            raise ValueError(f"crop sides must be >= 8 px, got {self.global_size=}, {self.local_size=}")
        if self.n_local < 0:
            raise ValueError(f"n_local must be >= 0, got {self.n_local=}")
        for name in ("global_scale", "local_scale"):
            lo, hi = getattr(self, name)
            if not 0 < lo <= hi <= 1:
                raise ValueError(f"{name}={getattr(self, name)} must satisfy 0 < low <= high <= 1")
        if not 0 < self.ratio[0] <= self.ratio[1]:
            raise ValueError(f"ratio={self.ratio} must satisfy 0 < low <= high")
        probs = (self.flip_p, self.jitter_p, self.gray_p, self.solarize_p, *self.blur_p)
        if not all(0 <= p <= 1 for p in probs):
            raise ValueError(f"probabilities must lie in [0, 1], got {probs}")

    @property
    def n_views(self) -> int:
        return 2 + self.n_local

    def view_size(self, view: int) -> int:
        return self.global_size if view < 2 else self.local_size


def resized_crop_grid(
    params: torch.Tensor, flip: torch.Tensor, scale: Sequence[float], ratio: Sequence[float], size: int
) -> torch.Tensor:
    """Sampling grids (B, size, size, 2) of random resized crops, mirrored where `flip` (B,) is True.

    params (B, 4) uniforms: area fraction, log aspect ratio, left, top. A crop of area a and ratio r
    has width sqrt(a r) and height sqrt(a / r) (fractions of the image, clamped to 1)."""
    area = scale[0] + (scale[1] - scale[0]) * params[:, 0]
    log_r = math.log(ratio[0]) + (math.log(ratio[1]) - math.log(ratio[0])) * params[:, 1]
    w = (area * log_r.exp()).sqrt().clamp(max=1.0)  # (B,) fraction of the width
    h = (area / log_r.exp()).sqrt().clamp(max=1.0)
    left, top = (1 - w) * params[:, 2], (1 - h) * params[:, 3]
    theta = torch.zeros(len(params), 2, 3)
    theta[:, 0, 0] = torch.where(flip, -w, w)  # x_in = (2 left + w - 1) + w u, u in [-1, 1] (flipped: -u)
    theta[:, 0, 2] = 2 * left + w - 1
    theta[:, 1, 1], theta[:, 1, 2] = h, 2 * top + h - 1
    return F.affine_grid(theta, [len(params), 3, size, size], align_corners=False)


def grayscale(x: torch.Tensor) -> torch.Tensor:
    """(B, 3, H, W) -> (B, 1, H, W) luma."""
    w = torch.tensor(_GRAY, dtype=x.dtype, device=x.device).view(1, 3, 1, 1)
    return (x * w).sum(1, keepdim=True)


def rgb_to_hsv(x: torch.Tensor) -> torch.Tensor:
    """(B, 3, H, W) RGB in [0, 1] -> HSV in [0, 1] (hue as a fraction of the circle)."""
    r, g, b = x.unbind(1)
    maxc, _ = x.max(1)
    minc, _ = x.min(1)
    delta = maxc - minc
    s = torch.where(maxc > 0, delta / maxc.clamp(min=1e-12), torch.zeros_like(maxc))
    d = delta.clamp(min=1e-12)
    rc, gc, bc = (maxc - r) / d, (maxc - g) / d, (maxc - b) / d
    h = torch.where(maxc == r, bc - gc, torch.where(maxc == g, 2.0 + rc - bc, 4.0 + gc - rc))
    h = torch.where(delta > 0, (h / 6.0) % 1.0, torch.zeros_like(h))
    return torch.stack([h, s, maxc], 1)


def hsv_to_rgb(x: torch.Tensor) -> torch.Tensor:
    """Inverse of `rgb_to_hsv`."""
    h, s, v = x.unbind(1)
    i = torch.floor(h * 6.0)
    f = h * 6.0 - i
    i = i.long() % 6
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    table = torch.stack(
        [torch.stack(c, 1) for c in ((v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q))], 0
    )  # (6, B, 3, H, W)
    return table.gather(0, i[None, :, None].expand(1, -1, 3, -1, -1)).squeeze(0)


def color_jitter(x: torch.Tensor, params: torch.Tensor, config: MultiCropConfig) -> torch.Tensor:
    """Brightness, contrast, saturation (factors in [1 - a, 1 + a]) and hue (shift in [-h, h]);
    params (B, 4) uniforms."""
    f = lambda u, a: (1 - a + 2 * a * u).view(-1, 1, 1, 1)  # noqa: E731
    x = (x * f(params[:, 0], config.brightness)).clamp(0, 1)
    mean = grayscale(x).mean((1, 2, 3), keepdim=True)  # (B, 1, 1, 1)
    x = ((x - mean) * f(params[:, 1], config.contrast) + mean).clamp(0, 1)
    gray = grayscale(x)
    x = ((x - gray) * f(params[:, 2], config.saturation) + gray).clamp(0, 1)
    hsv = rgb_to_hsv(x)
    shift = (2 * params[:, 3] - 1).view(-1, 1, 1) * config.hue
    hsv = torch.stack([(hsv[:, 0] + shift) % 1.0, hsv[:, 1], hsv[:, 2]], 1)
    return hsv_to_rgb(hsv).clamp(0, 1)


def gaussian_blur(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """Separable Gaussian blur with a per-sample sigma (B,) in px (0: unchanged), reflect padding."""
    b, c, h, w = x.shape
    radius = max(1, math.ceil(3 * float(sigma.max())))
    offsets = torch.arange(-radius, radius + 1, dtype=x.dtype, device=x.device)  # (k,)
    s = sigma.to(x.dtype).clamp(min=1e-6).view(-1, 1)
    kernel = torch.exp(-0.5 * (offsets / s) ** 2)
    kernel = torch.where(sigma.view(-1, 1) > 0, kernel, (offsets == 0).to(x.dtype).expand_as(kernel))
    kernel = (kernel / kernel.sum(1, keepdim=True)).repeat_interleave(c, 0)  # (B C, k)
    y = F.pad(x.reshape(1, b * c, h, w), (radius, radius, radius, radius), mode="reflect")
    y = F.conv2d(y, kernel.view(b * c, 1, 1, -1), groups=b * c)
    y = F.conv2d(y, kernel.view(b * c, 1, -1, 1), groups=b * c)
    return y.view(b, c, h, w)


def augment_view(x: torch.Tensor, params: torch.Tensor, view: int, config: MultiCropConfig) -> torch.Tensor:
    """One view of a batch: (B, 3, H, W) [0, 1] and params (B, N_PARAMS) uniforms -> (B, 3, s, s) [0, 1]."""
    is_global = view < 2
    size = config.view_size(view)
    scale = config.global_scale if is_global else config.local_scale
    grid = resized_crop_grid(params[:, :4], params[:, 4] < config.flip_p, scale, config.ratio, size)
    y = F.grid_sample(x, grid.to(x.device), mode="bilinear", padding_mode="border", align_corners=False)
    p = params.to(x.device)
    jittered = color_jitter(y, p[:, 5:9], config)
    y = torch.where((p[:, 9] < config.jitter_p).view(-1, 1, 1, 1), jittered, y)
    y = torch.where((p[:, 10] < config.gray_p).view(-1, 1, 1, 1), grayscale(y).expand_as(y), y)
    blur_p = config.blur_p[min(view, 2)]
    side = DINO_GLOBAL_SIDE if is_global else DINO_LOCAL_SIDE
    lo, hi = config.blur_sigma
    sigma = (lo + (hi - lo) * p[:, 11]) * size / side
    y = gaussian_blur(y, torch.where(p[:, 12] < blur_p, sigma, torch.zeros_like(sigma)))
    if view == 1:
        y = torch.where((p[:, 13] < config.solarize_p).view(-1, 1, 1, 1), torch.where(y >= 0.5, 1 - y, y), y)
    return y.clamp(0, 1)


def multi_crop(
    images: torch.Tensor, config: MultiCropConfig, seed: int, step: int, ids: Sequence[int]
) -> list[torch.Tensor]:
    """DINO's views of a batch: images (B, 3, H, W) float [0, 1] -> [global 1, global 2, local 1..n],
    (B, 3, global_size, global_size) and (B, 3, local_size, local_size), keyed by (seed, step, ids[b], view)."""
    if images.ndim != 4 or images.shape[1] != 3 or not images.is_floating_point():
        raise ValueError(
            f"images must be float (B, 3, H, W) in [0, 1]; got {images.dtype} {tuple(images.shape)}"
        )
    if len(ids) != len(images):
        raise ValueError(f"got {len(ids)} sample ids for {len(images)} images")
    return [
        augment_view(images, keyed_uniform(seed, step, ids, (N_PARAMS,), stream=view), view, config)
        for view in range(config.n_views)
    ]
