#version 460

// Softmax of each row of x ([rows][width]), attention's: y = softmax(scale·x), with the row's
// largest scaled value taken out before exp. With `causal`, row r is query token q = r mod width
// and sees columns 0..=q only (the text tower's mask, alike for every head's square block); the
// masked columns get 0. One workgroup per row.
layout(local_size_x = 64, local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer X { float x[]; };
layout(set = 0, binding = 1) writeonly buffer Y { float y[]; };

layout(push_constant) uniform Push {
    uint rows;
    uint width;
    float scale;
    uint causal; // 1: the causal mask
} pc;

shared float part[gl_WorkGroupSize.x];

// The workgroup's maximum (`take_max`) or sum of its threads' `v` (a power-of-two tree).
float workgroup_reduce(float v, bool take_max) {
    uint lid = gl_LocalInvocationID.x;
    part[lid] = v;
    barrier();
    for (uint s = gl_WorkGroupSize.x / 2u; s > 0u; s >>= 1u) {
        if (lid < s) {
            part[lid] = take_max ? max(part[lid], part[lid + s]) : part[lid] + part[lid + s];
        }
        barrier();
    }
    float total = part[0];
    barrier();
    return total;
}

void main() {
    uint row = gl_WorkGroupID.x;
    uint lid = gl_LocalInvocationID.x;
    uint at = row * pc.width;
    uint seen = pc.causal != 0u ? row % pc.width + 1u : pc.width;
    float m = -3.402823e38;
    for (uint i = lid; i < seen; i += gl_WorkGroupSize.x) {
        m = max(m, pc.scale * x[at + i]);
    }
    m = workgroup_reduce(m, true);
    float s = 0.0;
    for (uint i = lid; i < seen; i += gl_WorkGroupSize.x) {
        s += exp(pc.scale * x[at + i] - m);
    }
    float inv = 1.0 / workgroup_reduce(s, false);
    for (uint i = lid; i < pc.width; i += gl_WorkGroupSize.x) {
        y[at + i] = i < seen ? exp(pc.scale * x[at + i] - m) * inv : 0.0;
    }
}
