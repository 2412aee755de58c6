// Tessellation of time-variant NURBS surfaces in float32 (compute/opencl/tessellation.py).
//
// Every position is relative to a local origin chosen by the host in float64
// (the centre of the control points), so float32 keeps its precision for the
// small offsets instead of spending it on the distance to the world origin.
//
// Compile-time parameters:
//   KU, KV  orders of the u and v directions of the per-surface kernels (2..MAXK)
//
// Variant (a), direct: spans by binary search in the knot vectors, basis
// functions by the Cox-de Boor recurrence, the rational tensor sum; time is
// blended with taps computed on the host. The paper's other variant (b) and
// the scattered-point kernels of its Table 1 are benchmark code:
// bench/kernels/tessellation_variants.cl, which includes this file.
//
// Memory layouts:
//   coefficients  float4 [key][u][v]   (x, y, z relative to origin, weight)
//   output        float  [n][3]        (x, y, z relative to origin)

#ifndef KU
#define KU 4
#endif
#ifndef KV
#define KV 4
#endif
#define MAXK 8

#ifdef cl_khr_fp64
#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#endif

// ---------------------------------------------------------------------------
// helpers

// Largest span s in [first, last] with knots[s] <= t (t inside the range).
inline int find_span(__global const float* knots, int first, int last, float t)
{
    if (t >= knots[last])
        return last;
    int lo = first;
    int hi = last;
    while (lo < hi) {
        int mid = (lo + hi + 1) >> 1;
        if (knots[mid] <= t)
            lo = mid;
        else
            hi = mid - 1;
    }
    return lo;
}

// Non-zero basis functions N[0..order-1] of span s at t (basis s-order+1+r).
#define BASIS_FUNS(NAME, ORDER)                                                     \
    inline void NAME(__global const float* k, int s, float t, float* N)             \
    {                                                                               \
        float left[ORDER];                                                          \
        float right[ORDER];                                                         \
        N[0] = 1.0f;                                                                \
        for (int j = 1; j < ORDER; ++j) {                                           \
            left[j] = t - k[s + 1 - j];                                             \
            right[j] = k[s + j] - t;                                                \
            float saved = 0.0f;                                                     \
            for (int r = 0; r < j; ++r) {                                           \
                float temp = N[r] / (right[r + 1] + left[j - r]);                   \
                N[r] = saved + right[r + 1] * temp;                                 \
                saved = left[j - r] * temp;                                         \
            }                                                                       \
            N[j] = saved;                                                           \
        }                                                                           \
    }

BASIS_FUNS(basis_u, KU)
BASIS_FUNS(basis_v, KV)

inline int wrap_index(int i, int n, int cyclic)
{
    return cyclic ? (i % n) : i;
}

// ---------------------------------------------------------------------------
// variant (a): tessellation on a grid

// net[i] = sum_m w[m] * coeffs[idx[m]][i]: the control net at one time.
__kernel void blend_time(__global const float4* coeffs, int net_size, int4 idx, float4 w,
                         __global float4* net)
{
    int i = get_global_id(0);
    if (i >= net_size)
        return;
    net[i] = w.x * coeffs[idx.x * net_size + i] + w.y * coeffs[idx.y * net_size + i]
           + w.z * coeffs[idx.z * net_size + i] + w.w * coeffs[idx.w * net_size + i];
}

// Surface samples on the tensor grid params_u x params_v: out[(i * nv_grid + j) * 3].
__kernel void eval_grid(__global const float4* net, int nu, int nv,
                        __global const float* knots_u, int first_u, int last_u, int cyclic_u,
                        __global const float* knots_v, int first_v, int last_v, int cyclic_v,
                        __global const float* params_u, int grid_u,
                        __global const float* params_v, int grid_v,
                        __global float* out)
{
    int i = get_global_id(0);
    int j = get_global_id(1);
    if (i >= grid_u || j >= grid_v)
        return;
    float u = params_u[i];
    float v = params_v[j];
    int su = find_span(knots_u, first_u, last_u, u);
    int sv = find_span(knots_v, first_v, last_v, v);
    float Nu[KU];
    float Nv[KV];
    basis_u(knots_u, su, u, Nu);
    basis_v(knots_v, sv, v, Nv);
    float4 acc = (float4)(0.0f);
    for (int a = 0; a < KU; ++a) {
        int iu = wrap_index(su - KU + 1 + a, nu, cyclic_u);
        for (int b = 0; b < KV; ++b) {
            int iv = wrap_index(sv - KV + 1 + b, nv, cyclic_v);
            float4 p = net[iu * nv + iv];
            float w = Nu[a] * Nv[b] * p.w;
            acc += (float4)(w * p.xyz, w);
        }
    }
    vstore3(acc.xyz / acc.w, i * grid_v + j, out);
}

