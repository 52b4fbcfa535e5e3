"""Relighting: deferred shading of a trained field's expected surface under new lights, with shadows from
the visibility head or a march of the density grid, and relightable training (density + albedo from
images under known lights, evaluated under held-out ones).

lights.py: Light, parse_light, directional / point / environment lights, light_orbit; shading.py: the
image model (density_normals, camera_surface, direct_light, shade, relight_rays, relight_view);
shadows.py: head_visibility, march_visibility. Relightable training: field.py (the models, render_batch),
carve.py (the hull), train.py (RelightTrainConfig, RelightTrainer), distill.py (the head at the shading
origins), evaluate.py (evaluate_relit, train_relightable).
"""
from ..types import Surface
from .lights import (Light, direction_from_angles, directional_light, fibonacci_directions, light_orbit,
                     load_env_map, parse_light, point_light, read_hdr)
from .shading import (camera_surface, cosine_directions, density_normals, direct_light, indirect_light,
                      relight_rays, relight_view, shade)
from .shadows import head_visibility, march_visibility
from .field import DensityRelightField, SdfRelightField, render_batch
from .carve import signed_distance_from_solid, visibility_hull
from .train import RelightTrainConfig, RelightTrainer
from .distill import ShadingDistiller, distill_head, into_hemisphere
from .evaluate import albedo_psnr, evaluate_relit, train_relightable, view_surfaces

__all__ = ["Surface", "Light", "direction_from_angles", "directional_light", "fibonacci_directions", "light_orbit",
           "load_env_map", "parse_light", "point_light", "read_hdr", "camera_surface", "cosine_directions",
           "density_normals", "direct_light", "indirect_light", "relight_rays", "relight_view", "shade",
           "head_visibility", "march_visibility", "DensityRelightField", "SdfRelightField", "render_batch",
           "signed_distance_from_solid", "visibility_hull", "RelightTrainConfig", "RelightTrainer",
           "ShadingDistiller", "distill_head", "into_hemisphere", "albedo_psnr", "evaluate_relit",
           "train_relightable", "view_surfaces"]
