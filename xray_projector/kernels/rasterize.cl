/* Stage 2: draw every triangle into the append buffer.
 *
 * One work-item per triangle visits the rows of the triangle's bounding box
 * (clipped to the current tile) and appends a fragment for each centre inside
 * it, row by row (row_span: the covered centres of a row form an interval).
 *
 * Watertight inclusion: each edge function is evaluated with its two end
 * points in a canonical (lexicographic) order, so the two triangles sharing
 * an edge compute the very same double and see it with opposite signs. A
 * centre on an edge (value 0, up to rounding: below) goes to the triangle whose
 * interior lies towards +x (then +y): the same as nudging every ray by an
 * infinitesimal step in that direction, which a closed mesh crosses an even
 * number of times with alternating entry and exit. Hence no centre is
 * counted twice or missed, and zero-area triangles (which the nudged ray never
 * crosses) are skipped without breaking the pairing.
 *
 * Rays in a face plane through the source (a box resting on the orbit plane,
 * seen by the detector row in that plane): that face projects to a line, but
 * rounding in the projected corners makes it a sliver whose depth is
 * meaningless, and its neighbours' edges miss the row by rounding, each to
 * its own side. So an edge value within rounding of zero (edge_tolerance)
 * counts as zero, and an edge flatter than FLAT_SLOPE counts as horizontal
 * in the tie: every edge of that plane then takes the same tie decision,
 * the sliver none of the pixels (the interior normals of a triangle cannot
 * all point along the nudge), and the ray gets the path length of a ray
 * nudged to one side of the plane (docs/projector.md).
 *
 * Depth: an exact ray-plane intersection per pixel, measured from the foot
 * on the ray of the view's depth reference (the centre of the objects the
 * view draws), so the numbers stay near the object size (not the 800 mm
 * source distance, nor the distance to an object outside the view) and keep
 * their digits. Linear interpolation of depth in screen space would
 * be wrong under perspective.
 */

typedef struct {
    double2 a, b, c;     /* screen corners */
    double orient;       /* +1 or -1: winding on screen */
    double3 tolerance;   /* per edge (ab, bc, ca): values this small count as 0 */
    int i0, i1, j0, j1;  /* pixel bounding box, clipped to the tile */
    double3 A, B, C;     /* corners relative to the local origin (mm) */
    uint tag;            /* object | EXIT_BIT */
#ifdef FRAGMENT_TRIANGLE
    uint index;          /* in the triangle buffer: the gradient program's fragments keep it */
#endif
} Triangle;

/* PoCL 3.0, the CPU runtime, calls this file's helpers and the built-ins fabs, fmin, fmax,
 * ceil, floor and isnan out of line: per triangle those calls cost more than the arithmetic
 * around them (the rasterize stage took about twice as long). So the helpers are inlined
 * (GPU compilers do so anyway) and the per-triangle set-up and the inclusion test use the
 * replacements below. They equal the built-ins on the values they get here: NaN corners
 * are refused before any of them, and where a min or max may get +0 and -0 the next step
 * (a sum with a margin, an integer conversion) maps both to the same value. */
#define INLINE inline __attribute__((always_inline))
INLINE double abs_d(double x) { return as_double(as_ulong(x) & 0x7fffffffffffffffUL); }
INLINE double max_d(double a, double b) { return a < b ? b : a; }
INLINE double min_d(double a, double b) { return b < a ? b : a; }
/* ceil and floor to int of a value already clipped to the tile's range (plus one). */
INLINE int ceil_int(double x) { int k = (int)x; return k + ((double)k < x); }
INLINE int floor_int(double x) { int k = (int)x; return k - ((double)k > x); }

/* Edge function of a->b at p, evaluated with the end points in canonical order
 * and returned for the a->b direction. */
INLINE double edge_value(double2 a, double2 b, double px, double py)
{
    bool swap = (a.x > b.x) || (a.x == b.x && a.y > b.y);
    double2 p0 = swap ? b : a;
    double2 p1 = swap ? a : b;
    double e = (p1.x - p0.x) * (py - p0.y) - (p1.y - p0.y) * (px - p0.x);
    return swap ? -e : e;
}

