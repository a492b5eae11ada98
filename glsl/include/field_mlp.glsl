// The field's MLP: LEVELS*FEATURES inputs, HIDDEN ReLU layers of WIDTH, 3 sigmoid outputs, no
// biases (as tiny-cuda-nn). Row-major [out][in] matrices, one after another, from `base`; the
// including shader defines MLP_WEIGHT(i) to read weight i. The encoding and the hidden activations live in per-invocation globals: arrays sized
// by specialization constants cannot be passed to functions in valid SPIR-V.
#ifndef FIELD_MLP_GLSL
#define FIELD_MLP_GLSL

const uint IN_DIM = LEVELS * FEATURES;
// The encoding, padded with zeros to whole fours: the dot products take four terms per loop
// iteration, since lavapipe runs every iteration under a lane mask whose upkeep costs more than
// the multiply-adds. (A row's padding terms read the next row's weights, times zero.) WIDTH is
// a multiple of 16.
const uint IN_PAD = (IN_DIM + 3u) / 4u * 4u;
float x[IN_PAD];
float h[HIDDEN * WIDTH];

// Σ_k MLP_WEIGHT(AT + k·STRIDE) · V[BASE + k] over N terms, N a multiple of 4, into ACC.
#define MLP_DOT(ACC, AT, STRIDE, V, BASE, N)                                                  \
    for (uint k_ = 0u; k_ < (N); k_ += 4u) {                                                   \
        ACC += MLP_WEIGHT((AT) + k_ * (STRIDE)) * V[(BASE) + k_]                                \
            + MLP_WEIGHT((AT) + (k_ + 1u) * (STRIDE)) * V[(BASE) + k_ + 1u]                     \
            + MLP_WEIGHT((AT) + (k_ + 2u) * (STRIDE)) * V[(BASE) + k_ + 2u]                     \
            + MLP_WEIGHT((AT) + (k_ + 3u) * (STRIDE)) * V[(BASE) + k_ + 3u];                    \
    }

vec3 mlp_forward(uint base) {
    uint w = base;
    for (uint o = 0u; o < WIDTH; ++o) {
        float acc = 0.0;
        MLP_DOT(acc, w + o * IN_DIM, 1u, x, 0u, IN_PAD)
        h[o] = max(acc, 0.0);
    }
    w += WIDTH * IN_DIM;
    for (uint layer = 1u; layer < HIDDEN; ++layer) {
        for (uint o = 0u; o < WIDTH; ++o) {
            float acc = 0.0;
            MLP_DOT(acc, w + o * WIDTH, 1u, h, (layer - 1u) * WIDTH, WIDTH)
            h[layer * WIDTH + o] = max(acc, 0.0);
        }
        w += WIDTH * WIDTH;
    }
    vec3 z = vec3(0.0);
    for (uint i = 0u; i < WIDTH; ++i) {
        float hv = h[(HIDDEN - 1u) * WIDTH + i];
        z += vec3(MLP_WEIGHT(w + i), MLP_WEIGHT(w + WIDTH + i), MLP_WEIGHT(w + 2u * WIDTH + i)) * hv;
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
