"""Warp kernels only: no torch, no state. Modules compile lazily on their first launch."""
