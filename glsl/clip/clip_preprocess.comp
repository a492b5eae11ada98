#version 460

// CLIP's preprocessing as one separable linear map and its adjoint (`clip::preprocess`, whose
// host side builds the taps): interleaved RGB 0-1 `[h][w][3]` to CLIP's planar input
// `[3][size][size]`, out[c] = (Σ wy·wx·rgb[iy][ix][c] - mean[c]) · inv_std[c]. The taps carry
// the bicubic resize and the centre crop; `rows` holds the y rows' tap offsets then the x rows'.
// With BACKWARD the taps are the transposed ones (for each source pixel, the outputs it fed),
// `src` is the planar gradient and `dst` the interleaved one: the adjoint, the mean dropping out.
layout(local_size_x = 256, local_size_x_id = 0) in;
layout(constant_id = 1) const bool BACKWARD = false;

layout(set = 0, binding = 0) readonly buffer Src { float src[]; };
layout(set = 0, binding = 1) readonly buffer Rows { uint rows[]; };
layout(set = 0, binding = 2) readonly buffer TapIndex { uint tap_index[]; };
layout(set = 0, binding = 3) readonly buffer TapWeight { float tap_weight[]; };
layout(set = 0, binding = 4) writeonly buffer Dst { float dst[]; };

layout(push_constant) uniform Push {
    uint src_width;
    uint src_height;
    uint dst_width;
    uint dst_height;
    uint x_rows; // where the x rows' offsets start in `rows`
    float mean0, mean1, mean2;
    float inv_std0, inv_std1, inv_std2;
} pc;

void main() {
    uint n = 3u * pc.dst_width * pc.dst_height;
    uint step = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    vec3 mean = BACKWARD ? vec3(0.0) : vec3(pc.mean0, pc.mean1, pc.mean2);
    vec3 inv_std = vec3(pc.inv_std0, pc.inv_std1, pc.inv_std2);
    for (uint i = gl_GlobalInvocationID.x; i < n; i += step) {
        uint c, y, x;
        if (BACKWARD) {
            c = i % 3u;
            x = (i / 3u) % pc.dst_width;
            y = i / (3u * pc.dst_width);
        } else {
            c = i / (pc.dst_width * pc.dst_height);
            y = (i / pc.dst_width) % pc.dst_height;
            x = i % pc.dst_width;
        }
        float acc = 0.0;
        for (uint ty = rows[y]; ty < rows[y + 1u]; ++ty) {
            uint sy = tap_index[ty];
            float row = 0.0;
            for (uint tx = rows[pc.x_rows + x]; tx < rows[pc.x_rows + x + 1u]; ++tx) {
                uint sx = tap_index[tx];
                uint s = BACKWARD ? (c * pc.src_height + sy) * pc.src_width + sx
                                  : (sy * pc.src_width + sx) * 3u + c;
                row += tap_weight[tx] * src[s];
            }
            acc += tap_weight[ty] * row;
        }
        dst[i] = (acc - mean[c]) * inv_std[c];
    }
}
