"""The plain-PyTorch twin of each kernel family, mirroring `kernels/` file for file, with the signatures of
`gridnerf.ops`. An oracle must not use what it checks: nothing here imports `gridnerf.ops`."""
from .composite import composite_torch
from .encoding import sh_dim, sh_encode_torch
from .hashgrid import HashLevel, hashgrid_encode_torch, hashgrid_index_torch, hashgrid_layout, level_tensor
from .march import march_torch
from .march_contract import march_contract_torch
from .mlp import fused_mlp_torch
from .occupancy import (build_bitfield_torch, cell_of_points_torch, coarsen_bits_torch, decayed_max_torch,
                        pack_bits_torch, pack_bool_bits, scatter_max_torch, unpack_bits_torch)
from .optim import masked_adam_torch
from .trilinear import trilinear_torch
from .visibility import (box_chord, box_exit, constant_chord_closed_form, fourier_encode, head_forward_torch,
                         head_inputs_torch, head_probe_torch, march_density_fn, sphere_chord,
                         visibility_march_torch)
