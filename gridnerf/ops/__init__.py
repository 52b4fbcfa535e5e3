"""The only code that launches Warp kernels or touches `wp.from_torch`: one module per kernel family,
mirroring `kernels/` file for file. Everything above calls these functions, never Warp directly; each has a
plain-PyTorch twin in `gridnerf.twins` with the same signature."""
from .composite import composite
from .encoding import sh_dim, sh_encode
from .hashgrid import HashLevel, hashgrid_encode, hashgrid_index, hashgrid_layout, hashgrid_table_grad, level_tensor
from .launch import alloc_output, launch, poisoned_outputs, torch_twins, twins_enabled
from .march import march, march_counts
from .march_contract import march_contract, march_contract_counts
from .mlp import fused_mlp, fused_mlp_fits, fused_mlp_prepare
from .occupancy import build_bitfield, coarsen_bits, decayed_max, level_table, pack_bits, scatter_max, warp_scalar
from .optim import masked_adam
from .trilinear import trilinear, trilinear_grid_grad
from .visibility import head_input_width, head_inputs, visibility_march
