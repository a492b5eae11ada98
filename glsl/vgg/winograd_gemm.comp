#version 460
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_ballot : require
#extension GL_EXT_buffer_reference : require
#extension GL_EXT_buffer_reference_uvec2 : require
#extension GL_EXT_shader_explicit_arithmetic_types_int64 : require

// The products of the Winograd convolution (winograd_input.comp), one GEMM per ξ:
// products[ξ][o][t] = Σ_c weights[ξ][c][o] · tiles[ξ][c][t], for `out_padded` output channels
// (a multiple of 8) and `stride` tiles (a multiple of NP). Workgroup (x, y, ξ) is one subgroup;
// each invocation owns NP consecutive tiles of tile group y and the 8 output channels of block
// x, so 8·NP accumulators. The blocks are the fastest-varying index so that consecutive
// workgroups read the same tiles while they are in cache: with the tiles first, a 64→64
// convolution at 256² took twice as long on lavapipe.
//
// Per input channel an invocation loads its NP tile values as NP/2 64-bit words (one gather
// each on lavapipe, half the gathers of f32 loads), and the lanes of each subgroup octet load
// the block's 8 weights, one each, and hand them round with subgroupBroadcast (see
// conv3x3.comp). The accumulators are updated once per KU input channels: on lavapipe every
// write of a loop-carried value is blended with the loop's mask, so a sum of KU products per
// write saves KU − 1 blends. The host requires `channels` to be a multiple of KU. Pointer
// accesses as in winograd_input.comp.
layout(local_size_x = 8, local_size_x_id = 0) in;
layout(constant_id = 1) const uint NP = 8;
layout(constant_id = 2) const uint KU = 4;
// One output channel per lane of an octet: the host's WINOGRAD_CHANNEL_BLOCK.
const uint R = 8u;

layout(set = 0, binding = 0) readonly buffer Tiles { uint64_t tiles[]; };
layout(set = 0, binding = 1) readonly buffer Weights { float weights[]; };
layout(set = 0, binding = 2) writeonly buffer Products { float products[]; };

layout(buffer_reference, std430, buffer_reference_align = 8) readonly buffer TilesPtr {
    uint64_t v[];
};
layout(buffer_reference, std430, buffer_reference_align = 4) readonly buffer WeightsPtr {
    float v[];
};
layout(buffer_reference, std430, buffer_reference_align = 4) writeonly buffer ProductsPtr {
    float v[];
};

layout(push_constant) uniform Push {
    uvec2 tiles_address;
    uvec2 weights_address;
    uvec2 products_address;
    uint channels;
    uint out_padded;
    uint stride;
} pc;

float acc[R * NP];

void main() {
    TilesPtr tp = TilesPtr(pc.tiles_address);
    WeightsPtr wp = WeightsPtr(pc.weights_address);
    ProductsPtr pp = ProductsPtr(pc.products_address);
    uint xi = gl_WorkGroupID.z;
    uint block = gl_WorkGroupID.x;
    uint t0 = (gl_WorkGroupID.y * gl_WorkGroupSize.x + gl_LocalInvocationID.x) * NP;
    // Lanes past the last tile repeat the last NP and store nothing: every lane takes part in
    // the broadcasts.
    bool live = t0 < pc.stride;
    t0 = min(t0, pc.stride - NP);
    uint lane = gl_SubgroupInvocationID % 8u;
    uint tile_word = ((xi * pc.channels) * pc.stride + t0) / 2u;
    uint word_step = pc.stride / 2u;
    uint weight = (xi * pc.channels) * pc.out_padded + block * R + lane;
    uint last_word = uint(tiles.length()) - 1u;
    uint last_weight = uint(weights.length()) - 1u;

    for (uint i = 0u; i < R * NP; ++i) {
        acc[i] = 0.0;
    }
    for (uint c0 = 0u; c0 < pc.channels; c0 += KU) {
        float v[KU * NP];
        float mine[KU];
        for (uint k = 0u; k < KU; ++k) {
            uint c = c0 + k;
            for (uint j = 0u; j < NP / 2u; ++j) {
                uint64_t word = tp.v[min(tile_word + c * word_step + j, last_word)];
                vec2 pair = uintBitsToFloat(unpack32(word));
                v[k * NP + 2u * j] = pair.x;
                v[k * NP + 2u * j + 1u] = pair.y;
            }
            mine[k] = wp.v[min(weight + c * pc.out_padded, last_weight)];
        }
        for (uint r = 0u; r < R; ++r) {
            float w[KU];
            for (uint k = 0u; k < KU; ++k) {
                w[k] = subgroupBroadcast(mine[k], r);
            }
            for (uint j = 0u; j < NP; ++j) {
                float sum = acc[r * NP + j];
                for (uint k = 0u; k < KU; ++k) {
                    sum += w[k] * v[k * NP + j];
                }
                acc[r * NP + j] = sum;
            }
        }
    }
    if (!live) {
        return;
    }
    uint end = uint(products.length()) - 1u;
    for (uint r = 0u; r < R; ++r) {
        uint row = (xi * pc.out_padded + block * R + r) * pc.stride + t0;
        for (uint j = 0u; j < NP; ++j) {
            pp.v[min(row + j, end)] = acc[r * NP + j];
        }
    }
}
