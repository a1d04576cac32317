"""Pure metric functions of the diagnostics (torch in, floats / tensors out; no simulator, no models).

Pixel convention (used by every function that takes pixel coordinates): a point is (column, row)
in continuous pixel units of an H x W image; pixel (i, j) covers [j, j+1) x [i, i+1), its centre is
(j + 0.5, i + 0.5). A feature map (C, h, w) covers the same image, so a pixel coordinate u maps to
map coordinate u * w / W, and map cell centres sit at (k + 0.5) * W / w. This is PyTorch's
`align_corners=False` convention: `grid_sample(..., align_corners=False)` at normalised
x = 2 u / W - 1 samples exactly what `F.interpolate(mode="bilinear", align_corners=False)` to the
image size holds at that pixel (borders clamp, `padding_mode="border"`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F

# ---------------------------------------------------------------------------- sampling, resizing


def _grid(points_px: torch.Tensor, image_hw: Sequence[int]) -> torch.Tensor:
    """Pixel (column, row) (..., 2) -> grid_sample's normalised (x, y) in [-1, 1] (align_corners=False)."""
    h, w = image_hw
    scale = torch.tensor([2.0 / w, 2.0 / h], dtype=points_px.dtype, device=points_px.device)
    return points_px * scale - 1.0


def sample_points(fmap: torch.Tensor, points_px, image_hw: Sequence[int]) -> torch.Tensor:
    """Bilinear features at pixel points: fmap (N, C, h, w), points (N, P, 2) -> (N, P, C).

    `image_hw` is the (H, W) of the image the points live in (the map covers the whole image).
    """
    pts = torch.as_tensor(np.asarray(points_px), dtype=torch.float32, device=fmap.device)
    if fmap.ndim != 4 or pts.ndim != 3 or pts.shape[0] != fmap.shape[0] or pts.shape[-1] != 2:
        raise ValueError(
            f"need fmap (N, C, h, w) and points (N, P, 2); got {tuple(fmap.shape)}, {tuple(pts.shape)}"
        )
    grid = _grid(pts, image_hw)[:, :, None, :]  # (N, P, 1, 2)
    out = F.grid_sample(fmap.float(), grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out[..., 0].permute(0, 2, 1)  # (N, P, C)


def pixel_centres(rows: torch.Tensor | range, width: int) -> torch.Tensor:
    """(len(rows) * width, 2) (column, row) centres of the given image rows, row-major."""
    r = torch.as_tensor(list(rows), dtype=torch.float32) + 0.5
    c = torch.arange(width, dtype=torch.float32) + 0.5
    rr, cc = torch.meshgrid(r, c, indexing="ij")
    return torch.stack([cc.reshape(-1), rr.reshape(-1)], dim=1)


def resize_map(x: torch.Tensor, size: Sequence[int] | int) -> torch.Tensor:
    """(N, C, h, w) -> (N, C, *size): bilinear, align_corners=False, antialiased when shrinking."""
    size = (size, size) if isinstance(size, int) else tuple(size)
    if tuple(x.shape[-2:]) == size:
        return x.float()
    shrink = size[0] < x.shape[-2] or size[1] < x.shape[-1]
    return F.interpolate(x.float(), size=size, mode="bilinear", align_corners=False, antialias=shrink)


def tokens(x: torch.Tensor) -> torch.Tensor:
    """(N, C, h, w) -> (N h w, C): every location of every frame is one example."""
    return x.float().permute(0, 2, 3, 1).reshape(-1, x.shape[1])


# ---------------------------------------------------------------------------- similarity


def cosine_matrix(a: torch.Tensor, b: torch.Tensor | None = None) -> torch.Tensor:
    """(n, C), (m, C) -> (n, m) cosine similarities (b defaults to a)."""
    a = F.normalize(a.float(), dim=-1, eps=1e-12)
    b = a if b is None else F.normalize(b.float(), dim=-1, eps=1e-12)
    return a @ b.T


def mean_off_diagonal(m: torch.Tensor) -> float:
    """Mean of the off-diagonal entries of a square matrix."""
    n = m.shape[0]
    if n < 2 or m.shape[1] != n:
        raise ValueError(f"need a square matrix with n >= 2; got {tuple(m.shape)}")
    return float((m.sum() - m.diagonal().sum()) / (n * n - n))


def linear_cka(x: torch.Tensor, y: torch.Tensor) -> float:
    """Linear CKA (Kornblith et al. 2019, Eq. 2 with centred features) of x (n, d1) and y (n, d2).

        CKA = ||Y^T X||_F^2 / (||X^T X||_F ||Y^T Y||_F),  columns of X, Y centred

    Invariant to orthogonal transforms and isotropic scaling of either side; 1 for x == y. Computed
    in the feature form or, when n is smaller than both widths, the equivalent Gram form.
    """
    if x.ndim != 2 or y.ndim != 2 or x.shape[0] != y.shape[0]:
        raise ValueError(f"need x (n, d1), y (n, d2) with the same n; got {tuple(x.shape)}, {tuple(y.shape)}")
    x = x.double() - x.double().mean(0, keepdim=True)
    y = y.double() - y.double().mean(0, keepdim=True)
    if x.shape[0] < min(x.shape[1], y.shape[1]):
        kx, ky = x @ x.T, y @ y.T  # (n, n) centred Gram matrices: tr(Kx Ky) = ||Y^T X||_F^2
        num, dx, dy = (kx * ky).sum(), kx.norm(), ky.norm()
    else:
        num, dx, dy = (y.T @ x).pow(2).sum(), (x.T @ x).norm(), (y.T @ y).norm()
    if dx == 0 or dy == 0:
        raise ValueError("linear CKA of a constant feature set is undefined")
    return float(num / (dx * dy))


def map_cka(a: torch.Tensor, b: torch.Tensor, grid: int | Sequence[int]) -> float:
    """Linear CKA of two maps (N, C1, h1, w1), (N, C2, h2, w2) of the same N frames on a common grid."""
    return linear_cka(tokens(resize_map(a, grid)), tokens(resize_map(b, grid)))


# ---------------------------------------------------------------------------- spatial energy


def channel_energy(x: torch.Tensor) -> torch.Tensor:
    """(N, C, h, w) -> (N, h, w): e = sum_c f_c^2 per location."""
    return x.float().pow(2).sum(1)


def spatial_entropy(energy: torch.Tensor) -> torch.Tensor:
    """(N, h, w) energy -> (N,) Shannon entropy (nats) of p = e / sum(e); at most log(h w)."""
    p = energy.flatten(1).double()
    p = p / p.sum(1, keepdim=True).clamp_min(1e-300)
    return -(p * torch.log(p.clamp_min(1e-300))).sum(1).float()


def peak_to_mean(energy: torch.Tensor) -> torch.Tensor:
    """(N, h, w) energy -> (N,) max / mean; 1 for a uniform map, h w for a single peak."""
    e = energy.flatten(1)
    return e.max(1).values / e.mean(1).clamp_min(1e-30)


def energy_cosine(ea: torch.Tensor, eb: torch.Tensor, grid: int | Sequence[int]) -> torch.Tensor:
    """(N, ha, wa), (N, hb, wb) energies -> (N,) cosine of the flattened maps on a common grid."""
    a = resize_map(ea[:, None], grid).flatten(1)
    b = resize_map(eb[:, None], grid).flatten(1)
    return F.cosine_similarity(a, b, dim=1, eps=1e-12)


def relative_change(a: torch.Tensor, b: torch.Tensor, weight: torch.Tensor | None = None) -> float:
    """||a - b|| / ||a|| over everything, or with per-location weights (N, h, w) on (N, C, h, w) maps."""
    a, b = a.float(), b.float()
    if weight is None:
        return float((a - b).norm() / a.norm().clamp_min(1e-12))
    w = weight.float()[:, None]  # (N, 1, h, w)
    num = ((a - b).pow(2) * w).sum()
    den = (a.pow(2) * w).sum()
    return float((num / den.clamp_min(1e-24)).sqrt())


# ---------------------------------------------------------------------------- correspondence


@torch.no_grad()
def nn_match(
    query: torch.Tensor, target: torch.Tensor, image_hw: Sequence[int], rows_per_chunk: int = 32
) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest-neighbour (cosine) match of P query features in a target map upsampled to the image.

    query (P, C); target (C, h, w), bilinearly upsampled (align_corners=False) to every pixel centre
    of the (H, W) image, a chunk of rows at a time. Returns the matched pixel centres (P, 2)
    (column, row) and their cosine similarity (P,). Ties go to the first pixel in row-major order.
    """
    h_img, w_img = image_hw
    q = F.normalize(query.float(), dim=-1, eps=1e-12)  # (P, C)
    best = torch.full((q.shape[0],), -2.0)
    best_idx = torch.zeros(q.shape[0], dtype=torch.long)
    fmap = target.float()[None]  # (1, C, h, w)
    for r0 in range(0, h_img, rows_per_chunk):
        rows = range(r0, min(h_img, r0 + rows_per_chunk))
        centres = pixel_centres(rows, w_img)  # (R W, 2)
        feats = sample_points(fmap, centres[None], image_hw)[0]  # (R W, C)
        sims = q @ F.normalize(feats, dim=-1, eps=1e-12).T  # (P, R W)
        val, idx = sims.max(1)
        better = val > best
        best = torch.where(better, val, best)
        best_idx = torch.where(better, idx + r0 * w_img, best_idx)
    matched = torch.stack([best_idx % w_img, best_idx // w_img], dim=1).float() + 0.5
    return matched, best


def pck(pred: np.ndarray | torch.Tensor, true: np.ndarray | torch.Tensor, thresholds=(1, 2, 4)) -> dict:
    """Percentage of correct keypoints: {"pck@t": fraction with ||pred - true|| <= t px}, plus errors."""
    err = np.linalg.norm(np.asarray(pred, dtype=np.float64) - np.asarray(true, dtype=np.float64), axis=-1)
    if err.size == 0:
        raise ValueError("PCK of zero points is undefined")
    out = {f"pck@{t:g}": float((err <= t).mean()) for t in thresholds}
    out.update(median_error_px=float(np.median(err)), mean_error_px=float(err.mean()), n_points=int(err.size))
    return out


# ---------------------------------------------------------------------------- linear probe


def ridge_predict(
    x_train: torch.Tensor, y_train: torch.Tensor, x_test: torch.Tensor, lam: float
) -> torch.Tensor:
    """Ridge with an unpenalised intercept, dual closed form: (n_test, d_y) predictions."""
    xtr, xte = x_train.double().flatten(1), x_test.double().flatten(1)
    ytr = y_train.double().reshape(len(xtr), -1)
    mx, my = xtr.mean(0, keepdim=True), ytr.mean(0, keepdim=True)
    xc = xtr - mx
    dual = torch.linalg.solve(xc @ xc.T + lam * torch.eye(len(xtr), dtype=xc.dtype), ytr - my)
    return (xte - mx) @ (xc.T @ dual) + my


def ridge_probe(
    x_train: torch.Tensor,
    y_train: torch.Tensor,
    x_test: torch.Tensor,
    y_test: torch.Tensor,
    alphas: Sequence[float] = tuple(10.0**k for k in range(-6, 5)),
) -> dict:
    """Closed-form ridge regression y ~ x, ridge strength chosen by exact leave-one-out on the training set.

    Dual form (n x n kernel K = Xc Xc^T, eigendecomposed once): for lambda = alpha * tr(K) / n,
    coef = Xc^T (K + lambda I)^-1 Yc with a fitted intercept (the training means); exact LOO residuals
    (y - y_hat) / (1 - h_ii), h_ii = 1/n + diag(K (K + lambda I)^-1) (the intercept's leverage included).
    Returns the held-out mean Euclidean error, the same for predicting the training mean ("chance"),
    the chosen alpha and the held-out R^2 (pooled over output dims).
    """
    xtr, xte = x_train.double().flatten(1), x_test.double().flatten(1)
    ytr, yte = y_train.double().reshape(len(xtr), -1), y_test.double().reshape(len(xte), -1)
    if len(xtr) < 3:
        raise ValueError(f"ridge probe needs >= 3 training samples; got {len(xtr)}")
    mx, my = xtr.mean(0, keepdim=True), ytr.mean(0, keepdim=True)
    xc, yc = xtr - mx, ytr - my
    k = xc @ xc.T  # (n, n)
    evals, evecs = torch.linalg.eigh(k)
    evals = evals.clamp_min(0)
    scale = float(evals.sum()) / len(xtr) or 1.0
    uty = evecs.T @ yc  # (n, d_y)
    best = None
    for alpha in alphas:
        lam = alpha * scale
        shrink = evals / (evals + lam)  # eigenvalues of H
        fitted = evecs @ (shrink[:, None] * uty)  # H y
        h_diag = (evecs.pow(2) * shrink).sum(1) + 1.0 / len(xtr)  # + the fitted intercept's leverage
        loo = (yc - fitted) / (1 - h_diag).clamp_min(1e-12)[:, None]
        loo_err = float(loo.norm(dim=1).mean())
        if best is None or loo_err < best[0]:
            best = (loo_err, alpha, lam)
    loo_err, alpha, lam = best
    dual = evecs @ ((1.0 / (evals + lam))[:, None] * uty)  # (K + lam I)^-1 Yc
    pred = (xte - mx) @ (xc.T @ dual) + my  # (n_test, d_y)
    err = (pred - yte).norm(dim=1)
    chance = (yte - my).norm(dim=1)
    ss_res, ss_tot = float((pred - yte).pow(2).sum()), float((yte - yte.mean(0)).pow(2).sum())
    return {
        "error": float(err.mean()),
        "chance_error": float(chance.mean()),
        "r2": 1.0 - ss_res / ss_tot if ss_tot > 0 else float("nan"),
        "alpha": float(alpha),
        "lambda": float(lam),
        "loo_error": loo_err,
        "n_train": len(xtr),
        "n_test": len(xte),
    }
