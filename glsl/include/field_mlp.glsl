// The field's MLP: LEVELS*FEATURES inputs, HIDDEN ReLU layers of WIDTH, 3 sigmoid outputs, no
// biases (as tiny-cuda-nn). Row-major [out][in] matrices, one after another, from `base`, read
// from the including shader's uniform block `mlp_w` (vec4s). The encoding and the hidden
// activations live in per-invocation globals: arrays sized by specialization constants cannot
// be passed to functions in valid SPIR-V.
//
// Every product walks the matrices by rows, four weights at a time (MLP_ROW_BEGIN/END), also in
// the backward pass, where a column's dot product becomes a sum of scaled rows: so that with
// SHARED_MLP (one MLP for every sample of the subgroup, rows starting at multiples of 4) the 8
// lanes of each subgroup octet fetch 8 distinct vec4s of a row and hand them round with
// subgroupBroadcast, instead of each lane gathering every weight itself, which is what lavapipe
// makes of a uniform-block read whose address it cannot prove uniform (see conv3x3.comp).
#ifndef FIELD_MLP_GLSL
#define FIELD_MLP_GLSL

const uint IN_DIM = LEVELS * FEATURES;
// The encoding, padded with zeros to whole fours. (A row's padding terms read the next row's
// weights, times zero; in the backward pass they land in padding slots nothing reads.) WIDTH
// is a multiple of 16.
const uint IN_PAD = (IN_DIM + 3u) / 4u * 4u;
float x[IN_PAD];
float h[HIDDEN * WIDTH];

// Weight i of the MLP block, at any alignment.
#define MLP_WEIGHT(i) mlp_w[(i) >> 2][(i) & 3u]

// MLP_ROW_BEGIN(AT, N) … MLP_ROW_END visits the N weights (N a multiple of 4) from weight AT in
// fours: inside, `q_` numbers the four and `wv_` holds weights AT + 4·q_ … AT + 4·q_ + 3. With
// SHARED_MLP, AT must be a multiple of 4 and every lane of the subgroup must reach the row with
// the same AT and N, in uniform control flow.
#ifdef SHARED_MLP
#define MLP_ROW_BEGIN(AT, N)                                                                   \
    for (uint f_ = 0u; f_ < (N) / 4u; f_ += 8u) {                                              \
        vec4 mine_ = mlp_w[((AT) >> 2) + min(f_ + gl_SubgroupInvocationID % 8u, (N) / 4u - 1u)]; \
        for (uint j_ = 0u; j_ < 8u; ++j_) {                                                    \
            uint q_ = f_ + j_;                                                                 \
            vec4 wv_ = subgroupBroadcast(mine_, j_);                                           \
            if (q_ < (N) / 4u) {
#define MLP_ROW_END \
            }       \
        }           \
    }
#else
#define MLP_ROW_BEGIN(AT, N)                                                                   \
    for (uint q_ = 0u; q_ < (N) / 4u; ++q_) {                                                  \
        uint at_ = (AT) + 4u * q_;                                                             \
        vec4 wv_ = vec4(MLP_WEIGHT(at_), MLP_WEIGHT(at_ + 1u), MLP_WEIGHT(at_ + 2u),           \
                        MLP_WEIGHT(at_ + 3u));                                                 \
        {
#define MLP_ROW_END \
        }           \
    }
#endif

// ACC += the row of N weights from AT · V[BASE …].
#define MLP_DOT(ACC, AT, V, BASE, N)                                                           \
    MLP_ROW_BEGIN(AT, N)                                                                       \
    uint b_ = (BASE) + 4u * q_;                                                                \
    ACC += dot(wv_, vec4(V[b_], V[b_ + 1u], V[b_ + 2u], V[b_ + 3u]));                          \
    MLP_ROW_END

// OUT[…] += S · the row of N weights from AT (a column product, one row at a time).
#define MLP_AXPY(OUT, AT, S, N)                                                                \
    MLP_ROW_BEGIN(AT, N)                                                                       \
    uint b_ = 4u * q_;                                                                         \
    OUT[b_] += wv_.x * (S);                                                                    \
    OUT[b_ + 1u] += wv_.y * (S);                                                               \
    OUT[b_ + 2u] += wv_.z * (S);                                                               \
    OUT[b_ + 3u] += wv_.w * (S);                                                               \
    MLP_ROW_END

vec3 mlp_forward(uint base) {
    uint w = base;
    for (uint o = 0u; o < WIDTH; ++o) {
        float acc = 0.0;
        MLP_DOT(acc, w + o * IN_DIM, x, 0u, IN_PAD)
        h[o] = max(acc, 0.0);
    }
    w += WIDTH * IN_DIM;
    for (uint layer = 1u; layer < HIDDEN; ++layer) {
        for (uint o = 0u; o < WIDTH; ++o) {
            float acc = 0.0;
            MLP_DOT(acc, w + o * WIDTH, h, (layer - 1u) * WIDTH, WIDTH)
            h[layer * WIDTH + o] = max(acc, 0.0);
        }
        w += WIDTH * WIDTH;
    }
    vec3 z = vec3(0.0);
    for (uint c = 0u; c < 3u; ++c) {
        float acc = 0.0;
        MLP_DOT(acc, w + c * WIDTH, h, (HIDDEN - 1u) * WIDTH, WIDTH)
        z[c] = acc;
    }
    return z;
}

void encode(uint region, vec2 uv) {
    for (uint l = 0u; l < LEVELS; ++l) {
        uint entry[4];
        float weight[4];
        grid_corners(region * LEVELS + l, uv, entry, weight);
        for (uint f = 0u; f < FEATURES; ++f) {
            float acc = 0.0;
            for (uint k = 0u; k < 4u; ++k) {
                acc += weight[k] * params[entry[k] * FEATURES + f];
            }
            x[l * FEATURES + f] = acc;
        }
    }
    for (uint i = IN_DIM; i < IN_PAD; ++i) {
        x[i] = 0.0;
    }
}

#endif
