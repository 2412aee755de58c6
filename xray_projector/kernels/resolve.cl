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

__kernel void resolve(__global const Fragment *nodes, __global const uint *heads,
                      int x0, int y0, int tw, int th, int width, uint pixels_per_view,
                      uint view, __global const uint2 *objects, __constant float *mu,
                      uint material_count, float i0,
                      __global float *line_integral, __global float *intensity, int want_intensity,
                      __global float *paths, int want_paths,
                      __global ulong *scratch, uint scratch_capacity,
                      __global uint *counters_all)
{
    int tx = get_global_id(0), ty = get_global_id(1);
    if (tx >= tw || ty >= th)
        return;
    __global uint *counters = counters_all + view * COUNTERS_PER_VIEW;
    uint pixel = (uint)((y0 + ty) * width + (x0 + tx));
    uint out = view * pixels_per_view + pixel;
    __global float *view_paths = paths + (ulong)view * material_count * pixels_per_view;
    if (want_paths)
        for (uint m = 0; m < material_count; ++m)
            view_paths[m * pixels_per_view + pixel] = 0.0f;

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
                                         pixels_per_view, pixel, want_paths, &unpaired);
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
                                        pixels_per_view, pixel, want_paths, &unpaired);
    }
    if (unpaired)
        atomic_inc(&counters[COUNTER_UNPAIRED]);
    line_integral[out] = integral;
    if (want_intensity)
        intensity[out] = i0 * exp(-integral);
}
