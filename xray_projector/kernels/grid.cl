// An anti-scatter grid's penetrable strips (compute/physics/grid.py has the closed form and its
// derivation, docs/physics.md "Septal penetration"): the share of photons passed, averaged over
// the entry position in a pitch. strips: (pitch, thickness, height) mm. The pieces of the pitch
// depend on the photon's direction only, so a caller finds them once per direction
// (strip_pieces) and passes them to strip_pass at each energy.

// The pitch cut at the entry positions where x or x + s meets a strip face (s: the sideways
// travel across the grid): each piece's width and the share g of the sideways travel in the
// strips at its ends, linear in between.
typedef struct {
    float width[4];
    float share[5];
} StripPieces;

// F(y): the width of strip in [0, y], strips starting at 0, 1 pitch, ...
static float strip_width_below(float y, float3 strips)
{
    const float whole = floor(y / strips.x);
    return whole * strips.y + fmin(y - whole * strips.x, strips.y);
}

// tan_across: the tangent of the photon's angle to the strips, across them.
static StripPieces strip_pieces(float tan_across, float3 strips)
{
    const float p = strips.x, t = strips.y, shift = strips.z * fabs(tan_across);
    StripPieces pieces;
    float faces[5];
    if (shift < fmin(t, p - t)) {  // one face crossed at most: the pieces in closed form (no cancellation in F)
        const float at[5] = {0.0f, t - shift, t, p - shift, p}, share[5] = {1.0f, 1.0f, 0.0f, 0.0f, 1.0f};
        for (int i = 0; i < 5; ++i) {
            faces[i] = at[i];
            pieces.share[i] = share[i];
        }
    } else {
        const float back = fmod(shift, p);
        const float at[5] = {0.0f, t, fmod(p - back, p), fmod(p + t - back, p), p};
        for (int i = 0; i < 5; ++i)
            faces[i] = at[i];
        for (int i = 2; i < 4; ++i)  // faces 0, t and p stay in place; insert the two others
            for (int j = i; j > 0 && faces[j] < faces[j - 1]; --j) {
                const float swap = faces[j];
                faces[j] = faces[j - 1];
                faces[j - 1] = swap;
            }
        for (int i = 0; i < 5; ++i)
            pieces.share[i] = (strip_width_below(faces[i] + shift, strips) - strip_width_below(faces[i], strips)) / shift;
    }
    for (int i = 0; i < 4; ++i)
        pieces.width[i] = faces[i + 1] - faces[i];
    return pieces;
}

// The share passed at one energy: secant, the path through the grid over its height; mu_strip,
// mu_space: 1/mm at the photon's energy.
static float strip_pass(const StripPieces *pieces, float secant, float mu_strip, float mu_space, float3 strips)
{
    const float excess = (mu_strip - mu_space) * strips.z * secant;
    float sum = 0.0f, before = exp(-excess * pieces->share[0]);
    for (int i = 0; i < 4; ++i) {
        const float after = exp(-excess * pieces->share[i + 1]);
        const float d = excess * (pieces->share[i + 1] - pieces->share[i]);
        // the mean of exp(-a) over the piece; a series where the difference would cancel
        sum += pieces->width[i] * (fabs(d) < 1e-2f ? before * (1.0f - d * (0.5f - d / 6.0f)) : (before - after) / d);
        before = after;
    }
    return exp(-mu_space * strips.z * secant) * sum / strips.x;
}