/* Relative size of rounding in edge values: about 4000 times the error of
 * projecting a corner and evaluating the edge function, and still far below
 * any distance a real pixel centre keeps from a real edge (1e-9 pixel). */
#define EDGE_ROUNDING 0x1p-40
/* Edges flatter than this are horizontal for the tie rule: rounding tilts
 * the edges of a face plane seen along a detector row by about 1e-15. */
#define FLAT_SLOPE 0x1p-30

/* Edge values of a->b below this count as 0. Symmetric in a and b, so both
 * triangles of an edge agree; `span` bounds the pixel coordinates. */
INLINE double edge_tolerance(double2 a, double2 b, double span)
{
    double reach = max_d(max_d(abs_d(a.x), abs_d(a.y)), max_d(abs_d(b.x), abs_d(b.y)));
    return EDGE_ROUNDING * (abs_d(b.x - a.x) + abs_d(b.y - a.y)) * (1.0 + reach + span);
}

/* The tie of edge a->b, the same for every centre on it: does the interior
 * normal of the edge (pointing into the triangle) point towards +x, or
 * along the edge's normal towards +y for a horizontal edge? */
INLINE bool edge_tie(double2 a, double2 b, double orient)
{
    double dy = b.y - a.y;
    double dx = b.x - a.x;
    double nx = abs_d(dy) <= FLAT_SLOPE * abs_d(dx) ? 0.0 : -dy * orient;
    double ny = dx * orient;
    return nx > 0.0 || (nx == 0.0 && ny > 0.0);
}

/* `tolerance` is the edge's, worked out once per triangle: evaluated per
 * pixel it made the rasterize stage 40% slower on PoCL. */
INLINE bool inside_edge(double2 a, double2 b, double orient, double tolerance, double px, double py)
{
    double side = edge_value(a, b, px, py) * orient;
    if (abs_d(side) > tolerance)
        return side > 0.0;
    return edge_tie(a, b, orient);
}

INLINE bool covers(const Triangle *t, int i, int j)
{
    double px = (double)i, py = (double)j;
    return inside_edge(t->a, t->b, t->orient, t->tolerance.x, px, py) &&
           inside_edge(t->b, t->c, t->orient, t->tolerance.y, px, py) &&
           inside_edge(t->c, t->a, t->orient, t->tolerance.z, px, py);
}

/* Along a detector row an edge's test is monotone in i: its edge value is a difference of
 * a constant and a product of the monotone rounding of px - p0.x, and the tolerance and
 * the tie are fixed per edge. So the centres inside one edge form a half-line, and those
 * inside the triangle an interval: instead of testing every centre of a wide bounding box
 * (long thin triangles of coarse NURBS grids), each edge's end of the interval is found by
 * the same test near the edge's crossing of the row. clip_to_edge narrows [*lo, *hi]. */
INLINE void clip_to_edge(double2 a, double2 b, double orient, double tolerance, double py, int *lo, int *hi)
{
    if (*lo > *hi)
        return;
    double rise = b.y - a.y;
    if (rise == 0.0) {  /* parallel to the row: the same answer along it */
        if (!inside_edge(a, b, orient, tolerance, (double)*lo, py))
            *hi = *lo - 1;
        return;
    }
    /* The edge's crossing of the row, only a first guess: the tests below decide. */
    double cross = min_d(max_d(a.x + (b.x - a.x) * ((py - a.y) / rise), (double)*lo), (double)*hi);
    if (-rise * orient > 0.0) {  /* inside towards +x: find the first centre inside */
        int k = ceil_int(cross);
        if (inside_edge(a, b, orient, tolerance, (double)k, py)) {
            while (k > *lo && inside_edge(a, b, orient, tolerance, (double)(k - 1), py))
                --k;
        } else {
            do
                ++k;
            while (k <= *hi && !inside_edge(a, b, orient, tolerance, (double)k, py));
        }
        *lo = k;
    } else {  /* inside towards -x: find the last centre inside */
        int k = floor_int(cross);
        if (inside_edge(a, b, orient, tolerance, (double)k, py)) {
            while (k < *hi && inside_edge(a, b, orient, tolerance, (double)(k + 1), py))
                ++k;
        } else {
            do
                --k;
            while (k >= *lo && !inside_edge(a, b, orient, tolerance, (double)k, py));
        }
        *hi = k;
    }
}

