"""Evaluation of relightable training under the lights A and the held-out lights B (PSNR / SSIM against
the ground truth, with V from the head, the march or none), and train_relightable: train, distill the
head, evaluate, end to end."""
from __future__ import annotations

import time
from dataclasses import asdict

import torch

from ..metrics import psnr, ssim
from ..rays import camera_rays
from ..types import Surface
from ..visibility import evaluate_head, sample_directions
from .distill import distill_head, into_hemisphere
from .shading import camera_surface, shade
from .shadows import head_visibility, march_visibility
from .train import RelightTrainConfig, RelightTrainer


@torch.no_grad()
def view_surfaces(trainer: RelightTrainer, cameras) -> list[Surface]:
    """The learned expected surface (A, alpha, x, n) of every view of a Cameras set (eval step)."""
    out = []
    for k in range(len(cameras)):
        o, d = camera_rays(cameras.c2w[k].to(trainer.device).float(), cameras.intrinsics[k].to(trainer.device).float(),
                           cameras.width, cameras.height)
        out.append(camera_surface(trainer.model, o, d, trainer.aabb, trainer.eval_step, trainer.normal_h,
                                  trainer.estimator))
    return out


def _no_shadow(x, w, t_max=None):
    return torch.ones(x.shape[0], device=x.device, dtype=x.dtype), torch.zeros(x.shape[0], device=x.device,
                                                                               dtype=x.dtype)


@torch.no_grad()
def evaluate_relit(trainer: RelightTrainer, visibilities: dict, surfaces: dict | None = None,
                   groups=None, keep_images: bool = False) -> dict:
    """Relight the learned scene and compare with the ground truth.

    visibilities: {name: (x, w, t_max) -> (V, D)} (e.g. head, march, none); surfaces: {split: [Surface]}
    (computed here when missing); groups: (split, "a" | "b") pairs, default all the scene has.
    Returns {f"{split}_{group}": {name: {"psnr", "ssim", "per_light"}}}:
    means over every (view, light) pair, per_light the PSNR mean of each light; with keep_images also
    "images" {key: {name: [L, N, H, W, 3]}}.
    """
    scene = trainer.scene
    if groups is None:  # every ground-truth group the scene has
        groups = [tuple(k.split("_")) for k in ("train_a", "train_b", "test_a", "test_b") if k in scene.images]
    surfaces = dict(surfaces or {})
    res, images = {}, {}
    for split, group in groups:
        cams = scene.cameras(split)
        if split not in surfaces:
            surfaces[split] = view_surfaces(trainer, cams)
        gt = scene.images[f"{split}_{group}"].to(trainer.device).float()
        key = f"{split}_{group}"
        res[key], images[key] = {}, {}
        for name, vis in visibilities.items():
            p_all, s_all, per_light, imgs = [], [], [], []
            for li, light in enumerate(scene.lights(group)):
                light = light.to(trainer.device)
                ps, row = [], []
                for k, surf in enumerate(surfaces[split]):
                    rgb = shade(surf, light, vis, trainer.bias, trainer.ambient, trainer.background)
                    img = rgb.reshape(cams.height, cams.width, 3).clamp(0.0, 1.0)
                    ps.append(float(psnr(img, gt[li, k])))
                    s_all.append(float(ssim(img, gt[li, k])))
                    if keep_images:
                        row.append(img.cpu())
                p_all += ps
                per_light.append(sum(ps) / len(ps))
                if keep_images:
                    imgs.append(torch.stack(row))
            res[key][name] = {"psnr": sum(p_all) / len(p_all), "ssim": sum(s_all) / len(s_all),
                              "per_light": per_light}
            if keep_images:
                images[key][name] = torch.stack(imgs)
    if keep_images:
        res["images"] = images
    return res


@torch.no_grad()
def albedo_psnr(trainer: RelightTrainer, surfaces: list[Surface], split: str) -> float:
    """PSNR of the learned albedo over white (A + 1 - alpha) against the ground truth's, mean over views."""
    scene = trainer.scene
    cams = scene.cameras(split)
    gt_a = scene.albedo[split].to(trainer.device).float()
    gt_o = scene.opacity[split].to(trainer.device).float()
    out = []
    for k, s in enumerate(surfaces):
        pred = (s.albedo + (1.0 - s.opacity)[:, None]).reshape(cams.height, cams.width, 3)
        out.append(float(psnr(pred, gt_a[k] + (1.0 - gt_o[k])[..., None])))
    return sum(out) / len(out)


def train_relightable(scene, cfg: RelightTrainConfig | None = None, device="cpu", keep_images: bool = False,
                      baselines: bool = True) -> dict:
    """Train density + albedo on lights A, distill the visibility head, evaluate under lights A (train and
    test views) and B (test views) with V from the head and from the march (plus V = 1 when `baselines`).

    Returns a dict: metrics per (split, lights) and visibility (see evaluate_relit), albedo PSNR, head
    accuracy, train / distill / eval seconds, steps, device, config; "trainer" and "head" hold the models.
    """
    cfg = cfg or RelightTrainConfig()
    trainer = RelightTrainer(scene, cfg, device)
    log = trainer.train()
    t0 = time.perf_counter()
    trainer.model.eval()
    grid = trainer.march_grid()
    surfaces = {"train": view_surfaces(trainer, scene.train), "test": view_surfaces(trainer, scene.test)}
    head, distill_seconds = distill_head(trainer, grid, surfaces["train"])
    vis = {"head": head_visibility(head), "march": march_visibility(grid)}
    if baselines:
        vis["none"] = _no_shadow
    metrics = evaluate_relit(trainer, vis, surfaces, keep_images=keep_images)
    # Head accuracy at the test views' shading origins, directions in the hemisphere of n.
    s = surfaces["test"]
    x = torch.cat([v.point + trainer.bias * v.normal for v in s])
    n = torch.cat([v.normal for v in s])
    keep = torch.cat([v.opacity for v in s]) > 0.5
    x, n = x[keep], n[keep]
    w = sample_directions(x.shape[0], x.device, torch.Generator(device=x.device).manual_seed(cfg.seed + 2))
    head_stats = evaluate_head(head, grid, x, into_hemisphere(w, n))
    result = {
        "metrics": {k: v for k, v in metrics.items() if k != "images"},
        "albedo_psnr": {"train": albedo_psnr(trainer, surfaces["train"], "train"),
                        "test": albedo_psnr(trainer, surfaces["test"], "test")},
        "head_mean_abs_v": head_stats["mean_abs_v"],
        "train_seconds": trainer.train_seconds,
        "hull_seconds": trainer.hull_seconds,
        "distill_seconds": distill_seconds,
        "eval_seconds": time.perf_counter() - t0 - distill_seconds,
        "steps": trainer.global_step,
        "device": str(trainer.device),
        "config": asdict(cfg),
        "log": log,
        "trainer": trainer,
        "head": head,
        "grid": grid,
    }
    if keep_images:
        result["images"] = metrics["images"]
    return result
