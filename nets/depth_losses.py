"""Depth losses: the seed's reverse Huber (berHu), and optional scale-invariant, smoothness,
confidence and photometric terms.

berHu (seed 004, eq. 5) on the residual x = prediction - truth over the valid pixels of the batch:
``L(x) = |x|`` if ``|x| <= c`` else ``(x^2 + c^2) / (2 c)``, with ``c = max_i |x_i| / 5`` recomputed
at every step from the current batch and treated as a constant (the seed computes c first, then
the loss). The loss is the mean of L over valid pixels.

All functions take tensors (B, 1, H, W) float (metres) and a boolean ``mask`` (B, 1, H, W) of the
pixels with ground truth; they return a scalar tensor (0 when the mask is empty, keeping the graph).
"""

from __future__ import annotations

import torch
import torch.nn.functional as nnf

BERHU_FRACTION = 0.2
"""c = BERHU_FRACTION * max |x| (the seed's 1/5)."""


def _empty(pred: torch.Tensor) -> torch.Tensor:
    return pred.sum() * 0.0


def berhu_threshold(residual: torch.Tensor) -> torch.Tensor:
    """c = max |x| / 5 of the residuals (any shape), detached; a scalar tensor."""
    return (BERHU_FRACTION * residual.detach().abs().max()).clamp_min(1e-12)


def berhu(x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Reverse Huber of each residual ``x`` (any shape) at threshold ``c`` (a scalar tensor)."""
    ax = x.abs()
    return torch.where(ax <= c, ax, (x * x + c * c) / (2.0 * c))


def berhu_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean reverse Huber of ``pred - target`` over ``mask`` with c from this batch (module docstring)."""
    if not bool(mask.any()):
        return _empty(pred)
    x = (pred - target)[mask]
    return berhu(x, berhu_threshold(x)).mean()


def scale_invariant_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor, lam: float = 0.5) -> torch.Tensor:
    """Eigen et al.'s scale-invariant log loss, per image then averaged:
    ``mean(d^2) - lam * mean(d)^2`` with ``d = log pred - log target`` on the image's valid pixels."""
    losses = []
    for p, t, m in zip(pred, target, mask):
        if bool(m.any()):
            d = torch.log(p[m]) - torch.log(t[m])
            losses.append((d * d).mean() - lam * d.mean() ** 2)
    return torch.stack(losses).mean() if losses else _empty(pred)


def smoothness_loss(depth: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Edge-aware smoothness of mean-normalised inverse depth (Monodepth2):
    ``mean |d_x disp*| exp(-|d_x I|) + mean |d_y disp*| exp(-|d_y I|)``.

    depth: (B, 1, H, W) metres. image: (B, C, H, W) any normalisation (only its gradients matter).
    """
    disp = 1.0 / depth
    disp = disp / disp.mean(dim=(2, 3), keepdim=True).clamp_min(1e-7)
    gx = (disp[..., :, 1:] - disp[..., :, :-1]).abs()
    gy = (disp[..., 1:, :] - disp[..., :-1, :]).abs()
    ix = (image[..., :, 1:] - image[..., :, :-1]).abs().mean(1, keepdim=True)
    iy = (image[..., 1:, :] - image[..., :-1, :]).abs().mean(1, keepdim=True)
    return (gx * torch.exp(-ix)).mean() + (gy * torch.exp(-iy)).mean()


def confidence_nll(pred: torch.Tensor, target: torch.Tensor, log_sigma: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Laplace negative log-likelihood of the relative error: ``mean |x| / (target sigma) + log sigma``.

    Trains the confidence channel: sigma = exp(log_sigma) is the predicted relative uncertainty.
    The depth itself is detached, so this term only shapes the confidence.
    """
    if not bool(mask.any()):
        return _empty(log_sigma)
    return confidence_terms(pred, target, log_sigma, mask).mean()


def confidence_terms(pred: torch.Tensor, target: torch.Tensor, log_sigma: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The per-pixel terms of ``confidence_nll`` over ``mask``: (M,) for the M valid pixels."""
    rel = ((pred.detach() - target).abs() / target)[mask]
    ls = log_sigma[mask]
    return rel * torch.exp(-ls) + ls


def ssim_distance(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(1 - SSIM) / 2 over 3x3 windows (reflection padded), per pixel. x, y: (B, C, H, W) in [0, 1]."""
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    x, y = nnf.pad(x, (1, 1, 1, 1), mode="reflect"), nnf.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = nnf.avg_pool2d(x, 3, 1), nnf.avg_pool2d(y, 3, 1)
    sxx = nnf.avg_pool2d(x * x, 3, 1) - mu_x ** 2
    syy = nnf.avg_pool2d(y * y, 3, 1) - mu_y ** 2
    sxy = nnf.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    ssim = ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x ** 2 + mu_y ** 2 + c1) * (sxx + syy + c2))
    return ((1 - ssim) / 2).clamp(0, 1)


