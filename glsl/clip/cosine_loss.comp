#version 460

// The CLIP losses' last step: loss = 1 - cos(a, t) with a = x - base, and its gradient in x,
// dx = -(t / (|a| |t|) - cos · a / |a|²). The global loss has base zero (x the view's image
// embedding, t the prompt's); the directional one has base the content's image embedding and
// t the prompt's text embedding less the source prompt's. Norms are held at least EPS, as
// torch's cosine_similarity holds them, so a = 0 (the view still the content) gives no NaN.
// Both are scaled by `scale` and added to what `loss` and `dx` hold, so that several terms and
// windows sum in place (`clip::loss` zeroes them first).
// One workgroup: an embedding is a few hundred floats.
layout(local_size_x = 256) in;

layout(set = 0, binding = 0) readonly buffer X { float x[]; };
layout(set = 0, binding = 1) readonly buffer Base { float base[]; };
layout(set = 0, binding = 2) readonly buffer Target { float target[]; };
layout(set = 0, binding = 3) buffer Loss { float loss[]; };
layout(set = 0, binding = 4) buffer Dx { float dx[]; };

layout(push_constant) uniform Push {
    uint n;
    float scale;
} pc;

const float EPS = 1e-8;

shared float s_aa[256];
shared float s_at[256];
shared float s_tt[256];

void main() {
    uint tid = gl_LocalInvocationID.x;
    float aa = 0.0, at = 0.0, tt = 0.0;
    for (uint i = tid; i < pc.n; i += 256u) {
        float a = x[i] - base[i];
        aa += a * a;
        at += a * target[i];
        tt += target[i] * target[i];
    }
    s_aa[tid] = aa;
    s_at[tid] = at;
    s_tt[tid] = tt;
    barrier();
    for (uint s = 128u; s > 0u; s >>= 1) {
        if (tid < s) {
            s_aa[tid] += s_aa[tid + s];
            s_at[tid] += s_at[tid + s];
            s_tt[tid] += s_tt[tid + s];
        }
        barrier();
    }
    float na = max(sqrt(s_aa[0]), EPS);
    float nt = max(sqrt(s_tt[0]), EPS);
    float cosine = s_at[0] / (na * nt);
    if (tid == 0u) {
        float l = pc.scale * (1.0 - cosine);
        loss[0] += l;
    }
    for (uint i = tid; i < pc.n; i += 256u) {
        float a = x[i] - base[i];
        float d = -pc.scale * (target[i] / (na * nt) - cosine * a / (na * na));
        dx[i] += d;
    }
}
