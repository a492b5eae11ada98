#version 460

// Masks a gradient by the ReLU that produced `act`: grad *= (act > 0). At exactly zero the ReLU's
// derivative is taken as 0 (the output was clamped there).
layout(local_size_x = 256, local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer Act { float act[]; };
layout(set = 0, binding = 1) buffer Grad { float grad[]; };

layout(push_constant) uniform Push {
    uint n;
} pc;

void main() {
    uint stride = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    for (uint i = gl_GlobalInvocationID.x; i < pc.n; i += stride) {
        if (act[i] <= 0.0) {
            grad[i] = 0.0;
        }
    }
}
