/* Sorting and walking one pixel's fragment list; included twice by
 * resolve.cl, once for lists held in private memory (the common, short case)
 * and once for long lists moved to global scratch memory. SPACE and
 * WITH_SPACE(name) are defined by the includer. */

/* Shell sort: in place, no extra memory, fast for the short, nearly random
 * lists of a pixel, and still fine for thousands of entries. */
inline void WITH_SPACE(sort_keys)(SPACE ulong *keys, uint n)
{
    const uint gaps[] = {1750, 701, 301, 132, 57, 23, 10, 4, 1};
    for (uint g = 0; g < sizeof(gaps) / sizeof(gaps[0]); ++g) {
        uint gap = gaps[g];
        for (uint i = gap; i < n; ++i) {
            ulong key = keys[i];
            uint j = i;
            while (j >= gap && keys[j - gap] > key) {
                keys[j] = keys[j - gap];
                j -= gap;
            }
            keys[j] = key;
        }
    }
}

/* A segment this long (relative to its depth, mm) is longer than rounding can
 * make it: an exit and an entry at one point (a ray through a silhouette
 * edge) may come out in either order, leaving a count of -1 over a gap of a
 * few float steps, but a count below zero over a longer gap is an inside-out
 * part or an open mesh, and its segment would silently get no owner. */
#define NEGATIVE_GAP 0x1p-16f

/* The highest-ranked of the `n_active` objects whose inside count is positive (NO_OWNER: none).
 * Ranks are unique, so the owner does not depend on the order of `active`. */
inline uint WITH_SPACE(highest_inside)(SPACE uint2 *active, uint n_active, __global const uint2 *objects,
                                       uint *owner_rank)
{
    uint owner = NO_OWNER;
    for (uint a = 0; a < n_active; ++a) {
        uint rank = objects[active[a].x].y;
        if ((int)active[a].y > 0 && (owner == NO_OWNER || rank > *owner_rank)) {
            owner = active[a].x;
            *owner_rank = rank;
        }
    }
    return owner;
}

/* Walk the sorted crossings with an inside count per object and give every
 * segment to the highest-ranked object containing it. `active` has room for
 * n entries (object, count): a list of n crossings touches at most n objects.
 * The owner and the number of counts below zero follow each crossing, so a
 * segment costs no pass over the active objects; only the owner's leaving
 * looks for the next one. Returns the sum of mu * length; adds per-material
 * lengths to `paths`. A segment owned by a volume is integrated through it
 * (volume_segment). Sets *unpaired where a count ends away from zero or
 * lasts below zero. */
inline float WITH_SPACE(walk_segments)(SPACE ulong *keys, SPACE uint2 *active, uint n,
                                       __global const uint2 *objects, __constant float *mu,
                                       __global float *paths, uint material_stride,
                                       uint pixel, int want_paths, const VolumeSet *volumes,
                                       bool *unpaired)
{
    uint n_active = 0, negatives = 0;
    uint owner = NO_OWNER, owner_rank = 0;
    float integral = 0.0f;
    float previous = 0.0f;
    for (uint k = 0; k < n; ++k) {
        float depth = key_depth(keys[k]);
        uint tag = (uint)keys[k];
        if (k > 0 && depth > previous) {
            if (negatives && depth - previous > NEGATIVE_GAP * (1.0f + fabs(depth)))
                *unpaired = true;
            if (owner != NO_OWNER && (objects[owner].x & VOLUME_BIT)) {
                integral += volume_segment(volumes, objects[owner].x & ~VOLUME_BIT, previous, depth, mu,
                                           paths, material_stride, pixel, want_paths);
            } else if (owner != NO_OWNER) {
                float length = depth - previous;
                uint material = objects[owner].x;
                integral += mu[material] * length;
                if (want_paths)
                    paths[material * material_stride + pixel] += length;
            }
        }
        uint object = tag & OBJECT_MASK;
        int step = (tag & EXIT_BIT) ? -1 : 1;
        uint a = 0;
        while (a < n_active && active[a].x != object)
            ++a;
        if (a == n_active)
            active[n_active++] = (uint2)(object, 0u);
        int before = (int)active[a].y, after = before + step;
        active[a].y = (uint)after;
        negatives += (after < 0) - (before < 0);
        uint rank = objects[object].y;
        if (after > 0 && (owner == NO_OWNER || rank > owner_rank)) {
            owner = object;
            owner_rank = rank;
        } else if (after <= 0 && object == owner) {
            owner = WITH_SPACE(highest_inside)(active, n_active, objects, &owner_rank);
        }
        previous = depth;
    }
    for (uint a = 0; a < n_active; ++a)
        if (active[a].y != 0u)
            *unpaired = true;
    return integral;
}
