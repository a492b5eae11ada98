#version 460
#extension GL_EXT_control_flow_attributes : require

// 3×3 convolution, zero padding 1, stride 1, over planar NCHW float32, plus bias and an optional
// ReLU. The same kernel is the input-gradient pass of a convolution: bound to the transposed,
// spatially flipped weights (host side: `vgg::ops::pack_conv_input_grad`), without bias or ReLU,
// it computes dL/dx from the ReLU-masked dL/dy.
//
// One dispatch covers CHUNK input channels (from `pc.ci0`) and 4·OCV output channels (from vec4
// group `pc.group0`) over every pixel; the host records one dispatch per (chunk, group) and the
// chunks add into `dst` in order. Each invocation owns PX consecutive pixels of one row.
//
// Why the chunks are dispatches and not a loop: lavapipe loads a buffer element with one scalar
// load and a broadcast only when its address is built from push constants and constants alone
// (Mesa's `nir_src_is_always_uniform`; a loop counter or the workgroup id does not qualify), and
// otherwise fetches it lane by lane. With the chunk and group in push constants and every loop
// below unrolled, each weight load is uniform, and only the PX+2 input loads per input row are
// per-lane, each reused by 3·4·OCV FMAs. Nothing that loads sits under a branch, for the same
// reason.
layout(local_size_x = 64, local_size_x_id = 0) in;
layout(constant_id = 1) const uint PX = 4;
layout(constant_id = 2) const uint OCV = 2;
layout(constant_id = 3) const bool RELU = true;
layout(constant_id = 4) const uint CHUNK = 8;

layout(set = 0, binding = 0) readonly buffer Src { float src[]; };
// This dispatch's window of the packed weights (`vgg::ops::pack_conv_weights`):
// [group][channel][ky * 3 + kx], 4 output channels per vec4.
layout(set = 0, binding = 1) uniform Weights { vec4 w[OCV * CHUNK * 9u]; };
layout(set = 0, binding = 2) readonly buffer Bias { vec4 bias[]; };
layout(set = 0, binding = 3) buffer Dst { float dst[]; };

layout(push_constant) uniform Push {
    uint cin;
    uint cout;
    uint width;
    uint height;
    uint ci0;    // first input channel of this dispatch
    uint group0; // first vec4 group of output channels of this dispatch
    // bit 0: the first chunk (start from the bias, and from dst only when bit 2 is set);
    // bit 1: the last chunk (apply the ReLU); bit 2: add the result to what dst holds.
    uint mode;
} pc;

void main() {
    uint img = gl_WorkGroupID.z;
    uint blocks_per_row = (pc.width + PX - 1u) / PX;
    uint block = gl_GlobalInvocationID.x;
    bool in_range = block < blocks_per_row * pc.height;
    // Inactive invocations compute a clamped block and skip only the stores.
    uint y = min(block / blocks_per_row, pc.height - 1u);
    int x0 = int((block % blocks_per_row) * PX);
    uint plane = pc.width * pc.height;
    int w_last = int(pc.width) - 1;

    vec4 acc[OCV * PX];
    [[unroll]] for (uint i = 0u; i < OCV * PX; ++i) {
        acc[i] = vec4(0.0);
    }
    [[unroll]] for (uint c = 0u; c < CHUNK; ++c) {
        // Past the last input channel (a partial chunk) the packed weights are zero and the
        // loads clamped to a channel that exists, so nothing branches.
        uint ci = min(pc.ci0 + c, pc.cin - 1u);
        uint chan = (img * pc.cin + ci) * plane;
        [[unroll]] for (uint ky = 0u; ky < 3u; ++ky) {
            int yy = int(y + ky) - 1;
            bool row_ok = yy >= 0 && yy < int(pc.height);
            uint at = chan + uint(clamp(yy, 0, int(pc.height) - 1)) * pc.width;
            float row[PX + 2u];
            [[unroll]] for (uint j = 0u; j < PX + 2u; ++j) {
                int xx = x0 + int(j) - 1;
                float v = src[at + uint(clamp(xx, 0, w_last))];
                row[j] = (row_ok && xx >= 0 && xx <= w_last) ? v : 0.0;
            }
            [[unroll]] for (uint g = 0u; g < OCV; ++g) {
                uint wat = (g * CHUNK + c) * 9u + ky * 3u;
                vec4 w0 = w[wat];
                vec4 w1 = w[wat + 1u];
                vec4 w2 = w[wat + 2u];
                [[unroll]] for (uint p = 0u; p < PX; ++p) {
                    acc[g * PX + p] += row[p] * w0 + row[p + 1u] * w1 + row[p + 2u] * w2;
                }
            }
        }
    }

    if (!in_range) {
        return;
    }
    bool first = (pc.mode & 1u) != 0u;
    bool last = (pc.mode & 2u) != 0u;
    bool add = !first || (pc.mode & 4u) != 0u;
    [[unroll]] for (uint g = 0u; g < OCV; ++g) {
        vec4 b = first ? bias[pc.group0 + g] : vec4(0.0);
        [[unroll]] for (uint p = 0u; p < PX; ++p) {
            uint x = uint(x0) + p;
            vec4 v = acc[g * PX + p] + b;
            [[unroll]] for (uint c = 0u; c < 4u; ++c) {
                uint co = (pc.group0 + g) * 4u + c;
                if (x < pc.width && co < pc.cout) {
                    uint o = ((img * pc.cout + co) * pc.height + y) * pc.width + x;
                    float r = add ? dst[o] + v[c] : v[c];
                    dst[o] = (RELU && last) ? max(r, 0.0) : r;
                }
            }
        }
    }
}
