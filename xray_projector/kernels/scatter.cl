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

// The thickness (mm) of the body along the rays near the one through x: bilinear between the
// cells' centres (their rays), 0 beyond the grid's outer centres.
static float cell_thickness(__global const float4 *emitters, int i, int j, int columns, int lines)
{
    return (i < 0 || j < 0 || i >= columns || j >= lines) ? 0.0f : emitters[j * columns + i].w;
}

static float thickness_at(float3 x, __global const float4 *emitters, const float4 *rows, int cell, int columns,
                          int lines)
{
    const float4 h = (float4)(x, 1.0f);
    const float w = dot(rows[2], h);
    // cell k's centre lies at pixel k * cell + (cell - 1) / 2 (inner cells)
    const float a = (dot(rows[0], h) / w - 0.5f * (float)(cell - 1)) / (float)cell;
    const float b = (dot(rows[1], h) / w - 0.5f * (float)(cell - 1)) / (float)cell;
    const int i = (int)floor(a), j = (int)floor(b);
    const float fa = a - (float)i, fb = b - (float)j;
    return (1.0f - fb) * ((1.0f - fa) * cell_thickness(emitters, i, j, columns, lines)
                          + fa * cell_thickness(emitters, i + 1, j, columns, lines))
         + fb * ((1.0f - fa) * cell_thickness(emitters, i, j + 1, columns, lines)
                 + fa * cell_thickness(emitters, i + 1, j + 1, columns, lines));
}

// Path (mm) from x0, inside the body, towards target until it leaves the body: the body holds the
// points within half the local thickness of the mid-plane (each ray's object centred on it, as the
// emitters are), found by marching MARCH steps and interpolating the crossing.
static float exit_path(float3 x0, float3 target, __global const float4 *emitters, const float4 *rows,
                       float3 centre, float3 normal, float slant, int cell, int columns, int lines)
{
    const float3 step = (target - x0) / (float)MARCH;
    float before = fabs(dot(x0 - centre, normal)) - 0.5f * slant * thickness_at(x0, emitters, rows, cell, columns, lines);
    for (int s = 1; s <= MARCH; ++s) {
        const float3 x = x0 + (float)s * step;
        const float excess = fabs(dot(x - centre, normal)) - 0.5f * slant * thickness_at(x, emitters, rows, cell, columns, lines);
        if (excess >= 0.0f) {
            const float crossing = (float)(s - 1) + fmin(1.0f, fmax(0.0f, -before / (excess - before)));
            return crossing * length(step);
        }
        before = excess;
    }
    return length(target - x0);
}

__kernel void scatter_sum(__global float *out_mean, __global float *out_var,
                          __global const float4 *receivers,   // (Q) cell centres on the detector (xyz), mm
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
                          const float4 source, const float4 e_u, const float4 normal, const float4 centre,
                          const float4 row0, const float4 row1, const float4 row2, // the view's matrix
                          const int cell, const int columns, const int lines,     // the coarse grid
                          const float pixel_area, const float grid_ratio,
                          const uint receivers_count, const uint emitters_count, const uint materials)
{
    const float4 rows[3] = {row0, row1, row2};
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
            const float exit = exit_path(emitters[p].xyz + z * d, target, emitters, rows, centre.xyz, normal.xyz,
                                         dot(d, normal.xyz), cell, columns, lines);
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
