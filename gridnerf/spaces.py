"""scene.space: how world rays reach the field's box, in one place for training batches, evaluation,
`gridnerf render`, the viewer and the dense reference (Trainer.space; the renderers take `space.sampling`).

- "box": the linear scene box (SceneData.aabb); rays as they are.
- "ndc" (forward-facing captures, LLFF): NeRF's normalised device coordinates (rays.ndc_rays), one map for
  every camera: the training cameras' mean focal and their image size, the near plane at 0.75 x the smallest
  near bound of the training views (NeRF's near = 1 after the LLFF loader's 1 / (0.75 min near) rescale).
  World rays first enter the frame of the cameras' average pose (forward_frame: LLFF's recentring, the
  identity for an LLFF folder, which the loader recentres), so a capture in any world frame (COLMAP's
  cameras look along +z) maps as long as every view looks to the same side.
  From there the box machinery runs unchanged on the hull of the cameras' NDC frusta (x, y; z in [-1, 1]),
  padded by 1%: march, occupancy grid, field and dense reference all work in NDC.
- "contract" (unbounded 360 captures): x = (x_world - center) / radius, then mip-NeRF 360's contraction into
  [-2, 2]^3 (gridnerf.contraction), where the field and the occupancy grid live; samples on the
  contraction's t grid. Auto center: the mean training camera centre; auto radius: the largest distance of a
  training camera from it (the cameras, and what they circle, lie in the unit ball); auto t_lin: that
  largest distance in normalised units plus 1 (= 2 with the auto radius).

Depth outputs are metric (world units along the world ray, premultiplied by opacity as RenderOutput's depth
always is): "contract" scales the normalised t by radius; "ndc" converts the expected NDC point (the
depth of the mean disparity) back to a distance along the world ray.
"""
from __future__ import annotations

import math

import torch

from .contraction import CONTRACTED_BOX, Contraction, contract, uncontract
from .errors import ConfigError
from .field import default_step
from .marching import BoxMarch, ContractMarch
from .rays import ndc_points, ndc_rays, unit_directions
from .types import RenderOutput

SPACES = ("box", "ndc", "contract")
NDC_NEAR_FACTOR = 0.75  # NeRF's near plane for LLFF: 1 = 0.75 x the smallest near bound after the rescale
NDC_PAD = 0.01  # the NDC box's margin, a fraction of its extent
NDC_FAR_GAP = 1e-3  # NDC z = 1 is infinity: back to the world, z stops this short of it (2000 x near away)


class BoxSpace:
    """The linear box: rays unchanged. aabb [2, 3]: the field's (and occupancy grid's) box; world_aabb
    [2, 3]: the world region it stands for (overlays, orbits); sampling: the renderers' `space` argument."""

    name = "box"
    sampling = None

    def __init__(self, aabb: torch.Tensor, world_aabb: torch.Tensor | None = None):
        self.aabb = aabb
        self.world_aabb = aabb if world_aabb is None else world_aabb

    def map_rays(self, rays_o: torch.Tensor, rays_d: torch.Tensor):
        """World rays [R, 3] -> the field space's rays [R, 3] (unit directions)."""
        return rays_o, rays_d

    def world_to_field(self, points: torch.Tensor) -> torch.Tensor:
        """World points [N, 3] -> the field's coordinates [N, 3]."""
        return points

    def field_to_world(self, points: torch.Tensor) -> torch.Tensor:
        """The field's coordinates [N, 3] -> world points [N, 3] (the inverse of world_to_field)."""
        return points

    def metric_depth(self, out: RenderOutput, rays_o, rays_d, mapped_o, mapped_d) -> RenderOutput:
        """A render of the mapped rays with its depth in world units along the world rays."""
        return out

    def render(self, render_fn, rays_o: torch.Tensor, rays_d: torch.Tensor) -> RenderOutput:
        """render_fn(mapped_o, mapped_d) -> RenderOutput, for world rays [R, 3], depth metric."""
        o, d = self.map_rays(rays_o, rays_d)
        return self.metric_depth(render_fn(o, d), rays_o, rays_d, o, d)

    def step(self, divisions: int) -> float:
        """The marching step of render.step_divisions (instant-ngp's sqrt(3) * box side / divisions)."""
        return default_step(self.aabb, divisions)

    def marcher(self):
        """How the occupancy grid marches this space (gridnerf.marching)."""
        return BoxMarch()


