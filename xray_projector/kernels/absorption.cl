// The absorption stage on the device: Lambert-Beer over the energy bins and
// the detector's response (expected_signal), and counter-based detector noise,
// the same numbers as compute/absorption.py.
//
// Philox4x32-10 keyed by the 64-bit seed; counter = (pixel, view,
// stream << 16 | channel, 0); two 53-bit uniforms in (0, 1) per counter;
// Poisson by CDF inversion below `threshold`, above it
// floor(lam + sqrt(lam) z + (z^2 - 1)/6 + 1/2) with z from Box-Muller.
// Needs double precision. Contraction into fma is off so every operation
// rounds as numpy's does.

#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#pragma OPENCL FP_CONTRACT OFF

static uint4 philox4x32_10(uint4 c, uint2 k)
{
    for (int r = 0; r < 10; ++r) {
        if (r) {
            k.x += 0x9E3779B9u;
            k.y += 0xBB67AE85u;
        }
        const uint hi0 = mul_hi(0xD2511F53u, c.x);
        const uint lo0 = 0xD2511F53u * c.x;
        const uint hi1 = mul_hi(0xCD9E8D57u, c.z);
        const uint lo1 = 0xCD9E8D57u * c.z;
        c = (uint4)(hi1 ^ c.y ^ k.x, lo1, hi0 ^ c.w ^ k.y, lo0);
    }
    return c;
}

static double2 uniforms(uint pixel, uint view, uint word2, uint2 key)
{
    const uint4 x = philox4x32_10((uint4)(pixel, view, word2, 0u), key);
    const double scale = 1.0 / 9007199254740992.0; // 2^-53
    const ulong a = (ulong)(x.x >> 5) * 67108864UL + (ulong)(x.y >> 6);
    const ulong b = (ulong)(x.z >> 5) * 67108864UL + (ulong)(x.w >> 6);
    return (double2)(((double)a + 0.5) * scale, ((double)b + 0.5) * scale);
}

static double poisson(double lam, double u1, double u2, double threshold)
{
    if (!(lam > 0.0))
        return 0.0;
    if (lam < threshold) {
        double p = exp(-lam);
        double cdf = p;
        double k = 0.0;
        while (u1 > cdf) {
            k += 1.0;
            p *= lam / k;
            cdf += p;
            if (!(p > 1e-300) || !(k < lam + 60.0))
                break;
        }
        return k;
    }
    const double z = sqrt(-2.0 * log(u1)) * cos(2.0 * M_PI * u2);
    return fmax(floor(lam + sqrt(lam) * z + (z * z - 1.0) / 6.0 + 0.5), 0.0);
}

// out = s * Poisson(mean / s), s = var / mean: arrays (channels, pixels).
__kernel void compound_poisson(__global double *out,
                               __global const double *mean,
                               __global const double *var,
                               const uint pixels, const uint channels,
                               const uint seed_lo, const uint seed_hi,
                               const uint view, const uint stream,
                               const double threshold)
{
    const uint pixel = get_global_id(0);
    const uint channel = get_global_id(1);
    if (pixel >= pixels || channel >= channels)
        return;
    const size_t index = (size_t)channel * pixels + pixel;
    const double m = mean[index];
    double s = m > 0.0 ? var[index] / m : 1.0;
    if (!(s > 0.0))
        s = 1.0;
    const double2 u = uniforms(pixel, view, (stream << 16) | channel, (uint2)(seed_lo, seed_hi));
    out[index] = s * poisson(m / s, u.x, u.y, threshold);
}

// Standard normal draws (Box-Muller), (channels, pixels).
__kernel void normal(__global double *out, const uint pixels, const uint channels,
                     const uint seed_lo, const uint seed_hi, const uint view, const uint stream)
{
    const uint pixel = get_global_id(0);
    const uint channel = get_global_id(1);
    if (pixel >= pixels || channel >= channels)
        return;
    const double2 u = uniforms(pixel, view, (stream << 16) | channel, (uint2)(seed_lo, seed_hi));
    out[(size_t)channel * pixels + pixel] = sqrt(-2.0 * log(u.x)) * cos(2.0 * M_PI * u.y);
}

// Expected signal per incident photon, (channels, pixels) mean and variance:
// sum over bins b of R[c][b] (Q[c][b]) * f[b] * exp(-sum_m mu[m][b] L[m]).
// One work-item per pixel loops over the bins, so a pixel's path lengths are
// read from memory once per channel. Bins outside a channel's response are
// skipped (photon-counting windows), as numpy skips them, so the sums add the
// same terms in the same order.
__kernel void expected_signal(__global double *mean, __global double *var,
                              __global const float *lengths,    // (materials, pixels) mm
                              __global const double *mu,        // (materials, bins) 1/mm
                              __global const double *fractions, // (bins)
                              __global const double *r,         // (channels, bins)
                              __global const double *q,         // (channels, bins)
                              const uint pixels, const uint materials,
                              const uint bins, const uint channels)
{
    const uint pixel = get_global_id(0);
    if (pixel >= pixels)
        return;
    for (uint c = 0; c < channels; ++c) {
        double m_sum = 0.0, v_sum = 0.0;
        for (uint b = 0; b < bins; ++b) {
            const double weight = r[(size_t)c * bins + b];
            if (weight == 0.0 || fractions[b] == 0.0)
                continue;
            double line = 0.0;
            for (uint m = 0; m < materials; ++m)
                line += mu[(size_t)m * bins + b] * (double)lengths[(size_t)m * pixels + pixel];
            const double photons = fractions[b] * exp(-line);
            m_sum += weight * photons;
            v_sum += q[(size_t)c * bins + b] * photons;
        }
        mean[(size_t)c * pixels + pixel] = m_sum;
        var[(size_t)c * pixels + pixel] = v_sum;
    }
}