/* Narrower than this, testing each centre of a row costs less than finding the ends. */
#define SPAN_SEARCH_WIDTH 4

/* The work units of a triangle's rows. With ROW_SPANS (the host's device rule,
 * opencl/device.py draws_row_spans: CPU devices) a unit is a whole row, or LARGE_SEGMENT
 * columns of a large triangle's row, and finds its covered span (row_span): far fewer
 * inclusion tests and one atomic per row, which PoCL's serial work-items gain from. Without
 * (GPUs) a unit is one centre, as before the spans: on an NVIDIA H100 the spans' per-row
 * loops slowed rasterize_local by a fifth and rasterize_global by two thirds (the work-items
 * of a warp wait for its longest row). Either way the same centres are drawn. */
#ifdef ROW_SPANS
#define ROW_UNIT (1 << 20)
#define LARGE_SEGMENT 16
#else
#define ROW_UNIT 1
#define LARGE_SEGMENT 1
#endif

/* The centres of row j between columns lo and hi that the triangle covers: [*first, *last]
 * (empty when *first > *last), exactly those covers() accepts. */
INLINE void row_span(const Triangle *t, int j, int lo, int hi, int *first, int *last)
{
    if (hi - lo < SPAN_SEARCH_WIDTH) {
        while (lo <= hi && !covers(t, lo, j))
            ++lo;
        while (hi > lo && !covers(t, hi, j))
            --hi;
    } else {
        double py = (double)j;
        clip_to_edge(t->a, t->b, t->orient, t->tolerance.x, py, &lo, &hi);
        clip_to_edge(t->b, t->c, t->orient, t->tolerance.y, py, &lo, &hi);
        clip_to_edge(t->c, t->a, t->orient, t->tolerance.z, py, &lo, &hi);
    }
    *first = lo, *last = hi;
}

/* The rest of a triangle's set-up once its screen corners t->a, t->b, t->c are known (all in
 * front of the source): bounding box in the tile, winding, tolerances, corners and tag.
 * Returns false if the triangle draws nothing in this tile. */
INLINE bool setup_corners(Triangle *t, uint index, uint4 tri, __global const double4 *vertices, uint static_count,
                          uint shift, __global const double *view_params, int x0, int y0, int tw, int th)
{
    double lo_x = min_d(t->a.x, min_d(t->b.x, t->c.x)), hi_x = max_d(t->a.x, max_d(t->b.x, t->c.x));
    double lo_y = min_d(t->a.y, min_d(t->b.y, t->c.y)), hi_y = max_d(t->a.y, max_d(t->b.y, t->c.y));
    /* Widened by the distance within which an edge value counts as 0, so a
     * centre that rounding put just outside the box still meets the tie. */
    double span = view_params[25];
    double reach = max_d(max_d(abs_d(lo_x), abs_d(hi_x)), max_d(abs_d(lo_y), abs_d(hi_y)));
    double margin = 4.0 * EDGE_ROUNDING * (1.0 + reach + span);
    lo_x -= margin, hi_x += margin, lo_y -= margin, hi_y += margin;
    /* Clip in double before converting, to one past the tile on the far side (a box
     * there is empty all the same): far-away corners would overflow int. */
    t->i0 = ceil_int(min_d(max_d(lo_x, (double)x0), (double)(x0 + tw)));
    t->i1 = floor_int(max_d(min_d(hi_x, (double)(x0 + tw - 1)), (double)(x0 - 1)));
    t->j0 = ceil_int(min_d(max_d(lo_y, (double)y0), (double)(y0 + th)));
    t->j1 = floor_int(max_d(min_d(hi_y, (double)(y0 + th - 1)), (double)(y0 - 1)));
    if (t->i0 > t->i1 || t->j0 > t->j1)
        return false;
    /* Winding from the same canonical edge function the inclusion test uses. */
    double area = edge_value(t->a, t->b, t->c.x, t->c.y);
    if (area == 0.0)
        return false;
    t->orient = area > 0.0 ? 1.0 : -1.0;
    t->tolerance = (double3)(edge_tolerance(t->a, t->b, span), edge_tolerance(t->b, t->c, span),
                             edge_tolerance(t->c, t->a, span));
    t->A = vertices[vertex_slot(tri.x, static_count, shift)].xyz;
    t->B = vertices[vertex_slot(tri.y, static_count, shift)].xyz;
    t->C = vertices[vertex_slot(tri.z, static_count, shift)].xyz;
    /* Seen from the source, an outward face whose winding agrees with
     * sign(det M) is left by the ray (derivation in docs/projector.md). */
    double handed = view_params[24];
    t->tag = tri.w | ((t->orient * handed > 0.0) ? EXIT_BIT : 0u);
#ifdef FRAGMENT_TRIANGLE
    t->index = index;
#endif
    return true;
}