def photometric_error(x: torch.Tensor, y: torch.Tensor, alpha: float = 0.85) -> torch.Tensor:
    """Monodepth2's ``alpha (1 - SSIM) / 2 + (1 - alpha) |x - y|``, channel-mean: (B, 1, H, W)."""
    return alpha * ssim_distance(x, y).mean(1, keepdim=True) + (1 - alpha) * (x - y).abs().mean(1, keepdim=True)


def warp_image(source: torch.Tensor, depth: torch.Tensor, K: torch.Tensor, T_src_tgt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample ``source`` at the projections of the target pixels lifted with ``depth``.

    source: (B, C, H, W). depth: (B, 1, H, W) metres, target camera. K: (B, 3, 3) pixels (of this
    H, W). T_src_tgt: (B, 4, 4) maps target-camera points into the source camera.
    Returns the warped image (B, C, H, W) and a validity mask (B, 1, H, W) bool (in front, inside).
    """
    b, _, h, w = depth.shape
    v, u = torch.meshgrid(torch.arange(h, dtype=depth.dtype), torch.arange(w, dtype=depth.dtype), indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)]).reshape(1, 3, -1)  # (1, 3, HW)
    rays = torch.linalg.inv(K) @ pix  # (B, 3, HW)
    pts = rays * depth.reshape(b, 1, -1)
    pts = T_src_tgt[:, :3, :3] @ pts + T_src_tgt[:, :3, 3:]
    z = pts[:, 2:3]
    uv = (K @ pts)[:, :2] / z.clamp_min(1e-6)
    gx = 2.0 * uv[:, 0] / (w - 1) - 1.0
    gy = 2.0 * uv[:, 1] / (h - 1) - 1.0
    grid = torch.stack([gx, gy], dim=-1).reshape(b, h, w, 2)
    warped = nnf.grid_sample(source, grid, mode="bilinear", padding_mode="border", align_corners=True)
    valid = (z.reshape(b, 1, h, w) > 1e-3) & (grid.abs() <= 1).all(-1, keepdim=True).permute(0, 3, 1, 2)
    return warped, valid


def photometric_loss(target: torch.Tensor, sources: list[torch.Tensor], depth: torch.Tensor, K: torch.Tensor,
                     T_src_tgt: list[torch.Tensor]) -> torch.Tensor:
    """Per-pixel minimum reprojection error over the sources with Monodepth2's auto-mask.

    target, sources[i]: (B, C, H, W) in [0, 1]. depth: (B, 1, H, W) metres of the target.
    K: (B, 3, 3). T_src_tgt[i]: (B, 4, 4) known relative poses (here: ground truth, so the
    photometric term is metric). Pixels where an unwarped source already matches better
    (static scene parts moving with the camera, textureless sky) are ignored.
    """
    errs, ident, valids = [], [], []
    for src, T in zip(sources, T_src_tgt):
        warped, valid = warp_image(src, depth, K, T)
        errs.append(torch.where(valid, photometric_error(warped, target), torch.full_like(depth, 1e3)))
        ident.append(photometric_error(src, target) + 1e-5 * torch.randn_like(depth).abs())
        valids.append(valid)
    err = torch.cat(errs, 1).min(1, keepdim=True).values
    best_ident = torch.cat(ident, 1).min(1, keepdim=True).values
    keep = (err < best_ident) & torch.cat(valids, 1).any(1, keepdim=True)
    return err[keep].mean() if bool(keep.any()) else _empty(depth)
