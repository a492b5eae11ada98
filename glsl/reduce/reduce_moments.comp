#version 460
#extension GL_GOOGLE_include_directive : require
#include "moments.glsl"

// Per-row moments of a [rows][n] float array, one partial (count, mean, M2) per workgroup and row.
// The host runs it again over the partials (INPUT_PARTIALS) until one partial per row is left.
// The workgroup size must be a power of two (tree combine).
layout(local_size_x = 256, local_size_x_id = 0) in;
layout(constant_id = 1) const uint ITEMS = 4;
layout(constant_id = 2) const bool INPUT_PARTIALS = false;

layout(set = 0, binding = 0) readonly buffer Src { float src[]; };
layout(set = 0, binding = 1) writeonly buffer Dst { float dst[]; };

layout(push_constant) uniform Push {
    uint n;              // items per row in this dispatch (elements, or partials)
    uint src_first;      // float offset of row 0 inside the bound range
    uint src_row_stride; // items between rows
    uint dst_first;      // partial index of row 0, chunk 0
    uint dst_row_stride; // partials between rows
} pc;

shared vec3 part[gl_WorkGroupSize.x];

vec3 load_item(uint row, uint i) {
    if (INPUT_PARTIALS) {
        uint at = pc.src_first + (row * pc.src_row_stride + i) * 3u;
        return vec3(src[at], src[at + 1u], src[at + 2u]);
    }
    return vec3(1.0, src[pc.src_first + row * pc.src_row_stride + i], 0.0);
}

void main() {
    uint lid = gl_LocalInvocationID.x;
    uint row = gl_WorkGroupID.y;
    uint wg = gl_WorkGroupSize.x;
    uint base = gl_WorkGroupID.x * wg * ITEMS;

    vec3 m = vec3(0.0);
    for (uint k = 0u; k < ITEMS; ++k) {
        uint i = base + k * wg + lid;
        if (i < pc.n) {
            m = INPUT_PARTIALS ? moments_combine(m, load_item(row, i))
                               : moments_push(m, load_item(row, i).y);
        }
    }
    part[lid] = m;
    barrier();
    for (uint s = wg / 2u; s > 0u; s >>= 1u) {
        if (lid < s) {
            part[lid] = moments_combine(part[lid], part[lid + s]);
        }
        barrier();
    }
    if (lid == 0u) {
        uint at = (pc.dst_first + row * pc.dst_row_stride + gl_WorkGroupID.x) * 3u;
        dst[at] = part[0].x;
        dst[at + 1u] = part[0].y;
        dst[at + 2u] = part[0].z;
    }
}
