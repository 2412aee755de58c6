/* Shared definitions of the append buffer, included before every stage.
 *
 * A fragment is one crossing of a pixel's ray with a triangle. Fragments of
 * one pixel form a singly linked list threaded through one big node array:
 * the per-pixel head holds the newest node, each node the index of the one
 * before it. NULL_NODE ends a list; it is not a valid index, so node 0 is a
 * real fragment (the original implementation used 0 as its null and lost the
 * first fragment of every view).
 */

#pragma OPENCL EXTENSION cl_khr_fp64 : enable

/* The inclusion test's results must not depend on how the compiler fuses
 * multiply-adds: two triangles sharing an edge evaluate the same expression
 * and must get bit-identical values. */
#pragma OPENCL FP_CONTRACT OFF

#define NULL_NODE 0xffffffffu

/* Bit 31 of a fragment's tag marks an exit, bits 0..30 hold the object index.
 * Entries sort before exits of equal depth, so a zero-length grazing hit
 * opens and closes its object at once. */
#define EXIT_BIT 0x80000000u
#define OBJECT_MASK 0x7fffffffu

typedef struct {
    float depth;  /* mm along the ray, measured from the foot of the local origin */
    uint tag;     /* object index | EXIT_BIT */
    uint next;    /* previous node of the same pixel, or NULL_NODE */
#ifdef FRAGMENT_TRIANGLE
    uint triangle; /* the triangle drawn: only the gradient program (gradient.cl) keeps it */
#endif
} Fragment;

/* Per-view counters, read back once per batch so the host can tell that
 * nothing was dropped. The first three are reset before each tile of a view drawn in
 * tiles (one fill of three words). */
#define COUNTER_TAIL 0          /* fragments requested; > capacity means overflow */
#define COUNTER_SCRATCH 1       /* scratch words requested by long pixel lists */
#define COUNTER_LARGE 2         /* triangles deferred to rasterize_large (rasterize.cl) */
#define COUNTER_UNPAIRED 3      /* pixels whose entries and exits did not pair up */
#define COUNTER_STRADDLING 4    /* triangles crossing the plane through the source */
#define COUNTERS_PER_VIEW 5

/* A launch draws one or more view slots of a batch side by side: its last NDRange
 * dimension is the slot, view `view_base + slot` of the batch. Each slot of a launch has
 * its own region of the launch's per-view scratch buffers (projected vertices, list
 * heads, append buffer, deferred large triangles, sort scratch), `slot` strides on; per
 * view, `draws[view]` = (moving-vertex shift, first visible run in the runs buffer, runs,
 * visible triangles). */
#define DRAW_SHIFT(d) ((d).x)
#define DRAW_RUNS(d) ((d).y)
#define DRAW_RUN_COUNT(d) ((d).z)
#define DRAW_TRIANGLES(d) ((d).w)

/* Pixel (i, j)'s ray relative to the local origin, from its view parameters
 * (project.cl): the unit direction d and the foot, the point of the ray closest
 * to the view's depth reference. Fragment depths are distances from the foot
 * along d: the rasterizer measures them, the resolve kernel's volume marching
 * turns them back into points. */
#define PIXEL_RAY_BODY                                                                           \
    double dx = p[12] * i + p[13] * j + p[14];                                                   \
    double dy = p[15] * i + p[16] * j + p[17];                                                   \
    double dz = p[18] * i + p[19] * j + p[20];                                                   \
    double inv = rsqrt(dx * dx + dy * dy + dz * dz);                                             \
    *d = (double3)(dx * inv, dy * inv, dz * inv);                                                \
    double3 source = (double3)(p[21], p[22], p[23]);                                             \
    double3 reference = (double3)(p[26], p[27], p[28]); /* the depth reference, from the source */ \
    *foot = source + dot(reference, *d) * *d;

/* One body for both address spaces (OpenCL 1.2 has no generic pointers): the resolve
 * kernel reads the view's parameters from __constant, the rasterizer from __global. */
inline void pixel_ray(__constant double *p, int i, int j, double3 *d, double3 *foot) { PIXEL_RAY_BODY }
inline void pixel_ray_global(__global const double *p, int i, int j, double3 *d, double3 *foot) { PIXEL_RAY_BODY }
