#version 460

// Content term at one tap: d = feat - target; writes scale·d into the tap's gradient (2·w/M for
// w·mean(d²) over M elements) and d² for the reduction that gives the loss value.
layout(local_size_x = 256, local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer Feat { float feat[]; };
layout(set = 0, binding = 1) readonly buffer Target { float target[]; };
layout(set = 0, binding = 2) buffer Grad { float grad[]; };
layout(set = 0, binding = 3) writeonly buffer Sq { float sq[]; };

layout(push_constant) uniform Push {
    uint n;
    float scale;
    uint accumulate;
} pc;

void main() {
    uint stride = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    for (uint i = gl_GlobalInvocationID.x; i < pc.n; i += stride) {
        float d = feat[i] - target[i];
        float g = pc.scale * d;
        grad[i] = pc.accumulate != 0u ? grad[i] + g : g;
        sq[i] = d * d;
    }
}
