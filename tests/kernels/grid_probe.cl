// tests/test_grid.py: kernels/grid.cl's strip_pieces and strip_pass at given photons, one work item each.
#include "grid.cl"

__kernel void grid_probe(__global float *out, __global const float4 *photons, const float4 strips)
{
    const uint i = get_global_id(0);
    const float4 p = photons[i];  // tan_across, secant, mu_strip, mu_space
    const StripPieces pieces = strip_pieces(p.x, strips.xyz);
    out[i] = strip_pass(&pieces, p.y, p.z, p.w, strips.xyz);
}
