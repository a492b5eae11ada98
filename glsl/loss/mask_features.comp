#version 460

// out = feat · w over [C][positions] features with one weight per position: the F·diag(w) of the
// masked Gram matrix G = F·diag(w)·Fᵀ / Σw and of its gradient dL/dF = D·F·diag(w).
layout(local_size_x = 256, local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer Feat { float feat[]; };
layout(set = 0, binding = 1) readonly buffer Weight { float weight[]; };
layout(set = 0, binding = 2) writeonly buffer Out { float dst[]; };

layout(push_constant) uniform Push {
    uint n;
    uint positions;
} pc;

void main() {
    uint stride = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    for (uint i = gl_GlobalInvocationID.x; i < pc.n; i += stride) {
        dst[i] = feat[i] * weight[i % pc.positions];
    }
}