/* Returns false if the triangle draws nothing in this tile. */
INLINE bool setup_triangle(Triangle *t, uint index, __global const uint4 *triangles,
                           __global const double4 *vertices, uint static_count, uint shift,
                           __global const double2 *screen,
                           __global const double *view_params, int x0, int y0, int tw, int th,
                           __global uint *counters)
{
    uint4 tri = triangles[index];
    t->a = screen[tri.x];
    t->b = screen[tri.y];
    t->c = screen[tri.z];
    int behind = (t->a.x != t->a.x) + (t->b.x != t->b.x) + (t->c.x != t->c.x); /* NaN marks */
    if (behind) {
        /* Entirely behind the source: no ray reaches it. Partly behind: its
         * projection is unbounded; the host reports the object. */
        if (behind < 3 && x0 == 0 && y0 == 0)
            atomic_inc(&counters[COUNTER_STRADDLING]);
        return false;
    }
    return setup_corners(t, index, tri, vertices, static_count, shift, view_params, x0, y0, tw, th);
}

/* Distance of the crossing of pixel (i, j)'s ray with the triangle's plane.
 * depth_t is float by default; -DDEPTH_DOUBLE computes it in double, which
 * matters for grazing triangles, where n.d is small and the quotient
 * magnifies rounding in n and in the ray. */
#ifdef DEPTH_DOUBLE
typedef double depth_t;
typedef double3 depth3_t;
#define convert_depth3 convert_double3
#else
typedef float depth_t;
typedef float3 depth3_t;
#define convert_depth3 convert_float3
#endif

INLINE float fragment_depth(const Triangle *t, __global const double *p, int i, int j)
{
    double3 d, foot;
    /* The closest point of the ray to the depth reference; the corners are
     * taken relative to it in double, so float32 depths keep the digits of
     * the objects this view draws, wherever the local origin lies. */
    pixel_ray_global(p, i, j, &d, &foot);
    depth3_t df = convert_depth3(d);
    depth3_t ra = convert_depth3(t->A - foot), rb = convert_depth3(t->B - foot), rc = convert_depth3(t->C - foot);
    depth3_t n = cross(rb - ra, rc - ra);
    depth_t s = dot(n, ra) / dot(n, df);
    /* The true crossing lies inside the triangle: its depth is bounded by the
     * corners' depths. Clamping keeps grazing triangles (n.d near 0) sane. */
    depth_t da = dot(ra, df), db = dot(rb, df), dc = dot(rc, df);
    /* Compares, not fmin/fmax/clamp/isnan (out of line on PoCL, see above): the corners'
     * depths are finite, and a zero depth of either sign resolves to the same images. */
    depth_t lo = da < db ? da : db, hi = da < db ? db : da;
    lo = dc < lo ? dc : lo, hi = hi < dc ? dc : hi;
    depth_t depth = s != s ? 0.5f * (lo + hi) : (s < lo ? lo : (hi < s ? hi : s));
#ifdef DEPTH_QUANTUM
    /* The paper's "depth as integer" contrast: depths rounded to a fixed
     * step, as a z-buffer would store them. For comparisons only. */
    depth = round(depth / DEPTH_QUANTUM) * DEPTH_QUANTUM;
#endif
    return (float)depth;
}

INLINE void store_fragment(__global Fragment *nodes, __global uint *heads, uint index,
                           uint capacity, uint pixel, float depth, const Triangle *t)
{
    if (index >= capacity)
        return; /* counted in the tail; the host re-runs the view with more room */
    uint previous = atomic_xchg(&heads[pixel], index);
#ifdef FRAGMENT_TRIANGLE
    Fragment f = {depth, t->tag, previous, t->index};
#else
    Fragment f = {depth, t->tag, previous};
#endif
    nodes[index] = f;
}

