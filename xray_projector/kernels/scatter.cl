// Scatter estimate (compute/physics/scatter.py has the model, compute/opencl/scatter.py the
// host half): one work group of LANES items per receiving cell sums the scatter of every emitting
// cell's primary ray at DEPTHS depths and ENERGY groups into its pixel's solid angle, each lane
// every LANES-th emitter (a GPU needs them: one item per cell fills few of its cores).
// Tables over the scattering angle are sampled at uniform steps of sin(theta / 2) on [0, 1]
// (COS samples, physics/scatter.py's cos_grid), read linearly.

static float table(__global const float *row, float position)
{
    const int c = min((int)position, COS - 2);
    const float f = position - (float)c;
    return row[c] + f * (row[c + 1] - row[c]);
}

// The work group's lanes' sums added up (LANES a power of two); lane 0 has them.
static void add_lanes(__local float *mean, __local float *var)
{
    const uint lane = get_local_id(0);
    for (uint apart = LANES / 2; apart > 0; apart >>= 1) {
        barrier(CLK_LOCAL_MEM_FENCE);
        if (lane < apart) {
            mean[lane] += mean[lane + apart];
            var[lane] += var[lane + apart];
        }
    }
}

// The body is what the cells' rays cross: cell c holds its material from depth a to depth b
// (mm from the source along its ray, its first and last crossings) at density rho = T / (b - a).
// A point between the rays takes the cells' densities at its own distance from the source,
// bilinear between the cells' centres (their rays), 0 beyond the grid's outer centres.

// Cell (i, j)'s density over the radial interval [r0, r1]: the share of it inside [a, b] times rho.
static float cell_density(__global const float4 *spans, int i, int j, int columns, int lines, float r0, float r1)
{
    if (i < 0 || j < 0 || i >= columns || j >= lines)
        return 0.0f;
    const float4 c = spans[j * columns + i];
    const float lo = fmin(r0, r1), hi = fmax(r0, r1);
    if (hi - lo < 1e-4f)
        return (lo >= c.x && lo <= c.y) ? c.z : 0.0f;
    return c.z * fmax(0.0f, fmin(hi, c.y) - fmax(lo, c.x)) / (hi - lo);
}

// The body's density along a step from distance r0 to r1 of the source, at the cells about x.
static float density_at(float3 x, float r0, float r1, __global const float4 *spans, const float4 *rows, int cell,
                        int columns, int lines)
{
    const float4 h = (float4)(x, 1.0f);
    const float w = dot(rows[2], h);
    // cell k's centre lies at pixel k * cell + (cell - 1) / 2 (inner cells)
    const float a = (dot(rows[0], h) / w - 0.5f * (float)(cell - 1)) / (float)cell;
    const float b = (dot(rows[1], h) / w - 0.5f * (float)(cell - 1)) / (float)cell;
    const int i = (int)floor(a), j = (int)floor(b);
    const float fa = a - (float)i, fb = b - (float)j;
    return (1.0f - fb) * ((1.0f - fa) * cell_density(spans, i, j, columns, lines, r0, r1)
                          + fa * cell_density(spans, i + 1, j, columns, lines, r0, r1))
         + fb * ((1.0f - fa) * cell_density(spans, i, j + 1, columns, lines, r0, r1)
                 + fa * cell_density(spans, i + 1, j + 1, columns, lines, r0, r1));
}

// Length (mm at full density) of body that a photon from x0 towards target crosses, up to where
// it leaves the objects' box [low, high]: steps of at most STEP_MM (at most MARCH of them), each
// step's radial extent taken against the cells' crossings, so that the faces the cells' rays cross
// are placed within the step and a step may be long.
static float exit_path(float3 x0, float3 target, float3 source, float3 low, float3 high,
                       __global const float4 *spans, const float4 *rows, int cell, int columns, int lines)
{
    const float3 u = normalize(target - x0);
    const float3 bound = (select(low, high, isgreater(u, (float3)(0.0f))) - x0)
                         / select(u, (float3)(1e-12f), isless(fabs(u), (float3)(1e-12f)));
    const float reach = fmax(0.0f, fmin(fmin(bound.x, bound.y), fmin(bound.z, length(target - x0))));
    const int steps = clamp((int)ceil(reach / STEP_MM), 1, MARCH);
    const float step = reach / (float)steps;
    float before = length(x0 - source), crossed = 0.0f;
    for (int s = 0; s < steps; ++s) {
        const float after = length(x0 + (float)(s + 1) * step * u - source);
        crossed += step * density_at(x0 + ((float)s + 0.5f) * step * u, before, after, spans, rows, cell, columns,
                                     lines);
        before = after;
    }
    return crossed;
}