// Mesh vertices from grid samples: out[k] = grid[source[k]] for k < n_source.
__kernel void gather_vertices(__global const float* grid, __global const int* source, int n_source,
                              __global float* out)
{
    int k = get_global_id(0);
    if (k >= n_source)
        return;
    vstore3(vload3(source[k], grid), k, out);
}

// Cap centres: out[n_source + c] = mean of out[members[start[c] .. start[c+1]-1]].
__kernel void cap_centers(__global float* out, int n_source, __global const int* start,
                          __global const int* members, int n_caps)
{
    int c = get_global_id(0);
    if (c >= n_caps)
        return;
    float3 sum = (float3)(0.0f);
    int a = start[c];
    int b = start[c + 1];
    for (int m = a; m < b; ++m)
        sum += vload3(members[m], out);
    vstore3(sum / (float)(b - a), n_source + c, out);
}

// ---------------------------------------------------------------------------
// variant (a): all moving surfaces of a scene in one launch per stage
//
// The same arithmetic as blend_time / eval_grid / gather_vertices /
// cap_centers (bit-identical results), with the orders read at run time
// (2..MAXK) and every per-surface parameter in a table of SURF_FIELDS ints
// per surface (compute/opencl/tessellation.py, BatchTessellation). Work item n
// finds its surface by binary search in a prefix array starts[0..S].

#define SURF_FIELDS 24
#define S_COEFF 0      // first float4 of the time coefficients [key][u][v]
#define S_NET 1        // first float4 of the net scratch [u][v]
#define S_NU 2
#define S_NV 3
#define S_KU 4
#define S_KV 5
#define S_KNOTS_U 6    // first knot of u in the knot array
#define S_FIRST_U 7
#define S_LAST_U 8
#define S_CYCLIC_U 9
#define S_KNOTS_V 10
#define S_FIRST_V 11
#define S_LAST_V 12
#define S_CYCLIC_V 13
#define S_PARAMS_U 14  // first grid parameter of u in the parameter array
#define S_PARAMS_V 15
#define S_GRID_V 16
#define S_SOURCE 17    // first entry of the surface's gather list
#define S_N_SOURCE 18
#define S_CAPS 19      // first entry of the surface's cap start list
#define S_N_CAPS 20
#define S_DST 21       // first vertex in the moving block (add the slice's base)

// The surface s with starts[s] <= n < starts[s + 1].
inline int owner_of(__global const int* starts, int count, int n)
{
    int lo = 0;
    int hi = count - 1;
    while (lo < hi) {
        int mid = (lo + hi + 1) >> 1;
        if (starts[mid] <= n)
            lo = mid;
        else
            hi = mid - 1;
    }
    return lo;
}

// BASIS_FUNS with the order known at run time.
inline void basis_any(__global const float* k, int s, float t, int order, float* N)
{
    float left[MAXK];
    float right[MAXK];
    N[0] = 1.0f;
    for (int j = 1; j < order; ++j) {
        left[j] = t - k[s + 1 - j];
        right[j] = k[s + j] - t;
        float saved = 0.0f;
        for (int r = 0; r < j; ++r) {
            float temp = N[r] / (right[r + 1] + left[j - r]);
            N[r] = saved + right[r + 1] * temp;
            saved = left[j - r] * temp;
        }
        N[j] = saved;
    }
}

// Nets at one time for every surface. net_starts: prefix of nu * nv; with
// T = taps + taps_first, T[2 s] are the time indices of surface s and
// T[2 s + 1] its weights (float bits).
// NDRange (net points, times): time slot `slot` blends the nets at the time whose taps
// begin at taps_first + slot * taps_step into its own net_total points of `net`.
__kernel void batch_blend_time(__global const float4* coeffs, __global const int* table,
                               __global const int* net_starts, int surfaces, int net_total,
                               __global const int4* taps, int taps_first, int taps_step, __global float4* net)
{
    int n = get_global_id(0);
    if (n >= net_total)
        return;
    int slot = get_global_id(1);
    net += slot * net_total;
    taps += taps_first + slot * taps_step;
    int s = owner_of(net_starts, surfaces, n);
    __global const int* t = table + s * SURF_FIELDS;
    int net_size = t[S_NU] * t[S_NV];
    int i = n - net_starts[s];
    int4 idx = taps[2 * s];
    float4 w = as_float4(taps[2 * s + 1]);
    __global const float4* c = coeffs + t[S_COEFF];
    net[t[S_NET] + i] = w.x * c[idx.x * net_size + i] + w.y * c[idx.y * net_size + i]
                      + w.z * c[idx.z * net_size + i] + w.w * c[idx.w * net_size + i];
}

