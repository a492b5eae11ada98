#version 460

// Content term at one tap, over [C][positions] features: d = feat − target; writes scale·w·d into
// the tap's gradient and d² for the reduction that gives the loss value. Masked, w is the
// position's weight and scale = 2·w_c / (C·Σw·u²), for w_c·Σ w·d² / (C·Σw·u²) with u the size of
// one unit of the 0-1 image at the network's input; unmasked, w = 1 and no weight is read
// (Σw = positions: w_c·mean(d²) / u²).
layout(local_size_x = 256, local_size_x_id = 0) in;
layout(constant_id = 1) const bool MASKED = false;

layout(set = 0, binding = 0) readonly buffer Feat { float feat[]; };
layout(set = 0, binding = 1) readonly buffer Target { float target[]; };
layout(set = 0, binding = 2) readonly buffer Weight { float weight[]; }; // [positions], if MASKED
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
        float g = pc.scale * d;
        if (MASKED) {
            g *= weight[i % pc.positions];
        }
        grad[i] = pc.accumulate != 0u ? grad[i] + g : g;
        sq[i] = d * d;
    }
}
