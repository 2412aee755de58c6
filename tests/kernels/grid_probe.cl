// tests/test_grid.py: kernels/grid.cl's strip_transmission at given photons, one work item each.
#include "grid.cl"

__kernel void grid_probe(__global float *out, __global const float4 *photons, const float4 strips)
{
    const uint i = get_global_id(0);
    const float4 p = photons[i];  // tan_across, secant, mu_strip, mu_space
    out[i] = strip_transmission(p.x, p.y, p.z, p.w, strips.xyz);
}
