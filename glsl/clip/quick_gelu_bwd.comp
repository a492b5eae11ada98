#version 460

// Input gradient of quick_gelu_fwd: with s = sigmoid(1.702·x), dx = dy·(s + 1.702·x·s·(1 − s)).
layout(local_size_x = 256, local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer X { float x[]; };
layout(set = 0, binding = 1) readonly buffer Dy { float dy[]; };
layout(set = 0, binding = 2) writeonly buffer Dx { float dx[]; };

layout(push_constant) uniform Push {
    uint n;
} pc;

void main() {
    uint stride = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    for (uint i = gl_GlobalInvocationID.x; i < pc.n; i += stride) {
        float v = x[i];
        float s = 1.0 / (1.0 + exp(-1.702 * v));
        dx[i] = dy[i] * (s + 1.702 * v * s * (1.0 - s));
    }
}
