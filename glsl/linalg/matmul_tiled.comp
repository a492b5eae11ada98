#version 460

// C[M,N] (+)= op(A)[M,K] · op(B)[K,N], all row-major and packed. Each workgroup computes a
// BM×BN block of C through shared-memory tiles of depth TK; each thread owns TM×TN outputs spread
// at workgroup-size strides so that loads, shared reads and stores stay contiguous across threads.
layout(local_size_x = 16, local_size_y = 16, local_size_x_id = 0, local_size_y_id = 1) in;
layout(constant_id = 2) const uint TM = 4;
layout(constant_id = 3) const uint TN = 4;
layout(constant_id = 4) const uint TK = 16;
layout(constant_id = 5) const bool TRANS_A = false;
layout(constant_id = 6) const bool TRANS_B = false;

layout(set = 0, binding = 0) readonly buffer A { float a[]; };
layout(set = 0, binding = 1) readonly buffer B { float b[]; };
layout(set = 0, binding = 2) buffer C { float c[]; };

layout(push_constant) uniform Push {
    uint m;
    uint n;
    uint k;
    uint accumulate; // 1: C += A·B (gradient accumulation), 0: C = A·B
} pc;

const uint WX = gl_WorkGroupSize.x;
const uint WY = gl_WorkGroupSize.y;
const uint BM = WY * TM;
const uint BN = WX * TN;

shared float tile_a[TK * BM]; // [kk][row]
shared float tile_b[TK * BN]; // [kk][col]

float load_a(uint row, uint kk) {
    if (row >= pc.m || kk >= pc.k) {
        return 0.0;
    }
    return TRANS_A ? a[kk * pc.m + row] : a[row * pc.k + kk];
}

float load_b(uint kk, uint col) {
    if (kk >= pc.k || col >= pc.n) {
        return 0.0;
    }
    return TRANS_B ? b[col * pc.k + kk] : b[kk * pc.n + col];
}

void main() {
    uint tx = gl_LocalInvocationID.x;
    uint ty = gl_LocalInvocationID.y;
    uint tid = ty * WX + tx;
    uint threads = WX * WY;
    uint row0 = gl_WorkGroupID.y * BM;
    uint col0 = gl_WorkGroupID.x * BN;

    float acc[TM * TN];
    for (uint i = 0u; i < TM * TN; ++i) {
        acc[i] = 0.0;
    }

    for (uint k0 = 0u; k0 < pc.k; k0 += TK) {
        // Walk each tile in the order its source is contiguous in memory.
        for (uint i = tid; i < TK * BM; i += threads) {
            uint r = TRANS_A ? i % BM : i / TK;
            uint kk = TRANS_A ? i / BM : i % TK;
            tile_a[kk * BM + r] = load_a(row0 + r, k0 + kk);
        }
        for (uint i = tid; i < TK * BN; i += threads) {
            uint col = TRANS_B ? i / TK : i % BN;
            uint kk = TRANS_B ? i % TK : i / BN;
            tile_b[kk * BN + col] = load_b(k0 + kk, col0 + col);
        }
        barrier();
        for (uint kk = 0u; kk < TK; ++kk) {
            for (uint i = 0u; i < TM; ++i) {
                float av = tile_a[kk * BM + ty + i * WY];
                for (uint j = 0u; j < TN; ++j) {
                    acc[i * TN + j] += av * tile_b[kk * BN + tx + j * WX];
                }
            }
        }
        barrier();
    }

    for (uint i = 0u; i < TM; ++i) {
        uint row = row0 + ty + i * WY;
        for (uint j = 0u; j < TN; ++j) {
            uint col = col0 + tx + j * WX;
            if (row < pc.m && col < pc.n) {
                uint at = row * pc.n + col;
                c[at] = pc.accumulate != 0u ? c[at] + acc[i * TN + j] : acc[i * TN + j];
            }
        }
    }
}
