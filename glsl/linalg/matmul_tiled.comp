#version 460
// variant: LONG_K
#ifdef LONG_K
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_ballot : require
#extension GL_EXT_shader_atomic_float : require
#endif

// C[M,N] (+)= op(A)[M,K] · op(B)[K,N], all row-major and packed; a batch of such products (the
// dispatch's z, one per attention head) lies packed one after another in each of A, B and C.
// Each workgroup computes a
// BM×BN block of C through shared-memory tiles of depth TK; each thread owns a 4×4 block of C and
// reads its operands as vec4s (4 rows of A, 4 columns of B per k), the load width CPU drivers such
// as lavapipe and GPUs both handle best.
//
// LONG_K is the build for few outputs and a long K (the field's weight gradients: 64×64 outputs
// summed over 16k samples), on CPU drivers. There the tiled build has only a handful of
// workgroups to spread over the cores, and lavapipe turns every shared-memory read whose address
// differs across lanes into a gather, two vec4 gathers per 16 multiply-adds. In LONG_K a
// workgroup is one subgroup that owns ROWS rows and 4 columns per lane, over a chunk of KCHUNK of
// K (the dispatch's z is batch × chunk): per k, lanes 0..ROWS-1 each fetch one row's A and
// broadcast it, and each lane gathers its 4 B values, so one scalar and one vec4 gather feed
// 4·ROWS multiply-adds. The chunks' sums meet in C by float atomics, so it always accumulates.
layout(local_size_x = 16, local_size_y = 16, local_size_x_id = 0, local_size_y_id = 1) in;
layout(constant_id = 2) const uint TK = 16;
layout(constant_id = 3) const bool TRANS_A = false;
layout(constant_id = 4) const bool TRANS_B = false;
layout(constant_id = 5) const uint ROWS = 8;
layout(constant_id = 6) const uint KCHUNK = 1024;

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
const uint BM = WY * 4u;
const uint BN = WX * 4u;

#ifndef LONG_K
shared vec4 tile_a[TK * WY]; // [kk][row / 4]
shared vec4 tile_b[TK * WX]; // [kk][col / 4]
#endif

float load_a(uint a0, uint row, uint kk) {
    if (row >= pc.m || kk >= pc.k) {
        return 0.0;
    }
    return a[a0 + (TRANS_A ? kk * pc.m + row : row * pc.k + kk)];
}

float load_b(uint b0, uint kk, uint col) {
    if (kk >= pc.k || col >= pc.n) {
        return 0.0;
    }
    return b[b0 + (TRANS_B ? col * pc.k + kk : kk * pc.n + col)];
}

#ifdef LONG_K
void main() {
    uint chunks = (pc.k + KCHUNK - 1u) / KCHUNK;
    uint batch = gl_WorkGroupID.z / chunks;
    uint k0 = (gl_WorkGroupID.z % chunks) * KCHUNK;
    uint k1 = min(pc.k, k0 + KCHUNK);
    uint a0 = batch * pc.m * pc.k;
    uint b0 = batch * pc.k * pc.n;
    uint c0 = batch * pc.m * pc.n;
    uint row0 = gl_WorkGroupID.y * ROWS;
    uint col0 = gl_GlobalInvocationID.x * 4u;
    // Every lane of the workgroup shares the rows, so each subgroup's first ROWS lanes fetch
    // them for it (the host makes the workgroup one subgroup, at least ROWS wide); lanes past
    // ROWS fetch a row again. Rows and columns past the matrix read zero.
    uint my_row = row0 + gl_SubgroupInvocationID % ROWS;

    vec4 acc[ROWS]; // acc[r]: row row0 + r, columns col0..col0 + 3
    for (uint r = 0u; r < ROWS; ++r) {
        acc[r] = vec4(0.0);
    }
    for (uint kk = k0; kk < k1; ++kk) {
        float mine = load_a(a0, my_row, kk);
        vec4 bv = vec4(load_b(b0, kk, col0), load_b(b0, kk, col0 + 1u),
                       load_b(b0, kk, col0 + 2u), load_b(b0, kk, col0 + 3u));
        for (uint r = 0u; r < ROWS; ++r) {
            acc[r] += subgroupBroadcast(mine, r) * bv;
        }
    }
    for (uint r = 0u; r < ROWS; ++r) {
        uint row = row0 + r;
        for (uint j = 0u; j < 4u; ++j) {
            uint col = col0 + j;
            if (row < pc.m && col < pc.n) {
                atomicAdd(c[c0 + row * pc.n + col], acc[r][j]);
            }
        }
    }
}
#else
void main() {
    uint tx = gl_LocalInvocationID.x;
    uint ty = gl_LocalInvocationID.y;
    uint tid = ty * WX + tx;
    uint threads = WX * WY;
    uint row0 = gl_WorkGroupID.y * BM;
    uint col0 = gl_WorkGroupID.x * BN;
    uint batch = gl_WorkGroupID.z;
    uint a0 = batch * pc.m * pc.k;
    uint b0 = batch * pc.k * pc.n;
    uint c0 = batch * pc.m * pc.n;

    mat4 acc = mat4(0.0); // acc[j][i]: row 4*ty+i, column 4*tx+j

    for (uint k0 = 0u; k0 < pc.k; k0 += TK) {
        for (uint i = tid; i < TK * WY; i += threads) {
            uint kk = i / WY;
            uint r = (i % WY) * 4u;
            tile_a[i] = vec4(load_a(a0, row0 + r, k0 + kk), load_a(a0, row0 + r + 1u, k0 + kk),
                             load_a(a0, row0 + r + 2u, k0 + kk),
                             load_a(a0, row0 + r + 3u, k0 + kk));
        }
        for (uint i = tid; i < TK * WX; i += threads) {
            uint kk = i / WX;
            uint col = (i % WX) * 4u;
            tile_b[i] = vec4(load_b(b0, k0 + kk, col0 + col), load_b(b0, k0 + kk, col0 + col + 1u),
                             load_b(b0, k0 + kk, col0 + col + 2u),
                             load_b(b0, k0 + kk, col0 + col + 3u));
        }
        barrier();
        for (uint kk = 0u; kk < TK; ++kk) {
            vec4 av = tile_a[kk * WY + ty];
            vec4 bv = tile_b[kk * WX + tx];
            acc += outerProduct(av, bv);
        }
        barrier();
    }

    for (uint i = 0u; i < 4u; ++i) {
        uint row = row0 + ty * 4u + i;
        for (uint j = 0u; j < 4u; ++j) {
            uint col = col0 + tx * 4u + j;
            if (row < pc.m && col < pc.n) {
                uint at = c0 + row * pc.n + col;
                c[at] = pc.accumulate != 0u ? c[at] + acc[j][i] : acc[j][i];
            }
        }
    }
}
#endif
