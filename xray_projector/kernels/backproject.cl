// Voxel-driven cone-beam backprojection (FDK step 4), see compute/fdk.py.
//
// volume[(k * ny + j) * nx + i] += sum over views of q_view(u, v) / w^2, where
// (u w, v w, w) = P_view (x, y, z, 1), P's third row a unit vector so w is
// the voxel's depth along the central ray in mm, and q_view is sampled by
// bilinear interpolation with zeros outside the detector. The filtered
// projections already carry every other weight (cosine, redundancy,
// angular step, D^2).

static float sample(__global const float *image, int width, int height, int i, int j)
{
    if (i < 0 || j < 0 || i >= width || j >= height)
        return 0.0f;
    return image[(size_t)j * (size_t)width + (size_t)i];
}

static float bilinear(__global const float *image, int width, int height, float u, float v)
{
    // Clamp far-away coordinates so the integer conversion stays defined.
    u = clamp(u, -2.0f, (float)width + 1.0f);
    v = clamp(v, -2.0f, (float)height + 1.0f);
    float fi = floor(u);
    float fj = floor(v);
    float a = u - fi;
    float b = v - fj;
    int i = (int)fi;
    int j = (int)fj;
    return (1.0f - a) * (1.0f - b) * sample(image, width, height, i, j)
         + a * (1.0f - b) * sample(image, width, height, i + 1, j)
         + (1.0f - a) * b * sample(image, width, height, i, j + 1)
         + a * b * sample(image, width, height, i + 1, j + 1);
}

__kernel void backproject(__global float *volume,
                          __global const float *projections, // (views, height, width)
                          __global const float *matrices,    // (views, 12), row-major 3x4
                          const int views, const int width, const int height,
                          const int nx, const int ny, const int nz,
                          const float x0, const float y0, const float z0,
                          const float sx, const float sy, const float sz)
{
    const int i = get_global_id(0);
    const int j = get_global_id(1);
    const int k = get_global_id(2);
    if (i >= nx || j >= ny || k >= nz)
        return;
    const float x = x0 + (float)i * sx;
    const float y = y0 + (float)j * sy;
    const float z = z0 + (float)k * sz;
    const size_t plane = (size_t)width * (size_t)height;
    float acc = 0.0f;
    for (int view = 0; view < views; ++view) {
        __global const float *m = matrices + 12 * view;
        const float w = m[8] * x + m[9] * y + m[10] * z + m[11];
        if (w <= 0.0f)
            continue;
        const float inv = 1.0f / w;
        const float u = (m[0] * x + m[1] * y + m[2] * z + m[3]) * inv;
        const float v = (m[4] * x + m[5] * y + m[6] * z + m[7]) * inv;
        acc += bilinear(projections + (size_t)view * plane, width, height, u, v) * inv * inv;
    }
    volume[((size_t)k * (size_t)ny + (size_t)j) * (size_t)nx + (size_t)i] += acc;
}
