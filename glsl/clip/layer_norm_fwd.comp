#version 460

// Layer norm of each row of x ([rows][width]): y = (x − mean)·inv·weight + bias, inv =
// 1/sqrt(var + eps), with the mean and the (biased) variance taken in two passes over the row.
// One workgroup per row; stats gets (mean, inv) of each row for the backward pass.
layout(local_size_x = 64, local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer X { float x[]; };
layout(set = 0, binding = 1) readonly buffer Weight { float weight[]; };
layout(set = 0, binding = 2) readonly buffer Bias { float bias[]; };
layout(set = 0, binding = 3) writeonly buffer Y { float y[]; };
layout(set = 0, binding = 4) writeonly buffer Stats { float stats[]; }; // [rows][2]

layout(push_constant) uniform Push {
    uint rows;
    uint width;
    float eps;
} pc;

shared float part[gl_WorkGroupSize.x];

// The workgroup's sum of its threads' `v` (a power-of-two tree).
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
    float total = part[0];
    barrier();
    return total;
}

void main() {
    uint row = gl_WorkGroupID.x;
    uint lid = gl_LocalInvocationID.x;
    uint at = row * pc.width;
    float s = 0.0;
    for (uint i = lid; i < pc.width; i += gl_WorkGroupSize.x) {
        s += x[at + i];
    }
    float mean = workgroup_sum(s) / float(pc.width);
    float q = 0.0;
    for (uint i = lid; i < pc.width; i += gl_WorkGroupSize.x) {
        float d = x[at + i] - mean;
        q += d * d;
    }
    float inv = inversesqrt(workgroup_sum(q) / float(pc.width) + pc.eps);
    for (uint i = lid; i < pc.width; i += gl_WorkGroupSize.x) {
        y[at + i] = (x[at + i] - mean) * inv * weight[i] + bias[i];
    }
    if (lid == 0u) {
        stats[row * 2u] = mean;
        stats[row * 2u + 1u] = inv;
    }
}
