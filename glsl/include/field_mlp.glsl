// The field's MLP: LEVELS*FEATURES inputs, HIDDEN ReLU layers of WIDTH, 3 sigmoid outputs, no
// biases (as tiny-cuda-nn). Row-major [out][in] matrices, one after another, from `base`; the
// including shader defines MLP_WEIGHT(i) to read weight i. The encoding and the hidden activations live in per-invocation globals: arrays sized
// by specialization constants cannot be passed to functions in valid SPIR-V.
#ifndef FIELD_MLP_GLSL
#define FIELD_MLP_GLSL

const uint IN_DIM = LEVELS * FEATURES;
float x[IN_DIM];
float h[HIDDEN * WIDTH];

vec3 mlp_forward(uint base) {
    uint w = base;
    for (uint o = 0u; o < WIDTH; ++o) {
        float acc = 0.0;
        for (uint i = 0u; i < IN_DIM; ++i) {
            acc += MLP_WEIGHT(w + o * IN_DIM + i) * x[i];
        }
        h[o] = max(acc, 0.0);
    }
    w += WIDTH * IN_DIM;
    for (uint layer = 1u; layer < HIDDEN; ++layer) {
        for (uint o = 0u; o < WIDTH; ++o) {
            float acc = 0.0;
            for (uint i = 0u; i < WIDTH; ++i) {
                acc += MLP_WEIGHT(w + o * WIDTH + i) * h[(layer - 1u) * WIDTH + i];
            }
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
}

#endif
