"""The splat density field that the automatic cage is built from (``warpcage.cage_build``).

ρ(x) = Σ_i o_i exp(-½ (x - μ_i)ᵀ Σ_i'⁻¹ (x - μ_i)), truncated at 3σ (Mahalanobis distance² < 9), on the nodes of a
regular grid; float64 throughout, so the field matches a float64 reference. Launched on Warp's CPU device, whose
threads run one after another, so the sums are deterministic.
"""

import warp as wp

#: Squared Mahalanobis distance at which a splat's contribution is cut (3σ).
TRUNCATION_MAHALANOBIS2 = wp.constant(wp.float64(9.0))


@wp.kernel(enable_backward=False)
def splat_density_kernel(
    centre_nodes: wp.array(dtype=wp.vec3i),
    centre_offsets: wp.array(dtype=wp.vec3d),
    precisions: wp.array(dtype=wp.mat33d),
    opacities: wp.array(dtype=wp.float64),
    reaches: wp.array(dtype=wp.vec3i),
    cell: wp.float64,
    field: wp.array3d(dtype=wp.float64),
):
    """Add splat i's truncated Gaussian to the grid nodes of its box.

    The box spans ``reaches[i]`` nodes either side of the node ``centre_nodes[i]`` nearest to the centre, cut to
    the grid; ``centre_offsets[i]`` is that node minus the centre (world units), ``precisions[i]`` = Σ_i'⁻¹
    (world units⁻²), ``cell`` the node spacing. ``field`` is indexed [i, j, k] along x, y, z.
    """
    i = wp.tid()
    node = centre_nodes[i]
    reach = reaches[i]
    offset = centre_offsets[i]
    precision = precisions[i]
    opacity = opacities[i]
    lo = wp.vec3i(wp.max(-reach[0], -node[0]), wp.max(-reach[1], -node[1]), wp.max(-reach[2], -node[2]))
    hi = wp.vec3i(
        wp.min(reach[0], field.shape[0] - 1 - node[0]),
        wp.min(reach[1], field.shape[1] - 1 - node[1]),
        wp.min(reach[2], field.shape[2] - 1 - node[2]),
    )
    for a in range(lo[0], hi[0] + 1):
        for b in range(lo[1], hi[1] + 1):
            for c in range(lo[2], hi[2] + 1):
                d = offset + cell * wp.vec3d(wp.float64(a), wp.float64(b), wp.float64(c))
                mahalanobis2 = wp.dot(d, precision @ d)
                if mahalanobis2 < TRUNCATION_MAHALANOBIS2:
                    weight = opacity * wp.exp(wp.float64(-0.5) * mahalanobis2)
                    wp.atomic_add(field, node[0] + a, node[1] + b, node[2] + c, weight)
