#version 460

// Moves attention's heads between the token-major rows of a projection ([tokens][stride], head h
// at columns offset + h·head_width) and the head-major layout the batched matmuls take
// ([heads][tokens][head_width]): out of the rows (q, k or v from the QKV projection, one dispatch
// each), or, with MERGE, back into them (before the output projection, and the QKV gradient).
layout(local_size_x = 256, local_size_x_id = 0) in;
layout(constant_id = 1) const bool MERGE = false;

layout(set = 0, binding = 0) readonly buffer Src { float src[]; };
layout(set = 0, binding = 1) writeonly buffer Dst { float dst[]; };

layout(push_constant) uniform Push {
    uint tokens;
    uint heads;
    uint head_width;
    uint stride; // the token-major row's length
    uint offset; // the first column of head 0 in a token-major row
} pc;

void main() {
    uint n = pc.tokens * pc.heads * pc.head_width;
    uint step = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    // i indexes the head-major layout.
    for (uint i = gl_GlobalInvocationID.x; i < n; i += step) {
        uint d = i % pc.head_width;
        uint t = (i / pc.head_width) % pc.tokens;
        uint h = i / (pc.head_width * pc.tokens);
        uint at = t * pc.stride + pc.offset + h * pc.head_width + d;
        if (MERGE) {
            dst[at] = src[i];
        } else {
            dst[i] = src[at];
        }
    }
}