def forward_frame(c2w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The average pose of cameras c2w [N, 4, 4] (OpenGL): (rotation [3, 3], origin [3]) float64, whose
    columns are its x, y (the mean up, made orthogonal) and z (the mean backward axis) in world coordinates;
    a world point p sits at (p - origin) @ rotation in that frame (LLFF's recenter_poses)."""
    c2w = c2w.double()
    back = torch.nn.functional.normalize(c2w[:, :3, 2].sum(0), dim=0)
    right = torch.nn.functional.normalize(torch.linalg.cross(c2w[:, :3, 1].sum(0), back), dim=0)
    return torch.stack([right, torch.linalg.cross(back, right), back], 1), c2w[:, :3, 3].mean(0)


class NdcSpace(BoxSpace):
    """Forward-facing scenes in NDC: the cameras' average frame (rotation [3, 3], origin [3]) and fx, fy,
    width, height, near define the one map of world to NDC."""

    name = "ndc"

    def __init__(self, fx: float, fy: float, width: int, height: int, near: float, aabb, world_aabb,
                 rotation: torch.Tensor | None = None, origin: torch.Tensor | None = None):
        super().__init__(aabb, world_aabb)
        self.fx, self.fy, self.width, self.height, self.near = fx, fy, width, height, near
        # on the box's device: map_rays runs inside a training step, which a CUDA graph may capture (no
        # host-to-device copy allowed there); .to(rays) then only casts
        dev = aabb.device
        self.rotation = (torch.eye(3) if rotation is None else rotation).to(dev, torch.float64)
        self.origin = (torch.zeros(3) if origin is None else origin).to(dev, torch.float64)

    def world_to_field(self, points):
        """World points [N, 3] in front of the near plane's camera side (frame z < 0) -> NDC [N, 3]."""
        p = (points - self.origin.to(points)) @ self.rotation.to(points)
        return ndc_points(p, self.fx, self.fy, self.width, self.height, self.near)

    def field_to_world(self, points):
        """NDC [N, 3] -> world points [N, 3]; NDC z is held below 1 - NDC_FAR_GAP (z = 1 is infinity)."""
        x, y, z = points.unbind(-1)
        depth = 2.0 * self.near / (torch.clamp(z, max=1.0 - NDC_FAR_GAP) - 1.0)  # the frame's z, < 0
        p = torch.stack([-x * depth * self.width / (2.0 * self.fx), -y * depth * self.height / (2.0 * self.fy),
                         depth], -1)
        return p @ self.rotation.to(points).T + self.origin.to(points)

    def to_frame(self, rays_o, rays_d):
        """World rays [R, 3] -> the same rays in the cameras' average frame (where they look down -z)."""
        rot = self.rotation.to(rays_o)
        return (rays_o - self.origin.to(rays_o)) @ rot, rays_d @ rot

    def map_rays(self, rays_o, rays_d):
        """World rays [R, 3] -> NDC rays; a ray not looking down the frame's -z (a viewer's or an orbit's
        camera turned away) has no NDC ray: it gets a zero direction, a miss (background, opacity 0), not
        the mirrored image ndc_rays would give it of what lies behind it."""
        rays_o, rays_d = self.to_frame(rays_o, rays_d)
        o, d = ndc_rays(rays_o, rays_d, self.fx, self.fy, self.width, self.height, self.near)
        ahead = rays_d[:, 2:] < 0
        return torch.where(ahead, o, torch.zeros_like(o)), torch.where(ahead, unit_directions(d), torch.zeros_like(d))

    def metric_depth(self, out, rays_o, rays_d, mapped_o, mapped_d):
        a = out.opacity
        hit = a > 1e-6
        p = mapped_o + (out.depth / torch.where(hit, a, torch.ones_like(a)))[:, None] * mapped_d
        z = 2.0 * self.near / (torch.clamp(p[:, 2], max=1.0 - NDC_FAR_GAP) - 1.0)  # the frame's z of that NDC point
        rays_o, rays_d = self.to_frame(rays_o, rays_d)  # a rigid map: distances stay world units
        dist = (z - rays_o[:, 2]) / unit_directions(rays_d)[:, 2]  # world units, whatever |rays_d|
        depth = torch.where(hit, a * dist, torch.zeros_like(a))
        return RenderOutput(out.rgb, out.opacity, depth, out.samples_per_ray, out.aux_rgb)


class ContractSpace(BoxSpace):
    """Unbounded scenes: normalised rays ((o - center) / radius, d), the field over the contracted box."""

    name = "contract"

    def __init__(self, center: torch.Tensor, radius: float, sampling: Contraction):
        self.center, self.radius, self.sampling = center, float(radius), sampling
        super().__init__(torch.tensor(CONTRACTED_BOX, device=center.device),
                         torch.stack([center - radius, center + radius]))

    def map_rays(self, rays_o, rays_d):
        return (rays_o - self.center.to(rays_o)) / self.radius, rays_d

    def world_to_field(self, points):
        return contract((points - self.center.to(points)) / self.radius)

    def field_to_world(self, points):
        return uncontract(points) * self.radius + self.center.to(points)

    def metric_depth(self, out, rays_o, rays_d, mapped_o, mapped_d):
        return RenderOutput(out.rgb, out.opacity, out.depth * self.radius, out.samples_per_ray, out.aux_rgb)

    def step(self, divisions: int) -> float:
        """sqrt(3) * 2 / divisions: the unit cube is sampled as a box scene of side 2 would be."""
        return math.sqrt(3.0) * 2.0 / divisions

    def marcher(self):
        return ContractMarch(self.sampling)


def space_from_config(cfg, scene, device) -> BoxSpace:
    """The Space of cfg.scene.space for a loaded scene (its training cameras); ConfigError (one line) where
    the scene cannot be mapped so."""
    name = cfg.scene.space
    if name not in SPACES:
        raise ConfigError(f"'scene.space' must be one of {', '.join(SPACES)}, not {name!r}")
    aabb = scene.aabb.to(device).float()
    if name == "box":
        return BoxSpace(aabb)
    if cfg.visibility.enabled:
        raise ConfigError(f"'visibility.enabled' needs 'scene.space' = 'box' (the visibility head marches a linear "
                          f"box), not {name!r}")
    if cfg.method.name != "grid" and name == "contract":
        raise ConfigError(f"'scene.space' = 'contract' needs 'method.name' = 'grid' (NeRF's sampler has no "
                          "contraction); 'box' or 'ndc' work with 'nerf'")
    cams = scene.train.cameras
    if name == "ndc":
        return _ndc_space(cams, getattr(scene, "train_bounds", None), aabb, device, scene.name)
    return _contract_space(cfg, cams, device)


def _ndc_space(cams, bounds, world_aabb, device, scene_name: str) -> NdcSpace:
    if bounds is None:
        raise ConfigError(f"'scene.space' = 'ndc' needs the near bounds of a forward-facing capture (an LLFF "
                          f"folder's poses_bounds.npy); {scene_name!r} has none: use 'box' or 'contract'")
    rotation, origin = forward_frame(cams.c2w.cpu())
    c2w, intr = cams.c2w.double().cpu().clone(), cams.intrinsics.double().cpu()
    c2w[:, :3, :3] = rotation.T @ c2w[:, :3, :3]  # the cameras in their average frame
    c2w[:, :3, 3] = (c2w[:, :3, 3] - origin) @ rotation
    w, h = cams.width, cams.height
    corners = [(0.0, 0.0), (w, 0.0), (0.0, h), (w, h)]
    ends = []
    for i in range(len(cams)):
        u = torch.tensor([c[0] for c in corners], dtype=torch.float64)
        v = torch.tensor([c[1] for c in corners], dtype=torch.float64)
        fx, fy, cx, cy = intr[i].tolist()
        d_cam = torch.stack([(u - cx) / fx, -(v - cy) / fy, -torch.ones(4, dtype=torch.float64)], -1)
        d = d_cam @ c2w[i, :3, :3].T
        if not bool((d[:, 2] < -1e-6).all()):
            axis = -c2w[i, :3, 2]
            raise ConfigError(f"'scene.space' = 'ndc' needs forward-facing cameras (every view looking to the "
                              f"side the average view looks, -z of its frame): training view {i} looks along "
                              f"({axis[0]:+.2f}, {axis[1]:+.2f}, {axis[2]:+.2f}) in that frame, some of its pixels "
                              "toward +z; use 'box' or 'contract'")
        ends.append((c2w[i, :3, 3].expand(4, 3), d))
    fx, fy = (float(intr[:, k].mean()) for k in (0, 1))
    near = NDC_NEAR_FACTOR * float(bounds[:, 0].min())
    o = torch.cat([e[0] for e in ends])
    d = torch.cat([e[1] for e in ends])
    o_ndc, d_ndc = ndc_rays(o, d, fx, fy, w, h, near)
    pts = torch.cat([o_ndc, o_ndc + d_ndc])
    lo, hi = pts.amin(0), pts.amax(0)
    lo[2], hi[2] = -1.0, 1.0
    pad = NDC_PAD * (hi - lo)
    box = torch.stack([lo - pad, hi + pad]).float().to(device)
    return NdcSpace(fx, fy, w, h, near, box, world_aabb, rotation, origin)


def _contract_space(cfg, cams, device) -> ContractSpace:
    sc, rc = cfg.scene, cfg.render
    centres = cams.c2w[:, :3, 3].double().cpu()
    center = torch.tensor(sc.center, dtype=torch.float64) if sc.center else centres.mean(0)
    reach = float((centres - center).norm(dim=-1).max())
    radius = sc.radius or reach
    if not radius > 0:
        raise ConfigError("'scene.space' = 'contract': the training cameras all sit at the centre; set "
                          "'scene.radius' (the world length of one normalised unit)")
    t_lin = rc.t_lin or reach / radius + 1.0
    space = ContractSpace(center.float().to(device), radius, Contraction(t_lin, rc.near, rc.far))
    for key in ("step_divisions", "train_step_divisions"):
        divisions = getattr(rc, key) or rc.step_divisions
        try:  # built here (and cached) rather than at the first step, after the run folder is made
            space.sampling.t_grid(space.step(divisions))
        except ValueError as e:
            why = "holds no sample" if "no sample" in str(e) else f"is too long ({str(e).split(': ', 1)[-1]})"
            raise ConfigError(f"'scene.space' = 'contract': 'render.near' = {rc.near:g} to 'render.far' = {rc.far:g} "
                              f"(normalised units) {why} at the step of 'render.{key}' = {divisions} "
                              f"({space.step(divisions):.3g})") from None
    return space

