#version 460

// Gradient of one tap's mean/std style term, (scale/2) · Σ_c (μ_c − μ̂_c)² + (σ_c − σ̂_c)² (the
// host folds the term's weight and its normalisation into scale: the mean over channels and
// taps, the feature unit), with the statistics over the positions p of channel c weighted by
// w_p: μ_c = Σ_p w_p F / Σw and σ_c = sqrt(Σ_p w_p (F − μ_c)² / Σw + eps):
//   dL/dF[c,p] = scale · w_p / Σw · ((μ_c − μ̂_c) + (σ_c − σ̂_c) (F[c,p] − μ_c) / σ_c).
// `moments` holds (Σw, mean, M2) triplets: those of `masked_moments.comp` when MASKED, else the
// (count, mean, M2) of `reduce_moments.comp`, with w_p = 1 and no weight read. Each invocation
// reads its channel's few values instead of a separate per-channel pass.
layout(local_size_x = 256, local_size_x_id = 0) in;
layout(constant_id = 1) const bool MASKED = false;

layout(set = 0, binding = 0) readonly buffer Feat { float feat[]; };
layout(set = 0, binding = 1) readonly buffer Weight { float weight[]; }; // [pixels], if MASKED
layout(set = 0, binding = 2) readonly buffer Moments { float moments[]; };
layout(set = 0, binding = 3) readonly buffer Target { float target[]; }; // [C][mean, std]
layout(set = 0, binding = 4) buffer Grad { float grad[]; };

layout(push_constant) uniform Push {
    uint channels;
    uint pixels;
    float scale;
    float eps;
    uint accumulate;
} pc;

void main() {
    uint total = pc.channels * pc.pixels;
    uint stride = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    for (uint i = gl_GlobalInvocationID.x; i < total; i += stride) {
        uint c = i / pc.pixels;
        float sum_w = moments[c * 3u];
        float mean = moments[c * 3u + 1u];
        float sigma = sqrt(moments[c * 3u + 2u] / sum_w + pc.eps);
        float w = MASKED ? weight[i - c * pc.pixels] : 1.0;
        float g = pc.scale * w / sum_w
                  * ((mean - target[c * 2u]) + (sigma - target[c * 2u + 1u]) * (feat[i] - mean) / sigma);
        grad[i] = pc.accumulate != 0u ? grad[i] + g : g;
    }
}
