"""Trainer: owns the field, the optimiser, the schedule and the loop. No host sync inside step()."""
from __future__ import annotations

import dataclasses
import math
import time
import weakref
from dataclasses import dataclass

import torch

from .config import Config
from .errors import DivergedError, GridNerfError

from .data.types import SceneData, Split
from .distortion import CameraRays, DirectionCache, view_rays
from .field import grid_tv
from .field_multires import field_from_config
from .nerf import NerfField, NerfMethod
from .metrics import psnr, ssim
from .occupancy import OccupancyGrid, SampleBudget
from .render import render_rays
from .spaces import space_from_config
from .types import RenderOutput
from .grid_adam import MaskedGridAdam
from .step_graph import GraphedStep, StepGraph, unsupported_reason
from .visibility import JointDistillation


# Steps in a row with a non-finite loss or gradient after which a run counts as diverged (check_health).
DIVERGED_STREAK = 10


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def scene_from_config(cfg: Config, device: torch.device) -> SceneData:
    sc = cfg.scene
    kwargs = dict(background=sc.background)
    from .scenes import load_scene
    from .scenes import SCENES

    if sc.source in SCENES:
        kwargs.update(resolution=sc.resolution, n_train=sc.n_train, n_test=sc.n_test, seed=cfg.train.seed,
                      test_resolution=sc.test_resolution)
    else:
        kwargs.update(downscale=sc.downscale)
        if sc.max_images:
            kwargs.update(max_images=sc.max_images)
    return load_scene(sc.source, **kwargs)


@dataclass
class EvalResult:
    psnr: float
    ssim: float
    per_view: list[dict]
    samples_per_ray: float
    seconds: float
    images: list[torch.Tensor] = dataclasses.field(default_factory=list)  # unused: views are not kept


