#version 460

// dst[i] = src[i] over vec4s, grid-stride so that any length fits the dispatch limits. The
// bandwidth benchmark and buffer-to-buffer moves that must run inside a compute stream use it.
layout(local_size_x = 256, local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer Src { vec4 src[]; };
layout(set = 0, binding = 1) writeonly buffer Dst { vec4 dst[]; };

layout(push_constant) uniform Push {
    uint n4;
} pc;

void main() {
    uint stride = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    for (uint i = gl_GlobalInvocationID.x; i < pc.n4; i += stride) {
        dst[i] = src[i];
    }
}
