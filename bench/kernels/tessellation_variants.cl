// The paper's scattered-point evaluation variants (Table 1), for bench/tessellation_variants.py:
// not used by the projector, which tessellates through kernels/tessellate.cl's grid and batch
// kernels. Built from this path by the package's program loader (compute/opencl/device.py,
// kernel_source); the #include below comes from the package's kernels/ (find_span, the
// BASIS_FUNS basis functions, wrap_index).
//
// Compile-time parameters:
//   KU, KV  orders of the u and v directions (direct evaluation, 2..MAXK)
//   DIMS    internal dimension: 1 curve, 2 surface, 3 time-variant surface
//
// Variant (a), direct_points: spans by binary search in the knot vectors, basis
// functions by the Cox-de Boor recurrence, the rational tensor sum, time
// blended with the uniform cubic B-spline weights of the key coordinate.
// Variant (b), lerp8: uniform cubic B-splines only (the paper, Eqs. 5-7):
// per dimension two weights g0, g1 and offsets h0, h1 turn the 4-tap sum
// into 2 linear interpolations, so a 3-D evaluation is 8 trilinear fetches,
// done in plain arithmetic (lerp8_points) or by the texture unit
// (image_points, CLK_FILTER_LINEAR).
//
// Memory layouts:
//   direct coefficients  float4 [key][u][v]   (x, y, z relative to origin, weight)
//   lerp8 coefficients   float4 [t][v][u]     (u fastest; padded, see the host)
//   output               float  [n][3]        (x, y, z relative to origin)

#ifndef DIMS
#define DIMS 3
#endif

#include "tessellate.cl"

// Uniform cubic B-spline weights of coefficients l-1 .. l+2 (paper, Eq. 2).
inline float4 cubic_weights(float lam)
{
    float m = 1.0f - lam;
    float l2 = lam * lam;
    float l3 = l2 * lam;
    return (float4)(m * m * m / 6.0f,
                    (3.0f * l3 - 6.0f * l2 + 4.0f) / 6.0f,
                    (-3.0f * l3 + 3.0f * l2 + 3.0f * lam + 1.0f) / 6.0f,
                    l3 / 6.0f);
}

// Time taps at key coordinate s: mode 0 clamps indices to 0..keys-1, 1 wraps.
inline void time_taps(float s, int keys, int mode, int* idx, float4* w)
{
    float fl = floor(s);
    int l = (int)fl;
    if (mode == 0 && l > keys - 1)
        l = keys - 1;
    *w = cubic_weights(s - (float)l);
    for (int m = 0; m < 4; ++m) {
        int i = l - 1 + m;
        if (mode == 0)
            i = clamp(i, 0, keys - 1);
        else
            i = ((i % keys) + keys) % keys;
        idx[m] = i;
    }
}

// ---------------------------------------------------------------------------
// variant (a): scattered points (u[n], v[n], key coordinate s[n])

__kernel void direct_points(__global const float4* coeffs, int keys, int time_mode, int nu, int nv,
                            __global const float* knots_u, int first_u, int last_u, int cyclic_u,
                            __global const float* knots_v, int first_v, int last_v, int cyclic_v,
                            __global const float* pu, __global const float* pv, __global const float* ps,
                            int count, __global float* out)
{
    int n = get_global_id(0);
    if (n >= count)
        return;
    float u = pu[n];
    int su = find_span(knots_u, first_u, last_u, u);
    float Nu[KU];
    basis_u(knots_u, su, u, Nu);
#if DIMS >= 2
    float v = pv[n];
    int sv = find_span(knots_v, first_v, last_v, v);
    float Nv[KV];
    basis_v(knots_v, sv, v, Nv);
#else
    int sv = 0;
    float Nv[1] = {1.0f};
#endif
#if DIMS >= 3
    int idx[4];
    float4 tw;
    time_taps(ps[n], keys, time_mode, idx, &tw);
    float twa[4] = {tw.x, tw.y, tw.z, tw.w};
#endif
    const int kv = (DIMS >= 2) ? KV : 1;
    float4 acc = (float4)(0.0f);
    for (int a = 0; a < KU; ++a) {
        int iu = wrap_index(su - KU + 1 + a, nu, cyclic_u);
        for (int b = 0; b < kv; ++b) {
            int iv = (DIMS >= 2) ? wrap_index(sv - KV + 1 + b, nv, cyclic_v) : 0;
#if DIMS >= 3
            float4 p = (float4)(0.0f);
            for (int m = 0; m < 4; ++m)
                p += twa[m] * coeffs[(idx[m] * nu + iu) * nv + iv];
#else
            float4 p = coeffs[iu * nv + iv];
#endif
            float w = Nu[a] * Nv[b] * p.w;
            acc += (float4)(w * p.xyz, w);
        }
    }
    vstore3(acc.xyz / acc.w, n, out);
}

// ---------------------------------------------------------------------------
// variant (b): uniform cubic B-splines as linear interpolations (Eqs. 5-7)

// For index coordinate x = l + lam: s(x) = g0 f(l + h0) + g1 f(l + h1).
inline void lerp_weights(float x, float* p0, float* p1, float* g0, float* g1)
{
    float fl = floor(x);
    float4 w = cubic_weights(x - fl);
    *g0 = w.x + w.y;
    *g1 = w.z + w.w;
    *p0 = fl + w.y / *g0 - 1.0f;  // l + h0, between l-1 and l
    *p1 = fl + w.w / *g1 + 1.0f;  // l + h1, between l+1 and l+2
}