/* Stores the fragments of centres first..last of row j from node `slot` on; returns the
 * node after them. */
INLINE uint store_span(__global Fragment *nodes, __global uint *heads, uint slot, uint capacity, const Triangle *t,
                       __global const double *p, int j, int first, int last, int x0, int y0, int tw)
{
    for (int i = first; i <= last; ++i)
        store_fragment(nodes, heads, slot++, capacity, (uint)((j - y0) * tw + (i - x0)), fragment_depth(t, p, i, j), t);
    return slot;
}

/* Triangles whose bounding box holds more than LARGE_TRIANGLE_PIXELS pixel
 * centres are not drawn by their own work-item: one work-item looping over
 * thousands of pixels would hold up its whole launch (end caps and coarse
 * grids make such triangles). They are listed in the slot's `large` region (their
 * count in the view's COUNTER_LARGE) and drawn afterwards by whole work-groups, each
 * work-item taking some pixels. */
#ifndef LARGE_TRIANGLE_PIXELS
#define LARGE_TRIANGLE_PIXELS 256
#endif

INLINE bool defer_if_large(const Triangle *t, uint index, __global uint *large, __global uint *counters)
{
    uint area = (uint)(t->i1 - t->i0 + 1) * (uint)(t->j1 - t->j0 + 1);
    if (area <= LARGE_TRIANGLE_PIXELS)
        return false;
    large[atomic_inc(&counters[COUNTER_LARGE])] = index;
    return true;
}

/* A launch's slot (fragments.h): the view it draws and that view's regions of the
 * launch's buffers, `tw * th` list heads each. */
#define TAKE_SLOT()                                                                   \
    uint slot = get_global_id(1), view = view_base + slot;                            \
    uint4 draw = draws[view];                                                         \
    screen += (ulong)slot * screen_stride;                                            \
    nodes += (ulong)slot * capacity;                                                  \
    heads += (ulong)slot * (uint)(tw * th);                                           \
    __global const double *p = params + view * VIEW_PARAMS;                           \
    __global uint *counters = counters_all + view * COUNTERS_PER_VIEW

/* Work-item -> triangle index. The host culls whole objects outside the view
 * (or behind the source) and launches one work-item per triangle of the
 * objects left; they form runs of consecutive triangles, ranges[r] = (first
 * triangle of run r, work-items before it), so a binary search over the few
 * runs finds the triangle. With nothing culled there is one run, (0, 0). */
INLINE uint visible_triangle(uint item, __global const uint2 *ranges, uint count)
{
    uint lo = 0, hi = count - 1;
    while (lo < hi) {
        uint mid = (lo + hi + 1) / 2;
        if (ranges[mid].y <= item)
            lo = mid;
        else
            hi = mid - 1;
    }
    return ranges[lo].x + (item - ranges[lo].y);
}

/* Global strategy: one atomic addition to the tail per row of a triangle. */
__kernel void rasterize_global(__global const uint4 *triangles, __global const uint2 *ranges,
                               __global const uint4 *draws, __global const double4 *vertices, uint static_count,
                               __global const double2 *screen, uint screen_stride, __global const double *params,
                               uint view_base, int x0, int y0, int tw, int th, __global Fragment *nodes,
                               uint capacity, __global uint *heads, __global uint *counters_all,
                               __global uint *large, uint large_stride)
{
    TAKE_SLOT();
    large += (ulong)slot * large_stride;
    uint item = get_global_id(0);
    if (item >= DRAW_TRIANGLES(draw))
        return;
    uint index = visible_triangle(item, ranges + DRAW_RUNS(draw), DRAW_RUN_COUNT(draw));
    Triangle t;
    if (!setup_triangle(&t, index, triangles, vertices, static_count, DRAW_SHIFT(draw), screen, p, x0, y0, tw, th,
                        counters) ||
        defer_if_large(&t, index, large, counters))
        return;
    for (int j = t.j0; j <= t.j1; ++j)
        for (int lo = t.i0; lo <= t.i1; lo += ROW_UNIT) {
            int first, last;
            row_span(&t, j, lo, min(lo + ROW_UNIT - 1, t.i1), &first, &last);
            if (first <= last)
                store_span(nodes, heads, atomic_add(&counters[COUNTER_TAIL], (uint)(last - first + 1)), capacity, &t,
                           p, j, first, last, x0, y0, tw);
        }
}

