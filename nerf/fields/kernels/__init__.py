"""Fast passes of the NeRF MLP: fused autograd nodes, native C kernels and AMX tiles."""