class Trainer:
    """Train a VoxelField on a scene. `step()` runs one optimisation step and returns the loss as a
    device tensor (reading it is the caller's choice, at its own pace)."""

    def __init__(self, cfg: Config, scene: SceneData | None = None):
        self.cfg = cfg
        self.device = resolve_device(cfg.train.device)
        torch.manual_seed(cfg.train.seed)
        self.scene = scene if scene is not None else scene_from_config(cfg, self.device)
        self.space = space_from_config(cfg, self.scene, self.device)  # scene.space: how rays reach the field
        self.aabb = self.space.aabb  # the field's box (in its space)
        self.background = self.scene.background.to(self.device).float()
        train = self.scene.train
        self.images = train.images.to(self.device)
        self.alpha = None  # [N, H, W] coverage, kept only to train over random backgrounds
        if cfg.train.random_background:
            if train.alpha is None:
                raise GridNerfError("train.random_background needs training images with an alpha channel "
                                    f"(RGBA); those of {self.scene.name!r} have none")
            self.alpha = train.alpha.to(self.device)
        # Images without alpha hold their own background (scene.background "auto"): training rays each see a
        # random colour with the photograph as target, so the field learns what is behind as opaque matter;
        # for what stays clear, the colours' mean (grey) is the unbiased background to render over.
        self.own_background = cfg.scene.background == "auto" and train.alpha is None
        if self.own_background:
            self.background = torch.full((3,), 0.5, device=self.device)
        self.c2w = train.cameras.c2w.to(self.device)
        self.intrinsics = train.cameras.intrinsics.to(self.device)
        self.width, self.height = train.cameras.width, train.cameras.height
        self.rays = CameraRays(train.cameras, self.device)  # distorted lenses: directions solved once, here
        self.direction_cache = DirectionCache()  # evaluation views of distorted cameras
        fc = cfg.field
        self.resolution_schedule = self._resolution_schedule()
        self.field = (NerfField(self.aabb, cfg.method, fc.resolution) if cfg.method.name == "nerf" else
                      field_from_config(fc, self.aabb, self.resolution_schedule[0][1])).to(self.device)
        rc = cfg.render
        self.eval_step_size = self.space.step(rc.step_divisions)
        self.train_step_size = self.space.step(rc.train_step_divisions or rc.step_divisions)
        self.estimator = self.budget = None
        if cfg.occupancy.enabled:
            self.estimator = OccupancyGrid.from_config(cfg.occupancy, self.aabb, self.eval_step_size,
                                                       rc.early_stop_eps, cfg.train.seed,
                                                       rc.round_samples, self.space.marcher()).to(self.device)
            # pinhole cameras seeing at least what the lenses see (cells are world boxes only in "box")
            cover = self.rays.covering_pinhole() if self.space.name == "box" else None
            if cover is not None:
                self.estimator.mark_invisible(self.c2w, *cover)
            self.budget = SampleBudget(cfg.occupancy.max_samples, cfg.train.batch_rays)
        self.global_step = 0
        self.train_seconds = 0.0
        self.non_finite_steps = torch.zeros((), device=self.device)
        self.first_non_finite_step = torch.full((), -1.0, device=self.device)
        self.non_finite_streak = torch.zeros((), device=self.device)  # the latest steps non-finite in a row
        self.streak_start = torch.full((), -1.0, device=self.device)  # the step that began that streak
        self.finite_now = True  # the latest step read by check_health was finite
        self._step_index = torch.zeros((), device=self.device)  # global_step on the device (graph-safe)
        self.generator = torch.Generator(device=self.device).manual_seed(cfg.train.seed)
        # CUDA-graph replay of the step (gridnerf/step_graph.py); None where it cannot run, and why
        self.step_graph_reason = unsupported_reason(cfg.train.cuda_graph, self.device, self.estimator is not None,
                                                    type(self).reduce_gradients is not Trainer.reduce_gradients)
        self.step_graph = StepGraph(self._graphed_step()) if self.step_graph_reason is None else None
        # the method seam: None = the grid (render_rays through the estimator); else an object with
        # param_groups(train_cfg) and render(rays_o, rays_d, background, train) -> RenderOutput (gridnerf.nerf)
        self.method = NerfMethod(self.field, cfg.method, self.generator, rc.chunk, rc.mlp_dtype) \
            if cfg.method.name == "nerf" else None
        self._build_optimizer()
        self.visibility = JointDistillation.from_trainer(self)  # [visibility] enabled: the head, else None

    def _graphed_step(self) -> GraphedStep:
        """The step and what its graph watches. The callables hold the trainer weakly: the trainer owns the
        graph, and a cycle would keep a dropped run's memory alive."""
        me = weakref.ref(self)

        def refs():  # rebound by upsampling (grid, optimiser), _apply_lr (learning rates), the field's scale
            t = me()
            return (t.field.grid, t.optimizer, t.field.voxel_scale, *(g["lr"] for g in t.optimizer.param_groups))

        return GraphedStep(device_step=lambda n: me()._device_step(n), refs=refs,
                           ready=lambda: me().global_step >= me().estimator.warmup_steps,
                           estimator=self.estimator, budget=self.budget, generator=self.generator,
                           device=self.device)

    def _resolution_schedule(self) -> list[tuple[int, int]]:
        """[(step, resolution)]: geometric growth from initial_resolution to resolution."""
        fc = self.cfg.field
        if not fc.initial_resolution or not fc.upsample_steps or self.cfg.method.name == "nerf":
            return [(0, fc.resolution)]
        n = len(fc.upsample_steps)
        ratio = (fc.resolution / fc.initial_resolution) ** (1.0 / n)
        sched = [(0, fc.initial_resolution)]
        for i, s in enumerate(sorted(fc.upsample_steps)):
            res = fc.resolution if i == n - 1 else int(round(fc.initial_resolution * ratio ** (i + 1)))
            sched.append((s, res))
        return sched

    def _build_optimizer(self, state=None):
        tc = self.cfg.train
        if self.method is not None:
            groups = self.method.param_groups(tc)
        else:
            mlp = list(self.field.density_net.parameters()) + list(self.field.color_net.parameters())
            groups = [{"params": [self.field.grid], "lr": tc.lr_grid, "name": "grid"},
                      {"params": mlp, "lr": tc.lr_mlp, "name": "mlp"}]
        adam = MaskedGridAdam if tc.grid_adam == "masked" else torch.optim.Adam
        self.optimizer = adam(groups, betas=(0.9, 0.99), eps=1e-15, fused=True,
                              capturable=self.step_graph is not None)
        if state is not None:
            self.optimizer.load_state_dict(state)
        self.settle_param_groups()

    def settle_param_groups(self) -> None:
        """After the optimiser is built or its state loaded (a checkpoint of a graph run brings capturable
        and tensor learning rates, one of an eager run floats): with a step graph, capturable and each lr a
        float32 device tensor that the graph reads and _apply_lr updates in place; else floats. Then the
        schedule's lr for the current step."""
        for group in self.optimizer.param_groups:
            group["capturable"] = self.step_graph is not None
            lr = group["lr"]
            if self.step_graph is None:
                group["lr"] = float(lr)
            # by type and index: self.device is torch.device("cuda") (no index) for "auto"/"cuda", which
            # never == a tensor's device (cuda:0)
            elif not (torch.is_tensor(lr) and lr.dtype == torch.float32 and lr.device.type == self.device.type
                      and (self.device.index is None or lr.device.index == self.device.index)):
                group["lr"] = torch.full((), float(lr), dtype=torch.float32, device=self.device)
        self._apply_lr()

    def _apply_lr(self):
        tc = self.cfg.train
        frac = min(1.0, self.global_step / max(1, tc.steps))
        scale = tc.lr_decay ** frac
        for group in self.optimizer.param_groups:
            base = tc.lr_grid if group["name"] == "grid" else tc.lr_mlp
            if torch.is_tensor(group["lr"]):  # in place (a fill launch): a captured graph reads this tensor
                group["lr"].fill_(base * scale)
            else:
                group["lr"] = base * scale

    def _maybe_upsample(self):
        for s, res in self.resolution_schedule[1:]:
            if s == self.global_step and tuple(self.field.resolution) != self.field.shape_for(res):
                self.field.upsample(self.field.shape_for(res))
                self._rebuild_optimizer_for_new_grid()

    def _maybe_fit_box(self):
        """field.fit_box: once the occupancy box has tightened, move the grid onto it at the current
        schedule resolution along its longest side (one host read of the box, once a run)."""
        if self.cfg.field.fit_box and self.estimator.tightened and not self.field.fitted:
            self.field.fit_box(self.estimator.aabb, max(self.field.resolution))
            self._rebuild_optimizer_for_new_grid()

    def _rebuild_optimizer_for_new_grid(self):
        """After the grid became a new Parameter: a new optimiser that keeps the MLP's Adam moments (the
        grid's restart at its new size)."""
        mlp_state = self.optimizer.state_dict()
        self._build_optimizer()
        mlp_params = self.optimizer.param_groups[1]["params"]
        old = mlp_state["state"]
        for i, p in enumerate(mlp_params):
            if (i + 1) in old:
                self.optimizer.state[p] = {k: v.clone() if torch.is_tensor(v) else v for k, v in old[i + 1].items()}

    def sample_batch(self, n_rays: int):
        """Random training rays across all pixels of all views: origins, dirs [n, 3], target rgb [n, 3] and
        the background [3] (the scene's) or [n, 3] (train.random_background: a random colour a ray, the
        target recomposited over it from the image's alpha, so empty space cannot pass for background;
        own_background: a random colour a ray under the photograph's pixel as it is)."""
        n_img, h, w = self.images.shape[:3]
        flat = torch.randint(0, n_img * h * w, (n_rays,), device=self.device, generator=self.generator)
        img = flat // (h * w)
        pix = flat % (h * w)
        row, col = pix // w, pix % w
        o, d = self.rays.pixel_rays(img, row, col)
        target = self.images[img, row, col]
        if self.alpha is None:
            if self.own_background:  # the photograph's own background: the target stays as it is
                return o, d, target, torch.rand(n_rays, 3, device=self.device, generator=self.generator)
            return o, d, target, self.background
        background = torch.rand(n_rays, 3, device=self.device, generator=self.generator)
        clear = (1.0 - self.alpha[img, row, col])[:, None]
        return o, d, target + (background - self.background) * clear, background

    def step(self) -> torch.Tensor:
        # TF32 matmuls (train.tf32) for the training step only: evaluation and the dense reference keep
        # full float32, so accelerated-vs-reference comparisons are not blurred by matmul precision.
        matmul = torch.backends.cuda.matmul
        before = matmul.allow_tf32
        matmul.allow_tf32 = self.device.type == "cuda" and self.cfg.train.tf32
        try:
            return self._step()
        finally:
            matmul.allow_tf32 = before

    def _step(self) -> torch.Tensor:
        self._maybe_upsample()
        self.field.train()
        n_rays, capacity = self.cfg.train.batch_rays, None
        if self.estimator is not None:
            if self.estimator.update(self.global_step, self.field.density):  # every update_every steps
                self.after_occupancy_update()
                self._maybe_fit_box()
            n_rays, capacity = self.budget.plan()  # from an earlier step's demand: no sync
            self.estimator.capacity = capacity  # (a replayed graph keeps the buffer it was captured with)
        self._step_index.fill_(self.global_step)
        if self.step_graph is not None:
            o, d, out, loss = self.step_graph.step(n_rays, capacity)
        else:
            o, d, out, loss = self._device_step(n_rays)
        if self.budget is not None:  # a replayed graph runs its own ray count: the batch's length says it
            self.budget.record(self.estimator.demand, o.shape[0])
        if self.visibility is not None:  # joint distillation: stop-gradient, its own optimiser and RNG
            self.visibility.after_step(self, o, d, out)
        self.global_step += 1
        self._apply_lr()
        return loss

    def _device_step(self, n_rays: int):
        """The device work of one step, which a CUDA graph can replay: a batch of n_rays rays, render, loss,
        backward, the guarded optimiser step. -> (rays_o, rays_d [n, 3], RenderOutput, loss (detached))."""
        o, d, target, background = self.sample_batch(n_rays)
        o, d = self.space.map_rays(o, d)  # the field's space ("box": the same tensors)
        if self.cfg.render.train_jitter:
            # Samples lie at whole steps from the origin: moving it back by a random fraction of a step
            # (per ray, along the unit direction) shifts them in space, so the field never fits one fixed
            # set of sample positions (the stratified sampling of nerfacc and instant-ngp).
            u = torch.rand(n_rays, 1, device=self.device, generator=self.generator, dtype=o.dtype)
            o = o - (u * self.train_step_size) * d
        out = self.render_batch(o, d, background, train=True)
        loss = torch.mean((out.rgb - target) ** 2)
        if out.aux_rgb is not None:  # NeRF's coarse network: the same photometric loss
            loss = loss + torch.mean((out.aux_rgb - target) ** 2)
        if self.cfg.train.tv_weight > 0:
            loss = loss + self.cfg.train.tv_weight * grid_tv(self.field.grid, 4 * n_rays, self.generator)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.reduce_gradients()
        self._guard_non_finite(loss)
        self.optimizer.step()
        # detached: a render output that kept its autograd graph would keep this step's graph (and its
        # parameters' AccumulateGrad nodes, tied to this stream) alive into the next step or a capture
        out = RenderOutput(out.rgb.detach(), out.opacity.detach(), out.depth.detach(), out.samples_per_ray.detach())
        return o, d, out, loss.detach()

    def _guard_non_finite(self, loss: torch.Tensor) -> None:
        """Skip the update on device when the loss or any gradient is not finite (fused Adam reads
        `found_inf`, as under GradScaler), and count such steps; check_health() reads the count."""
        grads = [p.grad for g in self.optimizer.param_groups for p in g["params"] if p.grad is not None]
        found = (~torch.isfinite(loss)).float().reshape(())
        torch._amp_foreach_non_finite_check_and_unscale_(grads, found, torch.ones((), device=loss.device))
        self.optimizer.found_inf = found
        self.non_finite_steps += found
        # in place, from the device step index: a replayed graph must update these very tensors
        self.first_non_finite_step.copy_(torch.where((found > 0) & (self.first_non_finite_step < 0),
                                                     self._step_index, self.first_non_finite_step))
        self.streak_start.copy_(torch.where((found > 0) & (self.non_finite_streak == 0), self._step_index,
                                            self.streak_start))
        self.non_finite_streak.copy_((self.non_finite_streak + found) * found)

    def check_health(self, max_non_finite: int = 100, final: bool = False):
        """(count, first step) of the skipped steps so far; a host sync: call it at log points and before a
        checkpoint. DivergedError when a parameter is NaN/inf, or the last DIVERGED_STREAK steps (2 with
        `final`) all had a non-finite loss or gradient (the same parameters failed on fresh batches), or
        over `max_non_finite` were skipped. Sets `finite_now`: the latest step was finite."""
        count, first = int(self.non_finite_steps), int(self.first_non_finite_step)
        streak, start = int(self.non_finite_streak), int(self.streak_start)
        named = list(self.field.named_parameters())
        finite = torch.stack([torch.isfinite(p).all() for _, p in named]).tolist() if named else []
        bad = [name for (name, _), ok in zip(named, finite) if not ok]
        tc = self.cfg.train
        cause = (f"likely cause: a learning rate too high (train.lr_grid = {tc.lr_grid:g}, train.lr_mlp = "
                 f"{tc.lr_mlp:g}); lower it (or look for NaN/inf in the training images)")
        if bad:
            raise DivergedError(f"training diverged by step {self.global_step}: the field's {bad[0]} holds NaN/inf; "
                                f"{cause}", start if start >= 0 else self.global_step)
        if streak >= (2 if final else DIVERGED_STREAK) or count > max_non_finite:
            at = start if streak else first
            many = f"{streak} steps in a row" if streak else f"{count} steps"
            raise DivergedError(f"training diverged at step {at}: the loss or a gradient was NaN/inf in {many} "
                                f"(their updates skipped); {cause}", at)
        self.finite_now = streak == 0
        return count, first

    def reduce_gradients(self) -> None:
        """Hook between backward and the optimiser step (data-parallel training all-reduces here)."""

    def after_occupancy_update(self) -> None:
        """Hook after the occupancy grid changed (data-parallel training max-reduces it here)."""

    def train(self, steps: int | None = None, max_seconds: float | None = None, callback=None):
        """Run steps until `steps` (total) or `max_seconds` of this call; callback(trainer, loss) each step."""
        steps = self.cfg.train.steps if steps is None else steps
        max_seconds = self.cfg.train.max_seconds if max_seconds is None else max_seconds
        self._sync()
        start = time.perf_counter()
        while self.global_step < steps:
            loss = self.step()
            if callback is not None:
                callback(self, loss)
            if self.should_stop(bool(max_seconds) and time.perf_counter() - start >= max_seconds):
                break
        self.after_train_loop()
        self._sync()
        self.train_seconds += time.perf_counter() - start

    def should_stop(self, timed_out: bool) -> bool:
        """Hook after each step of train(): stop now? `timed_out`: max_seconds reached (data-parallel
        training decides it with the other ranks here)."""
        return timed_out

    def after_train_loop(self) -> None:
        """Hook when train()'s loop ends, before the final sync (data-parallel training settles its stop here)."""

    def _sync(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    @torch.no_grad()
    def render_view(self, split: Split, i: int):
        cams = split.cameras
        o, d = view_rays(cams, i, self.device, self.direction_cache)
        self.field.eval()
        out = self.space.render(lambda o2, d2: self.render_batch(o2, d2, self.background, train=False), o, d)
        return out.rgb.reshape(cams.height, cams.width, 3), out

    def render_batch(self, rays_o: torch.Tensor, rays_d: torch.Tensor, background, train: bool) -> RenderOutput:
        """Rays [R, 3] of the field's space (space.map_rays) -> RenderOutput (depth in that space) by the method (the one seam between this loop and what is trained):
        the grid marches through the occupancy estimator (render_rays; train: the training step size, one
        batch; else the evaluation step in chunks of at most render.chunk rays and ~render.chunk_samples
        samples, memory bounded on any device, at render.mlp_dtype); another method renders itself."""
        if self.method is not None:
            return self.method.render(rays_o, rays_d, background, train)
        if train:
            return render_rays(self.field, rays_o, rays_d, self.aabb, self.train_step_size, background,
                               self.estimator, space=self.space.sampling)
        rc = self.cfg.render
        return render_rays(self.field, rays_o, rays_d, self.aabb, self.eval_step_size, background, self.estimator,
                           chunk=rc.chunk, mlp_dtype=rc.mlp_dtype, chunk_samples=rc.chunk_samples,
                           space=self.space.sampling)

    @torch.no_grad()
    def evaluate(self, split_name: str = "test", max_views: int = 0, with_ssim: bool = True,
                 on_view=None) -> EvalResult:
        """Score the first max_views views (0 = all) of a split, one view at a time (none is kept).
        on_view(i, image [H, W, 3], target [H, W, 3], RenderOutput) after each (progress, comparison
        images); its time is not counted in `seconds`."""
        split = getattr(self.scene, split_name)
        if split is None or len(split) == 0:
            raise ValueError(f"scene has no '{split_name}' split")
        n = len(split) if not max_views else min(max_views, len(split))
        views, spr = [], []
        self._sync()
        start, aside = time.perf_counter(), 0.0
        for i in range(n):
            img, out = self.render_view(split, i)
            target = split.images[i].to(self.device)
            views.append({"view": split.names[i] if split.names else str(i), "psnr": psnr(img, target),
                          "ssim": ssim(img, target) if with_ssim else torch.tensor(math.nan)})
            spr.append(out.samples_per_ray.mean())
            if on_view is not None:
                self._sync()
                t = time.perf_counter()
                on_view(i, img, target, out)
                aside += time.perf_counter() - t
        self._sync()
        seconds = time.perf_counter() - start - aside
        per_view = [{k: (float(v) if torch.is_tensor(v) else v) for k, v in row.items()} for row in views]
        mean = lambda key: sum(r[key] for r in per_view) / len(per_view)
        return EvalResult(mean("psnr"), mean("ssim"), per_view, float(torch.stack(spr).mean()), seconds)
