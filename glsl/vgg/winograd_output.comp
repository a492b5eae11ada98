#version 460
#extension GL_EXT_buffer_reference : require
#extension GL_EXT_buffer_reference_uvec2 : require

// Output transform of the Winograd convolution F(m×m, 3×3), m = TILE: the (m+2)² products of
// tile t and output channel o become Aᵀ M A, the tile's m×m output pixels, plus the bias and an
// optional ReLU, stored into (or, with `accumulate`, added to) planar `dst` where they lie inside
// the image. Tiles, chunks and pointer accesses as in winograd_input.comp.
layout(local_size_x = 64, local_size_x_id = 0) in;
layout(constant_id = 1) const uint TILE = 2;
layout(constant_id = 2) const bool RELU = true;
const uint P = TILE + 2u;

layout(set = 0, binding = 0) readonly buffer Products { float products[]; };
layout(set = 0, binding = 1) readonly buffer Bias { float bias[]; };
layout(set = 0, binding = 2) buffer Dst { float dst[]; };

layout(buffer_reference, std430, buffer_reference_align = 4) readonly buffer ProductsPtr {
    float v[];
};
layout(buffer_reference, std430, buffer_reference_align = 4) buffer DstPtr { float v[]; };

layout(push_constant) uniform Push {
    uvec2 products_address;
    uvec2 dst_address;
    uint channels;
    uint out_padded;
    uint width;
    uint height;
    uint first;
    uint count;
    uint stride;
    uint accumulate; // 1: dst += result (gradients meeting at a tap), 0: dst = result
} pc;

// Aᵀ of F(2×2, 3×3) and of F(4×4, 3×3), row-major.
const float AT2[8] = float[8](1, 1, 1, 0, 0, 1, -1, -1);
const float AT4[24] = float[24](1, 1, 1, 1, 1, 0, 0, 1, -1, 2, -2, 0, 0, 1, 1, 4, 4, 0,
                                0, 1, -1, 8, -8, 1);

float at(uint i, uint j) {
    return TILE == 4u ? AT4[i * 6u + j] : AT2[i * 4u + j];
}

void main() {
    uint t = gl_GlobalInvocationID.x;
    uint o = gl_GlobalInvocationID.y;
    if (t >= pc.count || o >= pc.channels) {
        return;
    }
    ProductsPtr mp = ProductsPtr(pc.products_address);
    DstPtr dp = DstPtr(pc.dst_address);
    uint last = uint(products.length()) - 1u;
    float m[P * P];
    for (uint k = 0u; k < P * P; ++k) {
        m[k] = mp.v[min((k * pc.out_padded + o) * pc.stride + t, last)];
    }
    // s = Aᵀ m, then s A.
    float s[TILE * P];
    for (uint i = 0u; i < TILE; ++i) {
        for (uint k = 0u; k < P; ++k) {
            float sum = 0.0;
            for (uint j = 0u; j < P; ++j) {
                sum += at(i, j) * m[j * P + k];
            }
            s[i * P + k] = sum;
        }
    }
    uint tiles_x = (pc.width + TILE - 1u) / TILE;
    uint per_image = tiles_x * ((pc.height + TILE - 1u) / TILE);
    uint n = pc.first + t;
    uint image = n / per_image;
    uint tile = n % per_image;
    uint y0 = (tile / tiles_x) * TILE;
    uint x0 = (tile % tiles_x) * TILE;
    float b = bias[o];
    uint end = uint(dst.length()) - 1u;
    for (uint i = 0u; i < TILE; ++i) {
        for (uint k = 0u; k < TILE; ++k) {
            uint y = y0 + i;
            uint x = x0 + k;
            if (y < pc.height && x < pc.width) {
                float v = b;
                for (uint j = 0u; j < P; ++j) {
                    v += s[i * P + j] * at(k, j);
                }
                v = RELU ? max(v, 0.0) : v;
                uint a = min(((image * pc.channels + o) * pc.height + y) * pc.width + x, end);
                dp.v[a] = pc.accumulate != 0u ? dp.v[a] + v : v;
            }
        }
    }
}
