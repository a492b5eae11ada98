#version 460

// Gram style term of one tap, w·mean((G − Ĝ)²) over the C×C entries with G = F·diag(w)·Fᵀ / Σw
// (F·Fᵀ / HW unmasked): from the raw product F·diag(w)·Fᵀ, writes d = scale·(G − Ĝ)
// (scale = 4w / (C²·Σw), so that dL/dF = d·F·diag(w), G being symmetric) and (G − Ĝ)² for the
// reduction that gives the loss value.
layout(local_size_x = 256, local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer Gram { float gram[]; }; // F·diag(w)·Fᵀ, not yet / Σw
layout(set = 0, binding = 1) readonly buffer Target { float target[]; };
layout(set = 0, binding = 2) writeonly buffer Diff { float diff[]; };
layout(set = 0, binding = 3) writeonly buffer Sq { float sq[]; };

layout(push_constant) uniform Push {
    uint n;
    float inv_sum_w;
    float scale;
} pc;

void main() {
    uint stride = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    for (uint i = gl_GlobalInvocationID.x; i < pc.n; i += stride) {
        float d = gram[i] * pc.inv_sum_w - target[i];
        diff[i] = pc.scale * d;
        sq[i] = d * d;
    }
}