// Linear interpolation of the padded array at fractional index positions.
inline float4 fetch(__global const float4* c, int nu, int nv, float x, float y, float z)
{
    float fx = floor(x);
    float ax = x - fx;
    int ix = (int)fx;
#if DIMS >= 2
    float fy = floor(y);
    float ay = y - fy;
    int iy = (int)fy;
#else
    float ay = 0.0f;
    int iy = 0;
#endif
#if DIMS >= 3
    float fz = floor(z);
    float az = z - fz;
    int iz = (int)fz;
#else
    float az = 0.0f;
    int iz = 0;
#endif
    int base = (iz * nv + iy) * nu + ix;
    float4 c00 = mix(c[base], c[base + 1], ax);
#if DIMS == 1
    return c00;
#else
    float4 c10 = mix(c[base + nu], c[base + nu + 1], ax);
    float4 r0 = mix(c00, c10, ay);
#if DIMS == 2
    return r0;
#else
    int up = nu * nv;
    float4 c01 = mix(c[base + up], c[base + up + 1], ax);
    float4 c11 = mix(c[base + up + nu], c[base + up + nu + 1], ax);
    float4 r1 = mix(c01, c11, ay);
    return mix(r0, r1, az);
#endif
#endif
}

// Positions x[2 d], x[2 d + 1] and weights g[2 d], g[2 d + 1] of dimension d (u, v, t) at
// point n; map_*: index coordinate = param * map.x + map.y (in the padded array).
inline void lerp_taps(int n, __global const float* pu, __global const float* pv, __global const float* ps,
                      float2 map_u, float2 map_v, float2 map_t, float* x, float* g)
{
    lerp_weights(pu[n] * map_u.x + map_u.y, &x[0], &x[1], &g[0], &g[1]);
#if DIMS >= 2
    lerp_weights(pv[n] * map_v.x + map_v.y, &x[2], &x[3], &g[2], &g[3]);
#endif
#if DIMS >= 3
    lerp_weights(ps[n] * map_t.x + map_t.y, &x[4], &x[5], &g[4], &g[5]);
#endif
}

// The 2 / 4 / 8 linear interpolations F(x, y, z) of the taps, weighted (Eqs. 5-7): F is the
// arithmetic fetch (lerp8_points) or the texture unit's (image_points), the sums are the same.
#if DIMS == 1
#define LERP_SUM(F) (g[0] * F(x[0], 0.0f, 0.0f) + g[1] * F(x[1], 0.0f, 0.0f))
#elif DIMS == 2
#define LERP_SUM(F) (g[0] * (g[2] * F(x[0], x[2], 0.0f) + g[3] * F(x[0], x[3], 0.0f))                 \
                   + g[1] * (g[2] * F(x[1], x[2], 0.0f) + g[3] * F(x[1], x[3], 0.0f)))
#else
#define LERP_SUM(F) (g[4] * (g[0] * (g[2] * F(x[0], x[2], x[4]) + g[3] * F(x[0], x[3], x[4]))          \
                          + g[1] * (g[2] * F(x[1], x[2], x[4]) + g[3] * F(x[1], x[3], x[4])))         \
                   + g[5] * (g[0] * (g[2] * F(x[0], x[2], x[5]) + g[3] * F(x[0], x[3], x[5]))          \
                          + g[1] * (g[2] * F(x[1], x[2], x[5]) + g[3] * F(x[1], x[3], x[5]))))
#endif

__kernel void lerp8_points(__global const float4* c, int nu, int nv, float2 map_u, float2 map_v, float2 map_t,
                           __global const float* pu, __global const float* pv, __global const float* ps,
                           int count, __global float* out)
{
    int n = get_global_id(0);
    if (n >= count)
        return;
    float x[6];
    float g[6];
    lerp_taps(n, pu, pv, ps, map_u, map_v, map_t, x, g);
#define FETCH(a, b, d) fetch(c, nu, nv, a, b, d)
    float4 s = LERP_SUM(FETCH);
#undef FETCH
    vstore3(s.xyz, n, out);
}

// The same with the texture unit doing the linear interpolations.
__constant sampler_t linear_sampler = CLK_NORMALIZED_COORDS_FALSE | CLK_ADDRESS_CLAMP_TO_EDGE | CLK_FILTER_LINEAR;

#if DIMS == 3
#define IMAGE_T image3d_t
#define TEX(a, b, d) read_imagef(img, linear_sampler, (float4)((a) + 0.5f, (b) + 0.5f, (d) + 0.5f, 0.0f))
#else
#define IMAGE_T image2d_t
#define TEX(a, b, d) read_imagef(img, linear_sampler, (float2)((a) + 0.5f, (b) + 0.5f))
#endif

__kernel void image_points(__read_only IMAGE_T img, float2 map_u, float2 map_v, float2 map_t,
                           __global const float* pu, __global const float* pv, __global const float* ps,
                           int count, __global float* out)
{
    int n = get_global_id(0);
    if (n >= count)
        return;
    float x[6];
    float g[6];
    lerp_taps(n, pu, pv, ps, map_u, map_v, map_t, x, g);
    float4 s = LERP_SUM(TEX);
    vstore3(s.xyz, n, out);
}
