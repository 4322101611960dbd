"""Rendering along rays: samplers, the dense and packed volume renderers, occupancy marching,
carving from masks, and rendering a trained model (:mod:`nerf.render.image`).

The discrete renderer is pure functions (:mod:`nerf.render.dense`): ``alpha = 1 - exp(-sigma
delta)``, ``T_i = exp(-sum_{j<i} sigma_j delta_j)``, ``w_i = T_i alpha_i``, ``C = sum w_i c_i``.
"""
