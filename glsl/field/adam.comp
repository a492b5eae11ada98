#version 460

// Adam over the flat parameter buffer. Entries whose gradient is exactly zero (grid cells no
// sample touched) are left alone, as tiny-cuda-nn does, so sparse grids keep their moments.
// The gradient is cleared after use, ready for the next step's accumulation.
layout(local_size_x = 256, local_size_x_id = 0) in;

layout(set = 0, binding = 0) buffer Params { float params[]; };
layout(set = 0, binding = 1) buffer Grads { float grads[]; };
layout(set = 0, binding = 2) buffer M { float m[]; };
layout(set = 0, binding = 3) buffer V { float v[]; };

layout(push_constant) uniform Push {
    uint n;
    float lr;
    float beta1;
    float beta2;
    float eps;
    float bias1;        // 1 - beta1^t
    float bias2;        // 1 - beta2^t
    float weight_decay; // L2 decay added to non-zero gradients
} pc;

void main() {
    uint stride = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    for (uint i = gl_GlobalInvocationID.x; i < pc.n; i += stride) {
        float g = grads[i];
        if (g == 0.0) {
            continue;
        }
        float p = params[i];
        g += pc.weight_decay * p;
        float mi = pc.beta1 * m[i] + (1.0 - pc.beta1) * g;
        float vi = pc.beta2 * v[i] + (1.0 - pc.beta2) * g * g;
        m[i] = mi;
        v[i] = vi;
        params[i] = p - pc.lr * (mi / pc.bias1) / (sqrt(vi / pc.bias2) + pc.eps);
        grads[i] = 0.0;
    }
}