/* Local strategy: the work-group counts its fragments first, reserves one
 * chunk of the append buffer with a single global atomic, then writes. This
 * trades a second inclusion pass for far fewer global atomics on the tail;
 * nothing is staged in local memory, so no triangle is too large for it. */
__kernel void rasterize_local(__global const uint4 *triangles, __global const uint2 *ranges,
                              __global const uint4 *draws, __global const double4 *vertices, uint static_count,
                              __global const double2 *screen, uint screen_stride, __global const double *params,
                              uint view_base, int x0, int y0, int tw, int th, __global Fragment *nodes,
                              uint capacity, __global uint *heads, __global uint *counters_all,
                              __global uint *large, uint large_stride)
{
    __local uint group_count;
    __local uint group_base;
    TAKE_SLOT();  /* a work-group lies in one slot: its size is 1 in that dimension */
    large += (ulong)slot * large_stride;
    uint item = get_global_id(0), triangle_count = DRAW_TRIANGLES(draw);
    uint index = item < triangle_count ? visible_triangle(item, ranges + DRAW_RUNS(draw), DRAW_RUN_COUNT(draw)) : 0;
    if (get_local_id(0) == 0)
        group_count = 0;
    barrier(CLK_LOCAL_MEM_FENCE);

    Triangle t;
    bool drawing = item < triangle_count &&
                 setup_triangle(&t, index, triangles, vertices, static_count, DRAW_SHIFT(draw), screen, p, x0, y0, tw,
                                th, counters) &&
                 !defer_if_large(&t, index, large, counters);
    uint mine = 0;
    if (drawing)
        for (int j = t.j0; j <= t.j1; ++j)
            for (int lo = t.i0; lo <= t.i1; lo += ROW_UNIT) {
                int first, last;
                row_span(&t, j, lo, min(lo + ROW_UNIT - 1, t.i1), &first, &last);
                mine += (uint)max(last - first + 1, 0);
            }
    uint offset = mine ? atomic_add(&group_count, mine) : 0;
    barrier(CLK_LOCAL_MEM_FENCE);
    if (get_local_id(0) == 0)
        group_base = group_count ? atomic_add(&counters[COUNTER_TAIL], group_count) : 0;
    barrier(CLK_LOCAL_MEM_FENCE);

    if (!mine)
        return;
    uint node = group_base + offset;
    for (int j = t.j0; j <= t.j1; ++j)
        for (int lo = t.i0; lo <= t.i1; lo += ROW_UNIT) {
            int first, last;
            row_span(&t, j, lo, min(lo + ROW_UNIT - 1, t.i1), &first, &last);
            node = store_span(nodes, heads, node, capacity, &t, p, j, first, last, x0, y0, tw);
        }
}


/* Unit k of a large triangle's bounding box (``segments`` units per row): its row j and
 * the centres of its columns the triangle covers. */
INLINE void segment_span(const Triangle *t, uint k, uint segments, int *j, int *first, int *last)
{
    *j = t->j0 + (int)(k / segments);
    int lo = t->i0 + (int)(k % segments) * LARGE_SEGMENT;
    row_span(t, *j, lo, min(lo + LARGE_SEGMENT - 1, t->i1), first, last);
}

/* The large triangles: a work-group per triangle, its work-items striding over
 * the bounding box in row segments. `local_reserve` selects the local strategy: the group
 * counts the triangle's fragments, reserves one chunk, then writes. */