__kernel void scatter_sum(__global float *out_mean, __global float *out_var,
                          __global const float4 *receivers,   // (Q) cell centres on the detector (xyz), mm
                          __global const float4 *spans,       // (P) first and last crossing, density rho
                          __global const float4 *directions,  // (P) primary ray direction (xyz), photons (w)
                          __global const float *fractions,    // (P, M) L_m / T
                          __global const float *mu_mix,       // (P, B) the cell's mixture's attenuation
                          __global const float *incoherent,   // (M, B, COS)
                          __global const float *coherent,     // (M, B, COS)
                          __global const float *mu_compton,   // (M, B, COS)
                          __global const float *response,     // (2, B, COS) Compton photons
                          __global const float *response_coh, // (2, B)
                          __global const float *spectrum,     // (B) photon fractions
                          __global const float *depths,       // (2, K) Gauss nodes and weights on [0, 1]
                          __global const float *grid_mu,      // penetrable strips: (2, B, COS) strip, interspace
                                                              // mu at the Compton energy, then (2, B) at E_b
                          const float4 source, const float4 e_u, const float4 normal,
                          const float4 low, const float4 high,                    // the objects' box
                          const float4 row0, const float4 row1, const float4 row2, // the view's matrix
                          const int cell, const int columns, const int lines,     // the coarse grid
                          const float pixel_area,
                          const float4 grid,  // ratio, then the strips' pitch, thickness, height (0: opaque)
                          const uint emitters_count, const uint materials)
{
    const float4 rows[3] = {row0, row1, row2};
    const uint q = get_group_id(0), lane = get_local_id(0);
    const float3 target = receivers[q].xyz;
    const float3 focal = normalize(target - source.xyz);
    const float focal_tan = dot(focal, e_u.xyz) / dot(focal, normal.xyz);
    float mean = 0.0f, var = 0.0f;
    for (uint p = lane; p < emitters_count; p += LANES) {
        const float4 span = spans[p];
        if (span.z <= 0.0f)
            continue;
        const float3 d = directions[p].xyz;
        const float reach = span.y - span.x;
        for (int k = 0; k < DEPTHS; ++k) {
            const float z = depths[k] * reach;  // from the first crossing
            const float3 at = source.xyz + (span.x + z) * d;
            const float3 offset = target - at;
            const float r2 = dot(offset, offset);
            const float3 towards = offset * rsqrt(r2);
            const float cos_theta = dot(towards, d);
            const float cos_in = dot(towards, normal.xyz);
            if (cos_theta <= 1e-3f || cos_in <= 0.0f)
                continue;  // backwards: the slab sends it away from the detector
            float pass = 1.0f;
            const float tan_across = dot(towards, e_u.xyz) / cos_in - focal_tan;
            if (grid.x > 0.0f && grid.z <= 0.0f)  // opaque strips
                pass = fmax(0.0f, 1.0f - grid.x * fabs(tan_across));
            StripPieces pieces;  // penetrable strips: the pitch's pieces of this direction, for every energy
            if (grid.z > 0.0f)
                pieces = strip_pieces(tan_across, grid.yzw);
            const float secant = 1.0f / dot(towards, focal);
            const float geometric = directions[p].w * depths[DEPTHS + k] * reach * span.z * pixel_area * cos_in / r2 * pass;
            if (geometric <= 0.0f)
                continue;
            const float exit = exit_path(at, target, source.xyz, low.xyz, high.xyz, spans, rows, cell, columns, lines);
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
                const float arriving = spectrum[b] * geometric * exp(-mu * span.z * z);
                float compton = arriving * incoh * exp(-mu_after * exit);
                float rayleigh = arriving * coh * exp(-mu * exit);
                if (grid.z > 0.0f) {  // penetrable strips, each photon at its energy
                    const uint coherent_mu = 2 * ENERGY * COS + b;
                    compton *= strip_pass(&pieces, secant, table(grid_mu + b * COS, position),
                                          table(grid_mu + (ENERGY + b) * COS, position), grid.yzw);
                    rayleigh *= strip_pass(&pieces, secant, grid_mu[coherent_mu], grid_mu[coherent_mu + ENERGY],
                                           grid.yzw);
                }
                mean += compton * table(response + b * COS, position) + rayleigh * response_coh[b];
                var += compton * table(response + (ENERGY + b) * COS, position) + rayleigh * response_coh[ENERGY + b];
            }
        }
    }
    __local float lane_mean[LANES], lane_var[LANES];
    lane_mean[lane] = mean;
    lane_var[lane] = var;
    add_lanes(lane_mean, lane_var);
    if (lane == 0) {
        out_mean[q] = lane_mean[0];
        out_var[q] = lane_var[0];
    }
}

