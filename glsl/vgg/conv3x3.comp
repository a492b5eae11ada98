#version 460
// variant: SHARED_WEIGHTS
#ifdef SHARED_WEIGHTS
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_ballot : require
#endif

// 3×3 convolution, zero padding 1, stride 1, over planar NCHW float32, plus bias and an optional
// ReLU. The same kernel is the input-gradient pass of a convolution: bound to the transposed,
// spatially flipped weights (host side: `vgg::ops::pack_conv_input_grad`), without bias or ReLU,
// it computes dL/dx from the ReLU-masked dL/dy.
//
// Each invocation owns PX consecutive pixels of one row and 4·OCV output channels (OCV vec4
// accumulators per pixel). The output-channel block depends only on the workgroup, so every
// invocation needs the same 9·OCV weight vec4s per input channel. A GPU serves such loads from
// a scalar or broadcast cache. lavapipe (Mesa 25.0) does not: it treats an address as uniform
// only if it is built from constants and push constants, so inside the channel loop every load
// is a per-lane loop of scalar loads. With SHARED_WEIGHTS the 8 lanes of each subgroup octet
// fetch distinct vec4s and hand them round with subgroupBroadcast: a lane makes 3 loads per
// input channel instead of 18, which made the convolutions 2-3× faster on lavapipe (README, "The
// VGG-19 loss network"). The host picks this variant where that is faster
// (`gpu::Context::prefers_shared_loads`).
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

// The weight vec4s one input channel needs: [group][ky * 3 + kx].
const uint ITEMS = 9u * OCV;
vec4 wt[ITEMS];
vec4 acc[OCV * PX];
float row[PX + 2u];

#ifdef SHARED_WEIGHTS
const uint FETCHES = (ITEMS + 7u) / 8u;
vec4 fetched[FETCHES];
#endif

// Fills wt with the weights of input channel ci for this workgroup's channel block.
void load_weights(uint group0, uint ci) {
    uint first = (group0 * pc.cin + ci) * 9u;
    uint group_stride = pc.cin * 9u;
#ifdef SHARED_WEIGHTS
    // Lane l of an octet fetches items l, l + 8, …; the last item repeats past the end.
    uint lane = gl_SubgroupInvocationID % 8u;
    for (uint f = 0u; f < FETCHES; ++f) {
        uint item = min(f * 8u + lane, ITEMS - 1u);
        fetched[f] = w[first + (item / 9u) * group_stride + item % 9u];
    }
    for (uint k = 0u; k < ITEMS; ++k) {
        wt[k] = subgroupBroadcast(fetched[k / 8u], k % 8u);
    }
#else
    for (uint k = 0u; k < ITEMS; ++k) {
        wt[k] = w[first + (k / 9u) * group_stride + k % 9u];
    }
#endif
}

void main() {
    uint img = gl_WorkGroupID.z;
    uint group0 = gl_WorkGroupID.y * OCV; // first vec4 group of output channels
    uint blocks_per_row = (pc.width + PX - 1u) / PX;
    uint block = gl_GlobalInvocationID.x;
    bool in_range = block < blocks_per_row * pc.height;
    // Inactive invocations compute a clamped block and skip only the stores: every lane takes
    // part in the weight exchange, and no branch makes the weight addresses look divergent.
    uint y = min(block / blocks_per_row, pc.height - 1u);
    int x0 = int((block % blocks_per_row) * PX);
    uint plane = pc.width * pc.height;
    int w_last = int(pc.width) - 1;

    for (uint i = 0u; i < OCV * PX; ++i) {
        acc[i] = vec4(0.0);
    }
    for (uint ci = 0u; ci < pc.cin; ++ci) {
        load_weights(group0, ci);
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
                vec4 w0 = wt[g * 9u + ky * 3u];
                vec4 w1 = wt[g * 9u + ky * 3u + 1u];
                vec4 w2 = wt[g * 9u + ky * 3u + 2u];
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
