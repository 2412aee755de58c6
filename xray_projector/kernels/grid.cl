// An anti-scatter grid's penetrable strips (compute/physics/grid.py has the closed form and its
// derivation, docs/physics.md "Septal penetration"): the share of photons passed, averaged over
// the entry position in a pitch. strips: (pitch, thickness, height) mm; tan_across: the tangent
// of the photon's angle to the strips across them; secant: its path through the grid over the
// height; mu_strip, mu_space: 1/mm at the photon's energy.

// F(y): the width of strip in [0, y], strips starting at 0, 1 pitch, ...
static float strip_width_below(float y, float3 strips)
{
    const float whole = floor(y / strips.x);
    return whole * strips.y + fmin(y - whole * strips.x, strips.y);
}

// The mean of exp(-a) over a linear run of a from a0 to a1.
static float mean_exp(float a0, float a1)
{
    const float low = fmin(a0, a1), step = fabs(a1 - a0);
    return exp(-low) * (step < 1e-4f ? 1.0f - 0.5f * step : -expm1(-step) / step);
}

static float strip_transmission(float tan_across, float secant, float mu_strip, float mu_space, float3 strips)
{
    const float shift = strips.z * fabs(tan_across), excess = (mu_strip - mu_space) * strips.z * secant;
    const float space = exp(-mu_space * strips.z * secant) / strips.x;
    if (shift < fmin(strips.y, strips.x - strips.y))  // one face crossed at most: the pieces in closed form,
        return space * ((strips.y - shift) * exp(-excess) + (strips.x - strips.y - shift)  // free of F's cancellation
                        + 2.0f * shift * mean_exp(0.0f, excess));
    float faces[5] = {0.0f, strips.y, fmod(strips.x - fmod(shift, strips.x), strips.x),
                      fmod(strips.x + strips.y - fmod(shift, strips.x), strips.x), strips.x};
    for (int i = 1; i < 4; ++i)  // sort the three inner faces (insertion)
        for (int j = i; j > 0 && faces[j] < faces[j - 1]; --j) {
            const float swap = faces[j];
            faces[j] = faces[j - 1];
            faces[j - 1] = swap;
        }
    float sum = 0.0f, before = excess * (strip_width_below(shift, strips) - 0.0f) / shift;
    for (int i = 1; i < 5; ++i) {
        const float x = faces[i];
        const float after = excess * (strip_width_below(x + shift, strips) - strip_width_below(x, strips)) / shift;
        sum += (x - faces[i - 1]) * mean_exp(before, after);
        before = after;
    }
    return space * sum;
}