// Multiple scatter's profiles: each emitting cell's photons per mm^2 at the rings, the kernels
// (ENERGY, T, G, L, 2, rings; physics/multiple_scatter.py's grid_kernels) trilinear in its water
// thickness (per group), gap and lateral radius (emitter_brackets: the lower indices and the upper's
// weights), weighted by the photons it carries per group and summed over the groups. One work item
// per (mean or variance and ring, emitter).
__kernel void multiple_profiles(__global float *profiles,           // (2, P, rings)
                                __global const float *kernels,      // (ENERGY, T, G, L, 2, rings)
                                __global const int *thickness_at,   // (P, ENERGY) lower index along T
                                __global const float *thickness_f,  // (P, ENERGY) the upper one's weight
                                __global const int *gap_at, __global const float *gap_f,          // (P)
                                __global const int *lateral_at, __global const float *lateral_f,  // (P)
                                __global const float *weights,      // (P, ENERGY) photons per group
                                const int gaps, const int laterals, const int thicknesses, const int rings)
{
    const uint k = get_global_id(0), p = get_global_id(1), emitters = get_global_size(1);
    const int along_l = 2 * rings, along_g = laterals * along_l, along_t = gaps * along_g;
    const float fg = gap_f[p], fl = lateral_f[p];
    const int corner = gap_at[p] * along_g + lateral_at[p] * along_l + (int)k;
    float sum = 0.0f;
    for (int b = 0; b < ENERGY; ++b) {
        const float ft = thickness_f[p * ENERGY + b];
        __global const float *at = kernels + (b * thicknesses + thickness_at[p * ENERGY + b]) * along_t + corner;
        float value[2];
        for (int t = 0; t < 2; ++t) {
            __global const float *c = at + t * along_t;
            value[t] = (1.0f - fg) * ((1.0f - fl) * c[0] + fl * c[along_l])
                       + fg * ((1.0f - fl) * c[along_g] + fl * c[along_g + along_l]);
        }
        sum += weights[p * ENERGY + b] * ((1.0f - ft) * value[0] + ft * value[1]);
    }
    profiles[((k / rings) * emitters + p) * rings + k % rings] = sum;
}

// Multiple scatter (compute/physics/multiple_scatter.py makes each emitting cell's profile at the
// rings' radii): every receiving cell adds each emitter's profile, linear between the radii (the
// end values beyond them), at its distance from the emitter's point on the detector.
__kernel void multiple_sum(__global float *out_mean, __global float *out_var,
                           __global const float4 *receivers, // (Q) cells' points on the detector, mm
                           __global const float4 *emitters,  // (P) the emitting cells' points, the same frame
                           __global const float *profiles,   // (2, P, rings) mean, variance weights per mm^2
                           __global const float *radii,      // (rings) increasing, mm
                           const uint receivers_count, const uint emitters_count, const int rings,
                           const float pixel_area)
{
    const uint q = get_global_id(0);
    if (q >= receivers_count)
        return;
    const float3 target = receivers[q].xyz;
    const float first = radii[0], last = radii[rings - 1];
    float mean = 0.0f, var = 0.0f;
    for (uint p = 0; p < emitters_count; ++p) {
        const float r = clamp(distance(target, emitters[p].xyz), first, last);
        int upper = 1, top = rings - 1;  // bisect for the first radius above r (the last where none is)
        while (upper < top) {
            const int middle = (upper + top) / 2;
            if (radii[middle] <= r)
                upper = middle + 1;
            else
                top = middle;
        }
        const float f = (r - radii[upper - 1]) / (radii[upper] - radii[upper - 1]);
        __global const float *m = profiles + p * rings, *v = profiles + (emitters_count + p) * rings;
        mean += (1.0f - f) * m[upper - 1] + f * m[upper];
        var += (1.0f - f) * v[upper - 1] + f * v[upper];
    }
    out_mean[q] += pixel_area * mean;
    out_var[q] += pixel_area * var;
}
