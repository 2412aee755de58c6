/* Stage 3: turn every pixel's list of crossings into path lengths.
 *
 * Per pixel: gather the list, sort it by (depth, object, entry before exit),
 * walk it with an inside count per object, give each segment to the object
 * of highest rank (priority, then scene order; ranks are unique, so the
 * result does not depend on the order the rasterizer appended fragments),
 * and accumulate sum(mu * L) and, on request, per-material lengths.
 *
 * Lists up to PRIVATE_CAPACITY crossings are sorted in private memory.
 * Longer ones reserve room in a global scratch pool; if the pool is too small
 * the pixel is left out and counted, and the host re-runs the view with a
 * bigger pool. No list is ever truncated.
 */

#ifndef PRIVATE_CAPACITY
#define PRIVATE_CAPACITY 64
#endif
#define NO_OWNER 0xffffffffu

/* Floats as unsigned integers that sort in the same order, so a crossing
 * becomes one 64-bit key: depth in the high half, tag in the low half. */
inline ulong depth_key(float depth, uint tag)
{
    uint bits = as_uint(depth);
    bits = (bits & 0x80000000u) ? ~bits : (bits | 0x80000000u);
    return ((ulong)bits << 32) | tag;
}

inline float key_depth(ulong key)
{
    uint bits = (uint)(key >> 32);
    bits = (bits & 0x80000000u) ? (bits & 0x7fffffffu) : ~bits;
    return as_float(bits);
}

/* Volumes (compute/shapes/volume.py, compute/opencl/volumes.py). An object whose
 * material index has VOLUME_BIT set is a voxel volume (the rest of the index
 * numbers it): its box is drawn like a mesh, and a segment it owns is integrated
 * through its voxels instead of taking one mu. Per volume, VOLUME_FLOATS floats:
 * [0..11] local world mm -> continuous voxel index (3 x 4 rows), [12] the
 * marching step (mm), [13] scale_a, [14] offset_a, [15] scale_b; VOLUME_UINTS
 * uints: voxel counts (ni, nj, nk), the first voxel's offset in the data,
 * material_a, material_b (NO_MATERIAL: none). A segment of length L over which
 * the values integrate to V adds scale_a V + offset_a L mm of material_a and
 * scale_b V of material_b (HU: water and air; mu: its material). */
#define VOLUME_BIT 0x80000000u
#define NO_MATERIAL 0xffffffffu
#define VOLUME_FLOATS 16
#define VOLUME_UINTS 8

typedef struct {
    __global const float *params;
    __global const uint *dims;
    __global const float *data;
    __constant double *view;  /* the view's parameters and the pixel: its ray (pixel_ray) */
    int i, j;
} VolumeSet;

/* Trilinear interpolation between voxel centres, the value of the nearest face
 * voxel beyond them: the volume fills its box up to the outer voxel faces. */
inline float trilinear(__global const float *data, __global const uint *n, float3 q)
{
    q = clamp(q, (float3)(0.0f), (float3)((float)(n[0] - 1), (float)(n[1] - 1), (float)(n[2] - 1)));
    float3 base = floor(q);
    float3 f = q - base;
    uint i0 = (uint)base.x, j0 = (uint)base.y, k0 = (uint)base.z;
    uint i1 = min(i0 + 1, n[0] - 1), j1 = min(j0 + 1, n[1] - 1), k1 = min(k0 + 1, n[2] - 1);
    ulong nj = n[1], nk = n[2];
#define VOXEL(i, j, k) data[((ulong)(i) * nj + (j)) * nk + (k)]
    float c00 = mix(VOXEL(i0, j0, k0), VOXEL(i0, j0, k1), f.z), c01 = mix(VOXEL(i0, j1, k0), VOXEL(i0, j1, k1), f.z);
    float c10 = mix(VOXEL(i1, j0, k0), VOXEL(i1, j0, k1), f.z), c11 = mix(VOXEL(i1, j1, k0), VOXEL(i1, j1, k1), f.z);
#undef VOXEL
    return mix(mix(c00, c01, f.y), mix(c10, c11, f.y), f.x);
}

/* mu * L of the ray's segment from depth s0 to s1 through `volume`, by the
 * midpoint rule on equal steps no longer than the volume's marching step;
 * adds its path lengths to `paths`. */
