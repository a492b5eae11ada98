#version 460
#extension GL_GOOGLE_include_directive : require
#extension GL_EXT_shader_atomic_float : require
// variant: SHARED_MLP
#ifdef SHARED_MLP
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_ballot : require
#endif

// One distillation step per sample, fused: encode, MLP forward, L2 loss against the target colour,
// MLP backward to the encoding, and the scatter of encoding gradients into the grid tables with
// float atomics. With OUTPUT_GRAD the Target buffer holds dL/dcolour per sample instead (deferred
// back-propagation: the stylization losses are computed on the rendered view, and their image
// gradient is pulled back through the field here). The MLP's weight gradients are sums over the batch, so this kernel leaves the
// activations and deltas (layer-major, packed per layer) for GEMMs to reduce.
layout(local_size_x = 64, local_size_x_id = 0) in;
layout(constant_id = 1) const uint LEVELS = 16;
layout(constant_id = 2) const uint FEATURES = 2;
layout(constant_id = 3) const uint WIDTH = 64;
layout(constant_id = 4) const uint HIDDEN = 2;
layout(constant_id = 6) const bool OUTPUT_GRAD = false;

layout(set = 0, binding = 0) readonly buffer Levels { uvec4 levels[]; };
layout(set = 0, binding = 1) readonly buffer Params { float params[]; };
layout(set = 0, binding = 2) readonly buffer Uv { vec2 uv[]; };
layout(set = 0, binding = 3) readonly buffer Region { uint region[]; };
layout(set = 0, binding = 4) readonly buffer Target { float target[]; };
layout(set = 0, binding = 5) buffer Grads { float grads[]; };
// [x: n*IN_DIM][h_0: n*WIDTH]...[h_{HIDDEN-1}: n*WIDTH]
layout(set = 0, binding = 6) writeonly buffer Acts { float acts[]; };
// [d_0: n*WIDTH]...[d_{HIDDEN-1}: n*WIDTH][dz: n*3], deltas of the pre-activations
layout(set = 0, binding = 7) writeonly buffer Deltas { float deltas[]; };
layout(set = 0, binding = 8) writeonly buffer Loss { float loss[]; };
// The MLPs again, through a uniform block: see field_fwd.comp.
layout(constant_id = 5) const uint MLP_VEC4 = 1;
layout(set = 0, binding = 9) uniform Mlp { vec4 mlp_w[MLP_VEC4]; };

layout(push_constant) uniform Push {
    uint n;
    uint mlp_offset;
    uint mlp_stride;
    float loss_scale; // L = loss_scale * sum of squared errors (1 / (3 * batch) for the mean)
} pc;

#include "hash_grid.glsl"
#include "field_mlp.glsl"

void main() {
    // Invocations past the batch train on its last sample and store nothing: with SHARED_MLP
    // every lane takes part in the weight exchange.
    bool in_batch = gl_GlobalInvocationID.x < pc.n;
    uint s = min(gl_GlobalInvocationID.x, pc.n - 1u);
    uint r = region[s];
#ifdef SHARED_MLP
    // One MLP for every sample, whatever the stride says: the octets' fetches assume it.
    uint mlp = 0u;
#else
    uint mlp = r * pc.mlp_stride;
#endif
    vec2 p = uv[s];
    encode(r, p);
    vec3 z = mlp_forward(mlp);
    vec3 y = 1.0 / (1.0 + exp(-z));
    vec3 t = vec3(target[s * 3u], target[s * 3u + 1u], target[s * 3u + 2u]);
    vec3 dz;
    float sample_loss;
    if (OUTPUT_GRAD) {
        // The loss linearised at y: its value is only a diagnostic.
        sample_loss = dot(t, y);
        dz = pc.loss_scale * t * y * (1.0 - y);
    } else {
        vec3 err = y - t;
        sample_loss = dot(err, err);
        dz = pc.loss_scale * 2.0 * err * y * (1.0 - y);
    }
    uint h_base = pc.n * IN_DIM;
    uint dz_base = HIDDEN * pc.n * WIDTH;
    if (in_batch) {
        loss[s] = sample_loss;
        for (uint i = 0u; i < IN_DIM; ++i) {
            acts[s * IN_DIM + i] = x[i];
        }
        for (uint j = 0u; j < HIDDEN * WIDTH; ++j) {
            uint layer = j / WIDTH;
            acts[h_base + layer * pc.n * WIDTH + s * WIDTH + (j % WIDTH)] = h[j];
        }
        deltas[dz_base + s * 3u] = dz.x;
        deltas[dz_base + s * 3u + 1u] = dz.y;
        deltas[dz_base + s * 3u + 2u] = dz.z;
    }

    // Walk the layers backwards; `d` holds the current layer's pre-activation delta. Each
    // column product Σ_o W[o][i]·d[o] is a sum of rows scaled by d[o] (see field_mlp.glsl).
    uint w_out = mlp + WIDTH * IN_DIM + (HIDDEN - 1u) * WIDTH * WIDTH;
    float d[WIDTH];
    for (uint i = 0u; i < WIDTH; ++i) {
        d[i] = 0.0;
    }
    for (uint c = 0u; c < 3u; ++c) {
        MLP_AXPY(d, w_out + c * WIDTH, dz[c], WIDTH)
    }
    for (uint i = 0u; i < WIDTH; ++i) {
        d[i] = h[(HIDDEN - 1u) * WIDTH + i] > 0.0 ? d[i] : 0.0;
    }
    for (uint layer = HIDDEN - 1u; layer > 0u; --layer) {
        if (in_batch) {
            for (uint o = 0u; o < WIDTH; ++o) {
                deltas[layer * pc.n * WIDTH + s * WIDTH + o] = d[o];
            }
        }
        uint w = mlp + WIDTH * IN_DIM + (layer - 1u) * WIDTH * WIDTH;
        float prev[WIDTH];
        for (uint i = 0u; i < WIDTH; ++i) {
            prev[i] = 0.0;
        }
        for (uint o = 0u; o < WIDTH; ++o) {
            MLP_AXPY(prev, w + o * WIDTH, d[o], WIDTH)
        }
        for (uint i = 0u; i < WIDTH; ++i) {
            d[i] = h[(layer - 1u) * WIDTH + i] > 0.0 ? prev[i] : 0.0;
        }
    }
    if (in_batch) {
        for (uint o = 0u; o < WIDTH; ++o) {
            deltas[s * WIDTH + o] = d[o];
        }
    }
    // dL/dencoding, then its scatter into the grid tables.
    float ge[IN_PAD];
    for (uint i = 0u; i < IN_PAD; ++i) {
        ge[i] = 0.0;
    }
    for (uint o = 0u; o < WIDTH; ++o) {
        MLP_AXPY(ge, mlp + o * IN_DIM, d[o], IN_PAD)
    }
    if (!in_batch) {
        return;
    }
    for (uint l = 0u; l < LEVELS; ++l) {
        uint entry[4];
        float weight[4];
        grid_corners(r * LEVELS + l, p, entry, weight);
        for (uint f = 0u; f < FEATURES; ++f) {
            float g = ge[l * FEATURES + f];
            for (uint k = 0u; k < 4u; ++k) {
                atomicAdd(grads[entry[k] * FEATURES + f], weight[k] * g);
            }
        }
    }
}
