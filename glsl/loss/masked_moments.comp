#version 460
#extension GL_GOOGLE_include_directive : require
#include "moments.glsl"

// Weighted moments (Σw, mean, M2) of each row of a [rows][n] array, with one weight per column
// (a mask shared by all channels). One workgroup per row: at loss sizes (n ≤ 65536 positions)
// that needs no second pass. Weighted triplets combine exactly like counted ones.
layout(local_size_x = 256) in; // a power of two (tree combine)

layout(set = 0, binding = 0) readonly buffer Src { float src[]; };
layout(set = 0, binding = 1) readonly buffer Weight { float weight[]; };
layout(set = 0, binding = 2) writeonly buffer Dst { float dst[]; };

layout(push_constant) uniform Push {
    uint n;
} pc;

shared vec3 part[gl_WorkGroupSize.x];

void main() {
    uint lid = gl_LocalInvocationID.x;
    uint row = gl_WorkGroupID.x;
    vec3 m = vec3(0.0);
    for (uint i = lid; i < pc.n; i += gl_WorkGroupSize.x) {
        float w = weight[i];
        if (w > 0.0) {
            float x = src[row * pc.n + i];
            float count = m.x + w;
            float delta = x - m.y;
            float mean = m.y + delta * (w / count);
            m = vec3(count, mean, m.z + w * delta * (x - mean));
        }
    }
    part[lid] = m;
    barrier();
    for (uint s = gl_WorkGroupSize.x / 2u; s > 0u; s >>= 1u) {
        if (lid < s) {
            part[lid] = moments_combine(part[lid], part[lid + s]);
        }
        barrier();
    }
    if (lid == 0u) {
        dst[row * 3u] = part[0].x;
        dst[row * 3u + 1u] = part[0].y;
        dst[row * 3u + 2u] = part[0].z;
    }
}
