"""Fast passes of the NeRF MLP: fused autograd nodes, native C kernels and AMX tiles.

``field.mlp.kernel`` (:attr:`~nerf.fields.mlp.NeRFFieldOptions.kernel`) picks the pass
(:mod:`.dispatch`). :mod:`.layers` is what every pass knows of the network; :mod:`.fused` the
layer-by-layer pass, :mod:`.tiled` the AMX one; :mod:`.native` calls the C kernels, which
:mod:`.build` compiles and :mod:`.abi` checks against the C file's own ABI declaration. Nothing
here imports :mod:`nerf.fields.mlp`: the field is passed in.
"""
