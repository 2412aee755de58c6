// Scatter estimate (compute/physics/scatter.py has the model, compute/opencl/scatter.py the
// host half): one work item per receiving cell sums the scatter of every emitting cell's
// primary ray at DEPTHS depths and ENERGY groups into its pixel's solid angle.
// Tables over the scattering angle are sampled at uniform steps of sin(theta / 2) on [0, 1]
// (COS samples, physics/scatter.py's cos_grid), read linearly.

static float table(__global const float *row, float position)
{
    const int c = min((int)position, COS - 2);
    const float f = position - (float)c;
    return row[c] + f * (row[c + 1] - row[c]);
}

__kernel void scatter_sum(__global float *out_mean, __global float *out_var,
                          __global const float4 *receivers,   // (Q) cell centres on the detector (xyz), mm, thickness there (w)
                          __global const float4 *emitters,    // (P) slab entry point (xyz) and thickness (w)
                          __global const float4 *directions,  // (P) primary ray direction (xyz), photons (w)
                          __global const float *fractions,    // (P, M) L_m / T
                          __global const float *mu_mix,       // (P, B) the cell's mixed attenuation
                          __global const float *incoherent,   // (M, B, COS)
                          __global const float *coherent,     // (M, B, COS)
                          __global const float *mu_compton,   // (M, B, COS)
                          __global const float *response,     // (2, B, COS) Compton photons
                          __global const float *response_coh, // (2, B)
                          __global const float *spectrum,     // (B) photon fractions
                          __global const float *depths,       // (2, K) Gauss nodes and weights on [0, 1]
                          const float4 source, const float4 e_u, const float4 normal,
                          const float pixel_area, const float grid_ratio,
                          const uint receivers_count, const uint emitters_count, const uint materials)
{
    const uint q = get_global_id(0);
    if (q >= receivers_count)
        return;
    const float3 target = receivers[q].xyz;
    const float3 focal = normalize(target - source.xyz);
    const float focal_tan = dot(focal, e_u.xyz) / dot(focal, normal.xyz);
    float mean = 0.0f, var = 0.0f;
    for (uint p = 0; p < emitters_count; ++p) {
        const float thickness = emitters[p].w;
        if (thickness <= 0.0f)
            continue;
        const float3 d = directions[p].xyz;
        for (int k = 0; k < DEPTHS; ++k) {
            const float z = depths[k] * thickness;
            const float3 offset = target - (emitters[p].xyz + z * d);
            const float r2 = dot(offset, offset);
            const float3 towards = offset * rsqrt(r2);
            const float cos_theta = dot(towards, d);
            const float cos_in = dot(towards, normal.xyz);
            if (cos_theta <= 1e-3f || cos_in <= 0.0f)
                continue;  // backwards: the slab sends it away from the detector
            float pass = 1.0f;
            if (grid_ratio > 0.0f)
                pass = fmax(0.0f, 1.0f - grid_ratio * fabs(dot(towards, e_u.xyz) / cos_in - focal_tan));
            const float geometric = directions[p].w * depths[DEPTHS + k] * thickness * pixel_area * cos_in / r2 * pass;
            if (geometric <= 0.0f)
                continue;
            // The body's exit surface along the scattered ray: halfway between the emitter's and the
            // receiver's (each ray's object centred on the mid-plane), so a photon scattered in a thin
            // edge towards a thick centre crosses the centre's back half.
            const float exit = fmax(0.0f, 0.25f * (thickness + receivers[q].w) - (z - 0.5f * thickness)) / cos_theta;
            const float position = sqrt(fmax(0.0f, 0.5f * (1.0f - cos_theta))) * (float)(COS - 1);
            for (int b = 0; b < ENERGY; ++b) {
                float incoh = 0.0f, coh = 0.0f, mu_after = 0.0f;
                for (uint m = 0; m < materials; ++m) {
                    const float w = fractions[p * materials + m];
                    const uint row = (m * ENERGY + b) * COS;
                    incoh += w * table(incoherent + row, position);
                    coh += w * table(coherent + row, position);
                    mu_after += w * table(mu_compton + row, position);
                }
                const float mu = mu_mix[p * ENERGY + b];
                const float arriving = spectrum[b] * geometric * exp(-mu * z);
                const float compton = arriving * incoh * exp(-mu_after * exit);
                const float rayleigh = arriving * coh * exp(-mu * exit);
                mean += compton * table(response + b * COS, position) + rayleigh * response_coh[b];
                var += compton * table(response + (ENERGY + b) * COS, position) + rayleigh * response_coh[ENERGY + b];
            }
        }
    }
    out_mean[q] = mean;
    out_var[q] = var;
}
