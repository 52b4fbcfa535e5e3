"""The visibility head V(x, w), D(x, w) (see the package docstring), and its construction from a
VisibilityConfig: head_from_config, seeded_head (its own RNG stream), config_of_saved_head (older files)."""
from __future__ import annotations

import torch
from torch import nn

from ..ops import head_input_width, head_inputs


class VisibilityHead(nn.Module):
    """Coarse latent grid [R, R, R, F] (Warp trilinear) + Fourier encodings of the normalised position
    and of the direction, decoded by a small MLP into V = sigmoid(.) and D = t_exit * sigmoid(.).

    With probe_samples K > 0 the MLP also reads a near-field probe: log(1 + sigma h) of a stop-gradient
    density grid (the distillation snapshot, set by set_probe) at x + k h w, k = 1..K, h = probe_spacing
    voxels of that grid. The occlusion right next to a surface point (whether w points into the surface)
    is the sharpest part of V; a coarse latent grid smears it, the probe reads it (lego, CPU: mean |dV|
    0.059 -> 0.032 with K = 8 at equal steps). The probe grid is a buffer (saved with the head), so the
    head never pulls the field.

    The sigmoid times the box-exit distance keeps D in [0, t_exit] with a gradient everywhere (a clamp
    of a softplus would stop the gradient wherever it bites).
    One Warp kernel (ops.head_inputs) builds the MLP input and t_exit; its column order
    [feats | fourier(w) | fourier(2 unit - 1) | probe] is what saved heads were trained on.
    forward(x [N, 3], w [N, 3] unit) -> (V [N], D [N]).
    """

    def __init__(self, aabb: torch.Tensor, resolution: int = 32, feat_dim: int = 8, hidden: int = 64,
                 layers: int = 3, dir_freqs: int = 4, pos_freqs: int = 2, init_scale: float = 0.1,
                 probe_samples: int = 0, probe_spacing: float = 1.0):
        super().__init__()
        self.register_buffer("aabb", aabb.detach().clone().float())
        self.dir_freqs = dir_freqs
        self.pos_freqs = pos_freqs
        self.probe_samples = probe_samples
        self.probe_spacing = probe_spacing
        self.grid = nn.Parameter(torch.empty(resolution, resolution, resolution, feat_dim)
                                 .uniform_(-init_scale, init_scale))
        # the probe's density grid [X, Y, Z, 1] and its spacing h (0-d); a 2^3 zero grid until set_probe
        self.register_buffer("probe_density", torch.zeros(2, 2, 2, 1))
        self.register_buffer("probe_step", torch.zeros(()))
        self.register_buffer("probe_voxel", self.aabb[1] - self.aabb[0], persistent=False)  # [3]
        n_in = head_input_width(feat_dim, dir_freqs, pos_freqs, probe_samples)
        mods, width = [], n_in
        for _ in range(layers):
            mods += [nn.Linear(width, hidden), nn.ReLU(inplace=True)]
            width = hidden
        mods.append(nn.Linear(width, 2))
        self.mlp = nn.Sequential(*mods)
        with torch.no_grad():
            self.mlp[-1].bias.copy_(torch.tensor([2.0, -1.0]))  # start mostly visible, shallow depth

    @property
    def resolution(self) -> tuple[int, int, int]:
        return tuple(self.grid.shape[:3])

    @torch.no_grad()
    def set_probe(self, density: torch.Tensor, copy: bool = True) -> None:
        """Use the vertex density grid [X, Y, Z] over this head's box as the probe (detached; copied unless
        copy=False: the Distiller hands over its snapshot, which nothing writes in place)."""
        if not self.probe_samples:
            return
        dens = density.detach().float().reshape(*density.shape[:3], 1).contiguous().to(self.aabb.device)
        self.probe_density = dens.clone() if copy else dens
        self._set_probe_voxel()
        self.probe_step = (self.probe_spacing * self.probe_voxel.min()).reshape(())

    def _set_probe_voxel(self) -> None:
        # divisors are python numbers: a tensor of the shape built on the device would be a host copy
        ext = self.aabb[1] - self.aabb[0]
        self.probe_voxel = torch.stack([ext[i] / max(1, self.probe_density.shape[i] - 1) for i in range(3)])

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # the probe grid's shape follows the snapshot it was set from, not the constructor
        key = prefix + "probe_density"
        if not self.probe_samples:  # files from before the probe have no (here unused) probe buffers
            for name in ("probe_density", "probe_step"):
                state_dict.setdefault(prefix + name, getattr(self, name))
        if key in state_dict:
            self.probe_density = torch.empty_like(state_dict[key], device=self.probe_density.device)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        self._set_probe_voxel()

    def inputs(self, x: torch.Tensor, w: torch.Tensor):
        """(MLP input [N, n_in], box-exit distance t_exit [N]) of points x and unit directions w [N, 3] in the
        head's dtype, from one Warp kernel (ops.head_inputs; twin: twins.head_inputs_torch)."""
        return head_inputs(self.grid, x, w, self.aabb, self.dir_freqs, self.pos_freqs, self.probe_samples,
                           self.probe_density, self.probe_step, self.probe_voxel)

    def forward(self, x: torch.Tensor, w: torch.Tensor):
        in_dtype = x.dtype
        dt = self.grid.dtype
        inputs, t_exit = self.inputs(x.to(dt), w.to(dt))
        h = self.mlp(inputs)
        vis = torch.sigmoid(h[:, 0])
        depth = t_exit * torch.sigmoid(h[:, 1])
        return vis.to(in_dtype), depth.to(in_dtype)


def config_of_saved_head(vc, head_state: dict):
    """vc as a saved head state was built: probe_samples 0 when the state has no probe buffers (heads
    and checkpoints from before the near-field probe)."""
    if vc.probe_samples and "probe_step" not in head_state:
        import dataclasses

        return dataclasses.replace(vc, probe_samples=0)
    return vc


def head_from_config(vc, aabb: torch.Tensor) -> VisibilityHead:
    """A VisibilityHead from a VisibilityConfig ([visibility] section)."""
    return VisibilityHead(aabb, vc.resolution, vc.feat_dim, vc.hidden, vc.layers, vc.dir_freqs, vc.pos_freqs,
                          probe_samples=vc.probe_samples, probe_spacing=vc.probe_spacing)


SEED_OFFSET = 7919  # the head's seed is train.seed + this: its own stream, apart from the Trainer's


def seeded_head(vc, aabb: torch.Tensor, seed: int) -> VisibilityHead:
    """head_from_config initialised from `seed` on a forked CPU RNG (torch's global streams untouched),
    then moved to aabb's device."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        head = head_from_config(vc, aabb.detach().cpu())
    return head.to(aabb.device)
