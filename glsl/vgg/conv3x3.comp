#version 460

// 3×3 convolution, zero padding 1, stride 1, over planar NCHW float32, plus bias and an optional
// ReLU. The same kernel is the input-gradient pass of a convolution: bound to the transposed,
// spatially flipped weights (host side: `vgg::ops::pack_conv_input_grad`), without bias or ReLU,
// it computes dL/dx from the ReLU-masked dL/dy.
//
// Each invocation owns PX consecutive pixels of one row and 4·OCV output channels (OCV vec4
// accumulators per pixel). The output-channel block depends only on the workgroup, so every
// weight load has a workgroup-uniform address: lavapipe turns those into one scalar load and a
// broadcast, leaving the per-lane input loads (PX+2 per input row) as the only gathers, each
// reused by 3·4·OCV FMAs.
layout(local_size_x = 64, local_size_x_id = 0) in;
layout(constant_id = 1) const uint PX = 4;
layout(constant_id = 2) const uint OCV = 2;
layout(constant_id = 3) const bool RELU = true;

layout(set = 0, binding = 0) readonly buffer Src { float src[]; };
// [cout_padded / 4][cin][ky * 3 + kx], 4 output channels per vec4.
layout(set = 0, binding = 1) readonly buffer Weights { vec4 w[]; };
layout(set = 0, binding = 2) readonly buffer Bias { vec4 bias[]; };
layout(set = 0, binding = 3) buffer Dst { float dst[]; };

layout(push_constant) uniform Push {
    uint cin;
    uint cout;
    uint width;
    uint height;
    uint accumulate; // 1: dst += result (gradients meeting at a tap), 0: dst = result
} pc;

vec4 acc[OCV * PX];
float row[PX + 2u];

void main() {
    uint img = gl_WorkGroupID.z;
    uint group0 = gl_WorkGroupID.y * OCV; // first vec4 group of output channels
    uint blocks_per_row = (pc.width + PX - 1u) / PX;
    uint block = gl_GlobalInvocationID.x;
    bool in_range = block < blocks_per_row * pc.height;
    // Inactive invocations compute a clamped block and skip only the stores, so that no branch
    // makes the weight addresses look divergent.
    uint y = min(block / blocks_per_row, pc.height - 1u);
    int x0 = int((block % blocks_per_row) * PX);
    uint plane = pc.width * pc.height;
    int w_last = int(pc.width) - 1;

    for (uint i = 0u; i < OCV * PX; ++i) {
        acc[i] = vec4(0.0);
    }
    for (uint ci = 0u; ci < pc.cin; ++ci) {
        uint chan = (img * pc.cin + ci) * plane;
        for (uint ky = 0u; ky < 3u; ++ky) {
            int yy = int(y + ky) - 1;
            bool row_ok = yy >= 0 && yy < int(pc.height);
            uint at = chan + uint(clamp(yy, 0, int(pc.height) - 1)) * pc.width;
            for (uint j = 0u; j < PX + 2u; ++j) {
                int xx = x0 + int(j) - 1;
                float v = src[at + uint(clamp(xx, 0, w_last))];
                row[j] = (row_ok && xx >= 0 && xx <= w_last) ? v : 0.0;
            }
            for (uint g = 0u; g < OCV; ++g) {
                uint wat = ((group0 + g) * pc.cin + ci) * 9u + ky * 3u;
                vec4 w0 = w[wat];
                vec4 w1 = w[wat + 1u];
                vec4 w2 = w[wat + 2u];
                for (uint p = 0u; p < PX; ++p) {
                    acc[g * PX + p] += row[p] * w0 + row[p + 1u] * w1 + row[p + 2u] * w2;
                }
            }
        }
    }

    if (!in_range) {
        return;
    }
    for (uint g = 0u; g < OCV; ++g) {
        vec4 b = bias[group0 + g];
        for (uint p = 0u; p < PX; ++p) {
            uint x = uint(x0) + p;
            vec4 v = acc[g * PX + p] + b;
            if (RELU) {
                v = max(v, vec4(0.0));
            }
            for (uint c = 0u; c < 4u; ++c) {
                uint co = (group0 + g) * 4u + c;
                if (x < pc.width && co < pc.cout) {
                    uint o = ((img * pc.cout + co) * pc.height + y) * pc.width + x;
                    dst[o] = pc.accumulate != 0u ? dst[o] + v[c] : v[c];
                }
            }
        }
    }
}
