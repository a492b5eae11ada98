#version 460

// Seam term over n pairs, w_s·mean‖a − b‖²: rgb holds the field's colours at the pairs' first
// sides (n of them), then at their second sides; grad gets ∓scale·(a − b) for the two sides
// (scale = 2·w_s / n) in the same order, sq the pair's ‖a − b‖² for the loss value.
layout(local_size_x = 256, local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer Rgb { float rgb[]; };   // [2n][3]
layout(set = 0, binding = 1) writeonly buffer Grad { float grad[]; }; // [2n][3]
layout(set = 0, binding = 2) writeonly buffer Sq { float sq[]; };     // [n]

layout(push_constant) uniform Push {
    uint n;
    float scale;
} pc;

void main() {
    uint stride = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    for (uint i = gl_GlobalInvocationID.x; i < pc.n; i += stride) {
        float s = 0.0;
        for (uint c = 0u; c < 3u; c++) {
            float d = rgb[i * 3u + c] - rgb[(pc.n + i) * 3u + c];
            grad[i * 3u + c] = pc.scale * d;
            grad[(pc.n + i) * 3u + c] = -pc.scale * d;
            s += d * d;
        }
        sq[i] = s;
    }
}
