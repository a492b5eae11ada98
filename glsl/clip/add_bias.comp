#version 460

// y[r][c] += bias[c] over y's [rows][width]: a linear layer's bias, after its matmul.
layout(local_size_x = 256, local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer Bias { float bias[]; };
layout(set = 0, binding = 1) buffer Y { float y[]; };

layout(push_constant) uniform Push {
    uint n; // rows·width
    uint width;
} pc;

void main() {
    uint step = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    for (uint i = gl_GlobalInvocationID.x; i < pc.n; i += step) {
        y[i] += bias[i % pc.width];
    }
}
