#version 460
#extension GL_EXT_control_flow_attributes : require

// The matting Laplacian L of the content view c applied to each colour channel of z, matrix-free
// (Levin et al. 2008, 3×3 windows): per window k containing pixel i, with the window's μ_k
// and whitening M_k from `matting_stats.comp` ((Σ_k + ε/9·I)⁻¹ = M_kᵀ M_k) and the whitened
// colours w_j = M_k (c_j − μ_k),
//   (L z)_i = Σ_k z_i − z̄_k − w_iᵀ v_k,   v_k = (1/9) Σ_{j∈k} w_j z_jᵀ,
// which is Σ_k Σ_{j∈k} (δ_ij − (1 + (c_i − μ_k)ᵀ (Σ_k + ε/9·I)⁻¹ (c_j − μ_k)) / 9) z_j. Writes
// grad (+)= scale·(L z) and terms = z·(L z), whose sum is Σ_ch z_chᵀ L z_ch. Each invocation
// revisits the ≤ 9 windows of its pixel, so one pass needs no per-window buffer.
layout(local_size_x = 256, local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer Content { float content[]; }; // [H][W][3]
layout(set = 0, binding = 1) readonly buffer Stats { float stats[]; }; // [H][W][μ 3, M 6]
layout(set = 0, binding = 2) readonly buffer Z { float z[]; }; // [H][W][3]
layout(set = 0, binding = 3) buffer Grad { float grad[]; }; // [H][W][3]
layout(set = 0, binding = 4) writeonly buffer Terms { float terms[]; }; // [H][W][3]

layout(push_constant) uniform Push {
    uint width;
    uint height;
    float scale;
    uint accumulate;
} pc;

vec3 load3(uint x, uint y, bool of_z) {
    uint i = (y * pc.width + x) * 3u;
    return of_z ? vec3(z[i], z[i + 1u], z[i + 2u])
                : vec3(content[i], content[i + 1u], content[i + 2u]);
}

void main() {
    uint n = pc.width * pc.height;
    uint stride = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    for (uint p = gl_GlobalInvocationID.x; p < n; p += stride) {
        uint x = p % pc.width;
        uint y = p / pc.width;
        vec3 ci = load3(x, y, false);
        vec3 zi = load3(x, y, true);
        vec3 lz = vec3(0.0);
        [[dont_unroll]] for (uint k = 0u; k < 9u; k++) {
            // Window centres (x + dx, y + dy), dx, dy ∈ {-1, 0, 1}, whose window is inside.
            int cx = int(x) + int(k % 3u) - 1;
            int cy = int(y) + int(k / 3u) - 1;
            if (cx < 1 || cy < 1 || cx + 1 >= int(pc.width) || cy + 1 >= int(pc.height)) {
                continue;
            }
            uint s = (uint(cy) * pc.width + uint(cx)) * 9u;
            vec3 mean = vec3(stats[s], stats[s + 1u], stats[s + 2u]);
            // Columns of the lower-triangular M: (m00, m10, m20), (0, m11, m21), (0, 0, m22).
            mat3 whiten = mat3(stats[s + 3u], stats[s + 4u], stats[s + 6u],
                               0.0, stats[s + 5u], stats[s + 7u],
                               0.0, 0.0, stats[s + 8u]);
            vec3 z_mean = vec3(0.0);
            mat3 v = mat3(0.0); // column ch: Σ_j w_j z_j[ch]
            for (uint j = 0u; j < 9u; j++) {
                uint jx = uint(cx) + j % 3u - 1u;
                uint jy = uint(cy) + j / 3u - 1u;
                vec3 zj = load3(jx, jy, true);
                z_mean += zj;
                v += outerProduct(whiten * (load3(jx, jy, false) - mean), zj);
            }
            // Component ch of w_i·v: w_iᵀ v_ch.
            lz += zi - z_mean / 9.0 - (whiten * (ci - mean)) * v / 9.0;
        }
        for (uint ch = 0u; ch < 3u; ch++) {
            uint i = p * 3u + ch;
            float g = pc.scale * lz[ch];
            grad[i] = pc.accumulate != 0u ? grad[i] + g : g;
            terms[i] = zi[ch] * lz[ch];
        }
    }
}
