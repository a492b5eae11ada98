#version 460

// 2×2 max-pool, stride 2, over planar [planes][height][width] float32 (planes = images ×
// channels). The output is floor(height/2) × floor(width/2): an odd last row or column is
// dropped, as Caffe's and PyTorch's default (ceil_mode off) pooling do.
layout(local_size_x = 256, local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer Src { float src[]; };
layout(set = 0, binding = 1) writeonly buffer Dst { float dst[]; };

layout(push_constant) uniform Push {
    uint planes;
    uint width;  // input
    uint height; // input
} pc;

void main() {
    uint ow = pc.width / 2u;
    uint oh = pc.height / 2u;
    uint total = pc.planes * ow * oh;
    uint stride = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    for (uint i = gl_GlobalInvocationID.x; i < total; i += stride) {
        uint x = i % ow;
        uint y = (i / ow) % oh;
        uint plane = i / (ow * oh);
        uint at = (plane * pc.height + 2u * y) * pc.width + 2u * x;
        float m = max(max(src[at], src[at + 1u]),
                      max(src[at + pc.width], src[at + pc.width + 1u]));
        dst[i] = m;
    }
}
