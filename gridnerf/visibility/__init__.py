"""NeRV-style visibility head: V(x, w) and D(x, w) in one query, distilled from the density grid.

V(x, w) = exp(-int_0^inf sigma(x + s w) ds) and D(x, w) = int_0^inf T(t) sigma(x + t w) t dt (the expected
termination depth, NOT normalised by 1 - V; the hit depth given a hit is D / (1 - V)), both to the exit
of the scene box. Targets come from marching a stop-gradient density vertex grid sampled from the field
(kernels/visibility.py, with empty-cell skipping), so the head follows the shape and never pulls it.

head.py: VisibilityHead and its construction; targets.py: sampling and MarchGrid (the target march);
distill.py: Distiller, JointDistillation; evaluate.py: evaluate_head; store.py: save_head / load_head.
"""
from .distill import Distiller, JointDistillation, distill_loss
from .evaluate import evaluate_head
from .head import SEED_OFFSET, VisibilityHead, config_of_saved_head, head_from_config, seeded_head
from .store import load_head, save_head
from .targets import (MarchGrid, distill_targets, points_from_rays, points_from_weights, points_in_occupied,
                      sample_directions)

__all__ = ["Distiller", "JointDistillation", "distill_loss", "evaluate_head", "SEED_OFFSET", "VisibilityHead",
           "config_of_saved_head", "head_from_config", "seeded_head", "load_head", "save_head", "MarchGrid",
           "distill_targets", "points_from_rays", "points_from_weights", "points_in_occupied", "sample_directions"]
