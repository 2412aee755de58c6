/* The backward pass of the resolve (docs/gradients.md), built only into the
 * gradient program (-DFRAGMENT_TRIANGLE: fragments keep their triangle).
 *
 * Per pixel: sort the list as resolve does, walk it with the same inside
 * counts and ranks, and give every crossing k the weight
 *     w_k = g(owner before k) - g(owner after k),
 * g(o) the output's sensitivity to the path length of o's material at this
 * pixel (cotangent included; 0 for no owner). The crossing's depth moves with
 * the corners of its triangle as dt/dv_i = b_i n / (n . d), with b_i the
 * barycentric coordinates of the crossing, here from the ray's edge
 * determinants, b_i = d . (a_{i+1} x a_{i+2}) / (d . n), a = corner - source,
 * all in double from the vertex buffer. Each node gets one record of the
 * three corners' gradients (9 doubles) and its pixel; the host sums them per
 * vertex in (triangle, pixel) order, so the result does not depend on the
 * order the rasterizer appended fragments.
 */

#ifndef GRADIENT_CAPACITY
#define GRADIENT_CAPACITY 128
#endif
#define COUNTER_GRADIENT_LONG 1 /* pixels with more crossings than GRADIENT_CAPACITY */

/* Shell sort of (key, node) pairs by key. */
inline void sort_pairs(ulong *keys, uint *order, uint n)
{
    const uint gaps[] = {57, 23, 10, 4, 1};
    for (uint g = 0; g < sizeof(gaps) / sizeof(gaps[0]); ++g) {
        uint gap = gaps[g];
        for (uint i = gap; i < n; ++i) {
            ulong key = keys[i];
            uint node = order[i];
            uint j = i;
            while (j >= gap && keys[j - gap] > key) {
                keys[j] = keys[j - gap];
                order[j] = order[j - gap];
                j -= gap;
            }
            keys[j] = key;
            order[j] = node;
        }
    }
}

/* The highest-ranked object with a positive inside count, or NO_OWNER. */
inline uint current_owner(const uint2 *active, uint n_active, __global const uint2 *objects)
{
    uint owner = NO_OWNER, owner_rank = 0;
    for (uint a = 0; a < n_active; ++a) {
        uint rank = objects[active[a].x].y;
        if ((int)active[a].y > 0 && (owner == NO_OWNER || rank > owner_rank)) {
            owner = active[a].x;
            owner_rank = rank;
        }
    }
    return owner;
}

inline double owner_sensitivity(uint owner, __global const uint2 *objects, __global const float *sensitivity,
                                uint pixels_per_view, uint pixel)
{
    return owner == NO_OWNER ? 0.0 : (double)sensitivity[objects[owner].x * pixels_per_view + pixel];
}

/* One crossing's record: weight * dt/dv_i for its three corners. */
inline void write_record(__global double *records, uint node, double weight, double3 d, double3 source,
                         __global const uint4 *triangles, __global const double4 *vertices,
                         uint static_count, uint shift, uint triangle)
{
    __global double *out = records + (ulong)node * 9;
    uint4 tri = triangles[triangle];
    double3 a0 = vertices[vertex_slot(tri.x, static_count, shift)].xyz - source;
    double3 a1 = vertices[vertex_slot(tri.y, static_count, shift)].xyz - source;
    double3 a2 = vertices[vertex_slot(tri.z, static_count, shift)].xyz - source;
    double3 n = cross(a1 - a0, a2 - a0);
    double nd = dot(n, d);
    double3 scale = (nd != 0.0 ? weight / (nd * nd) : 0.0) * n;
    double b0 = dot(d, cross(a1, a2)), b1 = dot(d, cross(a2, a0)), b2 = dot(d, cross(a0, a1));
    double3 g0 = b0 * scale, g1 = b1 * scale, g2 = b2 * scale;
    out[0] = g0.x; out[1] = g0.y; out[2] = g0.z;
    out[3] = g1.x; out[4] = g1.y; out[5] = g1.z;
    out[6] = g2.x; out[7] = g2.y; out[8] = g2.z;
}

__kernel void resolve_gradient(__global const Fragment *nodes, __global const uint *heads,
                               int x0, int y0, int tw, int th, int width, uint pixels_per_view,
                               __constant double *params, __global const uint2 *objects,
                               __global const float *sensitivity,
                               __global const uint4 *triangles, __global const double4 *vertices,
                               uint static_count, uint shift,
                               __global double *records, __global uint *record_pixels,
                               __global uint *counters)
{
    int tx = get_global_id(0), ty = get_global_id(1);
    if (tx >= tw || ty >= th)
        return;
    int i = x0 + tx, j = y0 + ty;
    uint pixel = (uint)(j * width + i);
    uint head = heads[ty * tw + tx];
    ulong keys[GRADIENT_CAPACITY];
    uint order[GRADIENT_CAPACITY];
    uint2 active[GRADIENT_CAPACITY];
    uint n = 0;
    for (uint node = head; node != NULL_NODE; node = nodes[node].next) {
        record_pixels[node] = pixel;
        if (n < GRADIENT_CAPACITY) {
            keys[n] = depth_key(nodes[node].depth, nodes[node].tag);
            order[n] = node;
        }
        ++n;
    }
    if (n > GRADIENT_CAPACITY) {
        atomic_inc(&counters[COUNTER_GRADIENT_LONG]);
        return;
    }
    sort_pairs(keys, order, n);
    double dx = params[12] * i + params[13] * j + params[14];
    double dy = params[15] * i + params[16] * j + params[17];
    double dz = params[18] * i + params[19] * j + params[20];
    double3 d = (double3)(dx, dy, dz) / sqrt(dx * dx + dy * dy + dz * dz);
    double3 source = (double3)(params[21], params[22], params[23]);
    uint n_active = 0;
    uint before = NO_OWNER;
    for (uint k = 0; k < n; ++k) {
        uint tag = (uint)keys[k];
        uint object = tag & OBJECT_MASK;
        uint a = 0;
        while (a < n_active && active[a].x != object)
            ++a;
        if (a == n_active)
            active[n_active++] = (uint2)(object, 0u);
        active[a].y = (uint)((int)active[a].y + ((tag & EXIT_BIT) ? -1 : 1));
        /* the last crossing opens no segment, as in the walk of resolve */
        uint after = k + 1 < n ? current_owner(active, n_active, objects) : NO_OWNER;
        double weight = owner_sensitivity(before, objects, sensitivity, pixels_per_view, pixel)
                      - owner_sensitivity(after, objects, sensitivity, pixels_per_view, pixel);
        write_record(records, order[k], weight, d, source, triangles, vertices, static_count, shift,
                     nodes[order[k]].triangle);
        before = after;
    }
}
