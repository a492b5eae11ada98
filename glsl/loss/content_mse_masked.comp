#version 460

// Masked content term at one tap, over [C][positions] features with one weight per position:
// d = feat - target; writes scale·w·d into the tap's gradient (scale = 2·w_c / (C·Σw) for
// w_c·Σ w·d² / (C·Σw)) and d² for the weighted reduction that gives the loss value.
layout(local_size_x = 256, local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer Feat { float feat[]; };
layout(set = 0, binding = 1) readonly buffer Target { float target[]; };
layout(set = 0, binding = 2) readonly buffer Weight { float weight[]; };
layout(set = 0, binding = 3) buffer Grad { float grad[]; };
layout(set = 0, binding = 4) writeonly buffer Sq { float sq[]; };

layout(push_constant) uniform Push {
    uint n;
    uint positions;
    float scale;
    uint accumulate;
} pc;

void main() {
    uint stride = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    for (uint i = gl_GlobalInvocationID.x; i < pc.n; i += stride) {
        float d = feat[i] - target[i];
        float g = pc.scale * weight[i % pc.positions] * d;
        grad[i] = pc.accumulate != 0u ? grad[i] + g : g;
        sq[i] = d * d;
    }
}