INLINE void draw_large(__global const uint4 *triangles, __global const double4 *vertices, uint static_count,
                       uint shift, __global const double2 *screen, __global const double *p,
                       int x0, int y0, int tw, int th, __global Fragment *nodes, uint capacity,
                       __global uint *heads, __global uint *counters, __global const uint *large,
                       bool local_reserve, __local uint *group_count, __local uint *group_base)
{
    uint count = counters[COUNTER_LARGE];
    uint lid = get_local_id(0), size = get_local_size(0);
    for (uint q = get_group_id(0); q < count; q += get_num_groups(0)) {
        Triangle t;
        setup_triangle(&t, large[q], triangles, vertices, static_count, shift, screen, p, x0, y0, tw, th,
                       counters);
        /* Work units: LARGE_SEGMENT columns of one row, so the work-items stay as busy as
         * when they took single centres, each unit finding its covered span (row_span). */
        uint segments = (uint)(t.i1 - t.i0) / LARGE_SEGMENT + 1;
        uint units = segments * (uint)(t.j1 - t.j0 + 1);
        if (!local_reserve) {
            for (uint k = lid; k < units; k += size) {
                int first, last, j;
                segment_span(&t, k, segments, &j, &first, &last);
                if (first <= last)
                    store_span(nodes, heads, atomic_add(&counters[COUNTER_TAIL], (uint)(last - first + 1)), capacity,
                               &t, p, j, first, last, x0, y0, tw);
            }
            continue;
        }
        if (lid == 0)
            *group_count = 0;
        barrier(CLK_LOCAL_MEM_FENCE);
        uint mine = 0;
        for (uint k = lid; k < units; k += size) {
            int first, last, j;
            segment_span(&t, k, segments, &j, &first, &last);
            mine += (uint)max(last - first + 1, 0);
        }
        uint offset = mine ? atomic_add(group_count, mine) : 0;
        barrier(CLK_LOCAL_MEM_FENCE);
        if (lid == 0)
            *group_base = *group_count ? atomic_add(&counters[COUNTER_TAIL], *group_count) : 0;
        barrier(CLK_LOCAL_MEM_FENCE);
        uint slot = *group_base + offset;
        for (uint k = lid; k < units && mine; k += size) {
            int first, last, j;
            segment_span(&t, k, segments, &j, &first, &last);
            slot = store_span(nodes, heads, slot, capacity, &t, p, j, first, last, x0, y0, tw);
        }
        barrier(CLK_LOCAL_MEM_FENCE);
    }
}

__kernel void rasterize_large(__global const uint4 *triangles, __global const uint4 *draws,
                              __global const double4 *vertices, uint static_count, __global const double2 *screen,
                              uint screen_stride, __global const double *params, uint view_base, int x0, int y0,
                              int tw, int th, __global Fragment *nodes, uint capacity, __global uint *heads,
                              __global uint *counters_all, __global const uint *large, uint large_stride,
                              int local_reserve)
{
    __local uint group_count, group_base;
    TAKE_SLOT();
    draw_large(triangles, vertices, static_count, DRAW_SHIFT(draw), screen, p, x0, y0, tw, th, nodes, capacity,
               heads, counters, large + (ulong)slot * large_stride, local_reserve != 0, &group_count, &group_base);
}

/* Cylindrical detectors: one launch per view draws every column. Column c's pixel centres
 * lie on one line, and its plane through the source (column_matrices in geometry.py) holds
 * them: in that plane's one-column flat view the column's rays are exact, and the flat
 * inclusion test above, with its tie rule, is watertight there. The column planes all hold
 * the line through the source along the detector's v axis, so they fan around it; the flat
 * view's u of a point in front of the source grows with its angle about that line. A
 * triangle (convex) meets the planes of the columns whose lines' flat u (COLUMN_LINE) lie
 * between its corners' flat u: those, widened by COLUMN_MARGIN against rounding, are tested
 * in their own planes, and any further one draws nothing there. */
#define COLUMN_LINE 29
/* Relative widening of a triangle's flat u range: rounding in the flat corners, the column
 * lines and the edge tolerance (EDGE_ROUNDING) are all some thousand times smaller. */
#define COLUMN_MARGIN 0x1p-30

/* The number of columns whose line lies at flat u < u. */
INLINE int columns_before(__global const double *columns, int width, double u)
{
    int lo = 0, hi = width;
    while (lo < hi) {
        int mid = (lo + hi) / 2;
        if (columns[mid * VIEW_PARAMS + COLUMN_LINE] < u)
            lo = mid + 1;
        else
            hi = mid;
    }
    return lo;
}

