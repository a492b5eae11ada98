#version 460

// Gradient of the global style term of one tap, w · Σ_c (μ_c − μ̂_c)² + (σ_c − σ̂_c)², with
// σ_c = sqrt(var_c + eps) over the H·W pixels of channel c:
//   dL/dF[c,p] = 2w · ((μ_c − μ̂_c) / HW + (σ_c − σ̂_c) (F[c,p] − μ_c) / (HW σ_c)).
// `moments` holds the (count, mean, M2) triplets of `reduce_moments.comp`; each invocation reads
// its channel's few values instead of a separate per-channel pass.
layout(local_size_x = 256, local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer Feat { float feat[]; };
layout(set = 0, binding = 1) readonly buffer Moments { float moments[]; };
layout(set = 0, binding = 2) readonly buffer Target { float target[]; }; // [C][mean, std]
layout(set = 0, binding = 3) buffer Grad { float grad[]; };

layout(push_constant) uniform Push {
    uint channels;
    uint pixels;
    float scale; // 2w
    float eps;
    uint accumulate;
} pc;

void main() {
    uint total = pc.channels * pc.pixels;
    uint stride = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    float inv_n = 1.0 / float(pc.pixels);
    for (uint i = gl_GlobalInvocationID.x; i < total; i += stride) {
        uint c = i / pc.pixels;
        float mean = moments[c * 3u + 1u];
        float sigma = sqrt(moments[c * 3u + 2u] * inv_n + pc.eps);
        float g = pc.scale * inv_n * ((mean - target[c * 2u])
                  + (sigma - target[c * 2u + 1u]) * (feat[i] - mean) / sigma);
        grad[i] = pc.accumulate != 0u ? grad[i] + g : g;
    }
}
