#version 460

// Input gradient of layer_norm_fwd: with x̂ = (x − mean)·inv and g = dy·weight,
// dx = inv·(g − mean(g) − x̂·mean(g·x̂)), per row. The weights are frozen (CLIP guides, it is
// not trained), so no weight gradient is formed. One workgroup per row.
layout(local_size_x = 64, local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer X { float x[]; };
layout(set = 0, binding = 1) readonly buffer Weight { float weight[]; };
layout(set = 0, binding = 2) readonly buffer Stats { float stats[]; }; // [rows][2]
layout(set = 0, binding = 3) readonly buffer Dy { float dy[]; };
layout(set = 0, binding = 4) writeonly buffer Dx { float dx[]; };

layout(push_constant) uniform Push {
    uint rows;
    uint width;
} pc;

shared vec2 part[gl_WorkGroupSize.x];

vec2 workgroup_sum(vec2 v) {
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
    float mean = stats[row * 2u];
    float inv = stats[row * 2u + 1u];
    vec2 s = vec2(0.0);
    for (uint i = lid; i < pc.width; i += gl_WorkGroupSize.x) {
        float g = dy[at + i] * weight[i];
        s += vec2(g, g * (x[at + i] - mean) * inv);
    }
    vec2 m = workgroup_sum(s) / float(pc.width);
    for (uint i = lid; i < pc.width; i += gl_WorkGroupSize.x) {
        float g = dy[at + i] * weight[i];
        float xhat = (x[at + i] - mean) * inv;
        dx[at + i] = inv * (g - m.x - xhat * m.y);
    }
}