/* Rows y0 to y0 + th of column `column` that the triangle covers in the column's plane
 * (`q`, a one-column flat view), appended with one reservation. */
INLINE void draw_column(uint index, uint4 tri, __global const double4 *vertices, uint static_count, uint shift,
                        __global const double *q, int column, int width, int y0, int th, __global Fragment *nodes,
                        uint capacity, __global uint *heads, __global uint *counters)
{
    Triangle t;
    double wa, wb, wc;
    t.a = screen_point(q, vertices[vertex_slot(tri.x, static_count, shift)].xyz, &wa);
    t.b = screen_point(q, vertices[vertex_slot(tri.y, static_count, shift)].xyz, &wb);
    t.c = screen_point(q, vertices[vertex_slot(tri.z, static_count, shift)].xyz, &wc);
    if (!(wa > 0.0 && wb > 0.0 && wc > 0.0)) {
        /* In front of the flat view's source plane, yet reaching behind this column's: a
         * triangle spanning over 90 degrees of fan, which the column views refused too. */
        if (y0 == 0)
            atomic_inc(&counters[COUNTER_STRADDLING]);
        return;
    }
    if (!setup_corners(&t, index, tri, vertices, static_count, shift, q, 0, y0, 1, th))
        return;
    /* The covered centres of the column form an interval, as those of a row do (row_span:
     * each edge's test is monotone along the column too), so only its ends are searched. */
    int first = t.j0, last = t.j1;
    while (first <= last && !covers(&t, 0, first))
        ++first;
    while (last > first && !covers(&t, 0, last))
        --last;
    if (first > last)
        return;
    uint slot = atomic_add(&counters[COUNTER_TAIL], (uint)(last - first + 1));
    for (int j = first; j <= last; ++j)
        store_fragment(nodes, heads, slot++, capacity, (uint)((j - y0) * width + column),
                       fragment_depth(&t, q, 0, j), &t);
}

/* One work-item per visible triangle of a cylindrical view: its flat corners (the view's
 * own matrix, project_vertices) pick the columns, drawn in rows y0 to y0 + th. `columns`
 * holds the batch's column blocks, `width` per view; a slot's heads are `width * th`. */
__kernel void rasterize_columns(__global const uint4 *triangles, __global const uint2 *ranges,
                                __global const uint4 *draws, __global const double4 *vertices, uint static_count,
                                __global const double2 *screen, uint screen_stride, __global const double *columns,
                                uint view_base, int width, int y0, int th, __global Fragment *nodes,
                                uint capacity, __global uint *heads, __global uint *counters_all)
{
    uint slot = get_global_id(1), view = view_base + slot;
    uint4 draw = draws[view];
    screen += (ulong)slot * screen_stride;
    nodes += (ulong)slot * capacity;
    heads += (ulong)slot * (uint)(width * th);
    uint item = get_global_id(0);
    if (item >= DRAW_TRIANGLES(draw))
        return;
    uint shift = DRAW_SHIFT(draw);
    uint index = visible_triangle(item, ranges + DRAW_RUNS(draw), DRAW_RUN_COUNT(draw));
    __global uint *counters = counters_all + view * COUNTERS_PER_VIEW;
    __global const double *own = columns + (ulong)view * width * VIEW_PARAMS;
    uint4 tri = triangles[index];
    double2 a = screen[tri.x], b = screen[tri.y], c = screen[tri.z];
    int behind = (a.x != a.x) + (b.x != b.x) + (c.x != c.x); /* NaN marks, as in setup_triangle */
    if (behind) {
        if (behind < 3 && y0 == 0)
            atomic_inc(&counters[COUNTER_STRADDLING]);
        return;
    }
    double lo = min_d(a.x, min_d(b.x, c.x)), hi = max_d(a.x, max_d(b.x, c.x));
    double margin = COLUMN_MARGIN * (1.0 + max_d(abs_d(lo), abs_d(hi)) + (double)width);
    int first = columns_before(own, width, lo - margin);
    int last = columns_before(own, width, hi + margin) - 1;
    for (int column = first; column <= last; ++column)
        draw_column(index, tri, vertices, static_count, shift, own + column * VIEW_PARAMS, column, width, y0, th,
                    nodes, capacity, heads, counters);
}