inline float volume_segment(const VolumeSet *v, uint volume, float s0, float s1, __constant float *mu,
                            __global float *paths, uint material_stride, uint pixel, int want_paths)
{
    __global const float *m = v->params + volume * VOLUME_FLOATS;
    __global const uint *n = v->dims + volume * VOLUME_UINTS;
    float3 row0 = (float3)(m[0], m[1], m[2]), row1 = (float3)(m[4], m[5], m[6]), row2 = (float3)(m[8], m[9], m[10]);
    /* The ray is worked out here, not per pixel: most pixels have no volume segment, and
     * on a CPU the per-pixel ray was half of a mesh scene's resolve stage. */
    double3 ray_dir, ray_foot;
    pixel_ray(v->view, v->i, v->j, &ray_dir, &ray_foot);
    float3 foot = convert_float3(ray_foot), dir = convert_float3(ray_dir);
    float3 q0 = (float3)(dot(row0, foot) + m[3], dot(row1, foot) + m[7], dot(row2, foot) + m[11]);
    float3 dq = (float3)(dot(row0, dir), dot(row1, dir), dot(row2, dir));
    float length = s1 - s0;
    uint steps = max(1u, (uint)ceil(length / m[12]));
    float h = length / (float)steps;
    float sum = 0.0f;
    for (uint k = 0; k < steps; ++k)
        sum += trilinear(v->data + n[3], n, q0 + (s0 + ((float)k + 0.5f) * h) * dq);
    float values = sum * h;
    float path_a = m[13] * values + m[14] * length;
    float integral = mu[n[4]] * path_a;
    if (want_paths)
        paths[n[4] * material_stride + pixel] += path_a;
    if (n[5] != NO_MATERIAL) {
        float path_b = m[15] * values;
        integral += mu[n[5]] * path_b;
        if (want_paths)
            paths[n[5] * material_stride + pixel] += path_b;
    }
    return integral;
}

#define SPACE __private
#define WITH_SPACE(name) name##_private
#include "resolve_list.h"
#undef SPACE
#undef WITH_SPACE

#define SPACE __global
#define WITH_SPACE(name) name##_global
#include "resolve_list.h"
#undef SPACE
#undef WITH_SPACE

/* NDRange (columns, rows, slots): slot s resolves view view_base + s from its regions of
 * the launch's heads (tw * th), nodes (capacity) and scratch (scratch_capacity) (fragments.h). */
__kernel void resolve(__global const Fragment *nodes, uint capacity, __global const uint *heads,
                      int x0, int y0, int tw, int th, int width, uint pixels_per_view,
                      uint view_base, __global const uint2 *objects, __constant float *mu,
                      uint material_count, float i0,
                      __global float *line_integral, __global float *intensity, int want_intensity,
                      __global float *paths, int want_paths,
                      __global ulong *scratch, uint scratch_capacity,
                      __global uint *counters_all, __constant double *params,
                      __global const float *volume_params, __global const uint *volume_dims,
                      __global const float *volume_data)
{
    int tx = get_global_id(0), ty = get_global_id(1);
    if (tx >= tw || ty >= th)
        return;
    uint slot = get_global_id(2), view = view_base + slot;
    nodes += (ulong)slot * capacity;
    heads += (ulong)slot * (uint)(tw * th);
    scratch += (ulong)slot * scratch_capacity;
    __global uint *counters = counters_all + view * COUNTERS_PER_VIEW;
    uint pixel = (uint)((y0 + ty) * width + (x0 + tx));
    uint out = view * pixels_per_view + pixel;
    __global float *view_paths = paths + (ulong)view * material_count * pixels_per_view;
    if (want_paths)
        for (uint m = 0; m < material_count; ++m)
            view_paths[m * pixels_per_view + pixel] = 0.0f;

    VolumeSet volumes = {volume_params, volume_dims, volume_data, params + view * VIEW_PARAMS, x0 + tx, y0 + ty};

    uint head = heads[ty * tw + tx];
    uint n = 0;
    for (uint node = head; node != NULL_NODE; node = nodes[node].next)
        ++n;

    float integral = 0.0f;
    bool unpaired = false;
    if (n == 0) {
        /* empty pixel: nothing to sort */
    } else if (n <= PRIVATE_CAPACITY) {
        ulong keys[PRIVATE_CAPACITY];
        uint2 active[PRIVATE_CAPACITY];
        uint k = 0;
        for (uint node = head; node != NULL_NODE; node = nodes[node].next)
            keys[k++] = depth_key(nodes[node].depth, nodes[node].tag);
        sort_keys_private(keys, n);
        integral = walk_segments_private(keys, active, n, objects, mu, view_paths,
                                         pixels_per_view, pixel, want_paths, &volumes, &unpaired);
    } else {
        uint base = atomic_add(&counters[COUNTER_SCRATCH], 2 * n);
        if (base + 2 * n > scratch_capacity || base + 2 * n < base) {
            line_integral[out] = NAN; /* the host sees the counter and re-runs */
            return;
        }
        __global ulong *keys = scratch + base;
        __global uint2 *active = (__global uint2 *)(scratch + base + n);
        uint k = 0;
        for (uint node = head; node != NULL_NODE; node = nodes[node].next)
            keys[k++] = depth_key(nodes[node].depth, nodes[node].tag);
        sort_keys_global(keys, n);
        integral = walk_segments_global(keys, active, n, objects, mu, view_paths,
                                        pixels_per_view, pixel, want_paths, &volumes, &unpaired);
    }
    if (unpaired)
        atomic_inc(&counters[COUNTER_UNPAIRED]);
    line_integral[out] = integral;
    if (want_intensity)
        intensity[out] = i0 * exp(-integral);
}
