#version 460
#extension GL_EXT_buffer_reference : require
#extension GL_EXT_buffer_reference_uvec2 : require

// Input transform of the Winograd convolution F(m×m, 3×3), m = TILE (2 or 4; Lavin and Gray,
// "Fast Algorithms for Convolutional Neural Networks", 2016): each (m+2)×(m+2) input patch d,
// at stride m and zero padded by one pixel, becomes Bᵀ d B, (m+2)² values, one per "frequency"
// ξ. Invocation (t, c) transforms tile t of the chunk (tiles `first` … `first + count − 1` of
// the batch, counted image by image, row by row) in channel c and writes `tiles[ξ][c][t]`,
// `stride` tiles per row; tiles from `count` to `stride` are written as zeros, for the GEMM's
// padding lanes.
//
// The buffers are read and written through their device addresses: lavapipe (Mesa 25.0) turns an
// SSBO access whose address differs across lanes into a loop over the lanes with two branches
// each, and a pointer access into one gather or scatter instruction (README, "The VGG-19 loss
// network"). The bindings are still declared, so that the recorder orders and holds the buffers,
// and every index is clamped to the bound window.
layout(local_size_x = 64, local_size_x_id = 0) in;
layout(constant_id = 1) const uint TILE = 2;
const uint P = TILE + 2u;

layout(set = 0, binding = 0) readonly buffer Src { float src[]; };
layout(set = 0, binding = 1) writeonly buffer Tiles { float tiles[]; };

layout(buffer_reference, std430, buffer_reference_align = 4) readonly buffer SrcPtr { float v[]; };
layout(buffer_reference, std430, buffer_reference_align = 4) writeonly buffer TilesPtr {
    float v[];
};

layout(push_constant) uniform Push {
    uvec2 src_address;
    uvec2 tiles_address;
    uint channels;
    uint width;
    uint height;
    uint first;
    uint count;
    uint stride;
} pc;

// Bᵀ of F(2×2, 3×3) and of F(4×4, 3×3) (Lavin and Gray's), row-major. The compiler drops the
// products by 0 and ±1 once TILE is specialised and the loops unrolled.
const float BT2[16] = float[16](1, 0, -1, 0, 0, 1, 1, 0, 0, -1, 1, 0, 0, 1, 0, -1);
const float BT4[36] = float[36](4, 0, -5, 0, 1, 0, 0, -4, -4, 1, 1, 0, 0, 4, -4, -1, 1, 0,
                                0, -2, -1, 2, 1, 0, 0, 2, -1, -2, 1, 0, 0, 4, 0, -5, 0, 1);

float bt(uint i, uint j) {
    return TILE == 4u ? BT4[i * 6u + j] : BT2[i * 4u + j];
}

void main() {
    uint t = gl_GlobalInvocationID.x;
    uint c = gl_GlobalInvocationID.y;
    if (t >= pc.stride || c >= pc.channels) {
        return;
    }
    SrcPtr s = SrcPtr(pc.src_address);
    TilesPtr d = TilesPtr(pc.tiles_address);
    uint tiles_x = (pc.width + TILE - 1u) / TILE;
    uint per_image = tiles_x * ((pc.height + TILE - 1u) / TILE);
    bool live = t < pc.count;
    uint n = pc.first + min(t, pc.count - 1u);
    uint image = n / per_image;
    uint tile = n % per_image;
    int y0 = int((tile / tiles_x) * TILE) - 1;
    int x0 = int((tile % tiles_x) * TILE) - 1;
    uint plane = (image * pc.channels + c) * pc.width * pc.height;
    uint last = uint(src.length()) - 1u;

    float p[P * P];
    for (uint r = 0u; r < P; ++r) {
        int y = y0 + int(r);
        bool row_ok = live && y >= 0 && y < int(pc.height);
        uint row = plane + uint(clamp(y, 0, int(pc.height) - 1)) * pc.width;
        for (uint k = 0u; k < P; ++k) {
            int x = x0 + int(k);
            float v = s.v[min(row + uint(clamp(x, 0, int(pc.width) - 1)), last)];
            p[r * P + k] = (row_ok && x >= 0 && x < int(pc.width)) ? v : 0.0;
        }
    }
    // q = Bᵀ p, then q B.
    float q[P * P];
    for (uint i = 0u; i < P; ++i) {
        for (uint k = 0u; k < P; ++k) {
            float sum = 0.0;
            for (uint j = 0u; j < P; ++j) {
                sum += bt(i, j) * p[j * P + k];
            }
            q[i * P + k] = sum;
        }
    }
    uint at = c * pc.stride + t;
    uint step = pc.channels * pc.stride;
    uint end = uint(tiles.length()) - 1u;
    for (uint i = 0u; i < P; ++i) {
        for (uint k = 0u; k < P; ++k) {
            float sum = 0.0;
            for (uint j = 0u; j < P; ++j) {
                sum += q[i * P + j] * bt(k, j);
            }
            d.v[min(at + (i * P + k) * step, end)] = sum;
        }
    }
}
