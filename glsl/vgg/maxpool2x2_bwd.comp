#version 460

// Input gradient of the 2×2 stride-2 max-pool: each window's output gradient goes to the one
// input that was its maximum; ties go to the first in scan order (top-left, top-right,
// bottom-left, bottom-right), a strict '>' scan. Inputs in a dropped odd row or column get zero.
// One invocation per input element recomputes its window's argmax, so no two write one element.
layout(local_size_x = 256, local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer Src { float src[]; };        // pool input
layout(set = 0, binding = 1) readonly buffer GradOut { float grad_out[]; };
layout(set = 0, binding = 2) buffer GradIn { float grad_in[]; };

layout(push_constant) uniform Push {
    uint planes;
    uint width;  // input
    uint height; // input
    uint accumulate;
} pc;

void main() {
    uint ow = pc.width / 2u;
    uint oh = pc.height / 2u;
    uint total = pc.planes * pc.width * pc.height;
    uint stride = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    for (uint i = gl_GlobalInvocationID.x; i < total; i += stride) {
        uint x = i % pc.width;
        uint y = (i / pc.width) % pc.height;
        uint plane = i / (pc.width * pc.height);
        float g = 0.0;
        if (x / 2u < ow && y / 2u < oh) {
            uint at = (plane * pc.height + (y & ~1u)) * pc.width + (x & ~1u);
            uint best = at;
            float m = src[at];
            uint cand[3] = uint[3](at + 1u, at + pc.width, at + pc.width + 1u);
            for (uint k = 0u; k < 3u; ++k) {
                float v = src[cand[k]];
                if (v > m) {
                    m = v;
                    best = cand[k];
                }
            }
            if (best == i) {
                g = grad_out[(plane * oh + y / 2u) * ow + x / 2u];
            }
        }
        grad_in[i] = pc.accumulate != 0u ? grad_in[i] + g : g;
    }
}