#ifdef cl_khr_fp64
// Mesh vertices (gathered grid samples) of every surface, evaluated in place
// and stored as double4 at dst[base + table[S_DST] + k]; cap centres follow
// (batch_cap_centers). vert_starts: prefix of n_source. NDRange (vertices, times): time
// slot `slot` reads its net (batch_blend_time) and writes base + slot * base_step on.
__kernel void batch_eval_vertices(__global const float4* net, int net_total, __global const int* table,
                                  __global const int* vert_starts, int surfaces, int vert_total,
                                  __global const float* knots, __global const float* params,
                                  __global const int* source, uint base, uint base_step, __global double4* dst)
{
    int n = get_global_id(0);
    if (n >= vert_total)
        return;
    int slot = get_global_id(1);
    net += slot * net_total;
    base += slot * base_step;
    int s = owner_of(vert_starts, surfaces, n);
    __global const int* t = table + s * SURF_FIELDS;
    int k = n - vert_starts[s];
    int sample = source[t[S_SOURCE] + k];
    int grid_v = t[S_GRID_V];
    int i = sample / grid_v;
    int j = sample - i * grid_v;
    int nu = t[S_NU];
    int nv = t[S_NV];
    int ku = t[S_KU];
    int kv = t[S_KV];
    int cyclic_u = t[S_CYCLIC_U];
    int cyclic_v = t[S_CYCLIC_V];
    __global const float* knots_u = knots + t[S_KNOTS_U];
    __global const float* knots_v = knots + t[S_KNOTS_V];
    __global const float4* c = net + t[S_NET];
    float u = params[t[S_PARAMS_U] + i];
    float v = params[t[S_PARAMS_V] + j];
    int su = find_span(knots_u, t[S_FIRST_U], t[S_LAST_U], u);
    int sv = find_span(knots_v, t[S_FIRST_V], t[S_LAST_V], v);
    float Nu[MAXK];
    float Nv[MAXK];
    basis_any(knots_u, su, u, ku, Nu);
    basis_any(knots_v, sv, v, kv, Nv);
    float4 acc = (float4)(0.0f);
    for (int a = 0; a < ku; ++a) {
        int iu = wrap_index(su - ku + 1 + a, nu, cyclic_u);
        for (int b = 0; b < kv; ++b) {
            int iv = wrap_index(sv - kv + 1 + b, nv, cyclic_v);
            float4 p = c[iu * nv + iv];
            float w = Nu[a] * Nv[b] * p.w;
            acc += (float4)(w * p.xyz, w);
        }
    }
    float3 x = acc.xyz / acc.w;
    dst[base + t[S_DST] + k] = (double4)(convert_double3(x), 0.0);
}

// Cap centres of every surface: the float32 mean of member vertices (read
// back exactly from dst). cap_prefix: prefix of n_caps; cap_start / members
// as in cap_centers, concatenated (cap_start per surface has n_caps + 1 entries).
__kernel void batch_cap_centers(__global const int* table, __global const int* cap_prefix, int surfaces,
                                int cap_total, __global const int* cap_start, __global const int* members,
                                uint base, uint base_step, __global double4* dst)
{
    int n = get_global_id(0);
    if (n >= cap_total)
        return;
    base += get_global_id(1) * base_step;
    int s = owner_of(cap_prefix, surfaces, n);
    __global const int* t = table + s * SURF_FIELDS;
    int c = n - cap_prefix[s];
    __global const int* start = cap_start + t[S_CAPS];
    __global double4* out = dst + base + t[S_DST];
    float3 sum = (float3)(0.0f);
    int a = start[c];
    int b = start[c + 1];
    for (int m = a; m < b; ++m)
        sum += convert_float3(out[members[m]].xyz);
    float3 x = sum / (float)(b - a);
    out[t[S_N_SOURCE] + c] = (double4)(convert_double3(x), 0.0);
}
#endif
