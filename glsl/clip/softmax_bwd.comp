#version 460

// Input gradient of softmax_fwd through its output y: dx = scale·y·(dy − Σ y·dy) per row. The
// masked columns have y = 0, so their dx is 0 without a mask here. One workgroup per row.
layout(local_size_x = 64, local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer Y { float y[]; };
layout(set = 0, binding = 1) readonly buffer Dy { float dy[]; };
layout(set = 0, binding = 2) writeonly buffer Dx { float dx[]; };

layout(push_constant) uniform Push {
    uint rows;
    uint width;
    float scale;
} pc;

shared float part[gl_WorkGroupSize.x];

float workgroup_sum(float v) {
    uint lid = gl_LocalInvocationID.x;
    part[lid] = v;
    barrier();
    for (uint s = gl_WorkGroupSize.x / 2u; s > 0u; s >>= 1u) {
        if (lid < s) {
            part[lid] += part[lid + s];
        }
        barrier();
    }
    return part[0];
}

void main() {
    uint row = gl_WorkGroupID.x;
    uint lid = gl_LocalInvocationID.x;
    uint at = row * pc.width;
    float s = 0.0;
    for (uint i = lid; i < pc.width; i += gl_WorkGroupSize.x) {
        s += y[at + i] * dy[at + i];
    }
    float dot = workgroup_sum(s);
    for (uint i = lid; i < pc.width; i += gl_WorkGroupSize.x) {
        dx[at + i] = pc.scale * y[at + i] * (dy[at + i] - dot);
    }
}
