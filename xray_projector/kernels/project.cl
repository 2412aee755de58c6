/* Stage 1: project every vertex onto the detector.
 *
 * Screen coordinates are kept in double: the inclusion test evaluates edge
 * functions on them, and a pixel centre close to a silhouette edge turns a
 * tiny coordinate error into a visible chord error. Projecting once per
 * vertex (not once per triangle corner) gives triangles that share a vertex
 * bit-identical corners, which the watertight rule below relies on.
 *
 * View parameters (one block of VIEW_PARAMS doubles per view):
 *   [0..11]  P relative to the local origin, row-major 3x4
 *   [12..20] M^-1, row-major 3x3 (ray directions)
 *   [21..23] the source relative to the local origin
 *   [24]     sign(det M): turns screen winding into entry/exit
 *   [25]     width + height of the detector: bounds pixel coordinates
 *   [26..28] the view's depth reference relative to the source
 *   [29]     a cylindrical view's column block only: the flat view's u of the column's
 *            line of pixel centres (rasterize.cl, rasterize_columns)
 */

#define VIEW_PARAMS 32

/* Vertex k of the view: static objects' vertices come first and are shared
 * by every view; moving objects' vertices follow, one copy per scene time
 * in the batch, `shift` entries further on for this view. */
inline uint vertex_slot(uint k, uint static_count, uint shift)
{
    return k < static_count ? k : k + shift;
}

/* Screen point of x (relative to the local origin) under the 3x4 matrix p[0..11]; *w its
 * third coordinate. The rasterizer projects with it too (a cylindrical view's columns),
 * so a vertex seen by the same matrix gets the same corner bit for bit. */
inline double2 screen_point(__global const double *p, double3 x, double *w)
{
    *w = p[8] * x.x + p[9] * x.y + p[10] * x.z + p[11];
    double u = (p[0] * x.x + p[1] * x.y + p[2] * x.z + p[3]) / *w;
    double v = (p[4] * x.x + p[5] * x.y + p[6] * x.z + p[7]) / *w;
    return (double2)(u, v);
}

/* View parameters are __global, not __constant: a cylindrical view's column blocks
 * (rasterize.cl) would outgrow a GPU's constant memory (64 KiB) at 256 columns.
 * NDRange (vertices, slots): slot s projects view view_base + s into its own
 * vertex_count entries of `screen`. */
__kernel void project_vertices(__global const double4 *vertices, uint vertex_count, uint static_count,
                               __global const uint4 *draws, __global const double *params, uint view_base,
                               __global double2 *screen)
{
    uint k = get_global_id(0);
    if (k >= vertex_count)
        return;
    uint slot = get_global_id(1), view = view_base + slot;
    __global const double *p = params + view * VIEW_PARAMS;
    double w;
    double2 corner = screen_point(p, vertices[vertex_slot(k, static_count, DRAW_SHIFT(draws[view]))].xyz, &w);
    /* Behind (or on) the plane through the source: no ray reaches it.
     * NaN marks it so the rasterizer can cull or report the triangle. */
    screen[(ulong)slot * vertex_count + k] = w > 0.0 ? corner : (double2)(NAN, NAN);
}
