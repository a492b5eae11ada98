#version 460

// Per-window statistics of the content view c for the matting Laplacian (Levin et al. 2008):
// for every 3×3 window k, named by its centre pixel, the mean μ_k of c and the whitening
// M_k = G⁻¹ of the Cholesky factor G·Gᵀ = Σ_k + ε/9·I, with Σ_k the window's 3×3 colour
// covariance (divided by 9), so that (Σ_k + ε/9·I)⁻¹ = M_kᵀ M_k. Computed once per content view; `matting_lz.comp` reads them at every step. Only centres whose window lies
// inside the image have a window; the others get zeros.
layout(local_size_x = 256, local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer Content { float content[]; }; // [H][W][3]
layout(set = 0, binding = 1) writeonly buffer Stats { float stats[]; }; // [H][W][μ 3, M 6]

layout(push_constant) uniform Push {
    uint width;
    uint height;
    float eps;
} pc;

vec3 colour(uint x, uint y) {
    uint i = (y * pc.width + x) * 3u;
    return vec3(content[i], content[i + 1u], content[i + 2u]);
}

void main() {
    uint n = pc.width * pc.height;
    uint stride = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    for (uint p = gl_GlobalInvocationID.x; p < n; p += stride) {
        uint x = p % pc.width;
        uint y = p / pc.width;
        float s[9] = float[9](0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        if (x >= 1u && y >= 1u && x + 1u < pc.width && y + 1u < pc.height) {
            vec3 mean = vec3(0.0);
            for (uint j = 0u; j < 9u; j++) {
                mean += colour(x + j % 3u - 1u, y + j / 3u - 1u);
            }
            mean /= 9.0;
            // Two passes: the covariance of nearly flat windows keeps its precision.
            vec3 diag = vec3(0.0);
            vec3 off = vec3(0.0); // (rg, rb, gb)
            for (uint j = 0u; j < 9u; j++) {
                vec3 d = colour(x + j % 3u - 1u, y + j / 3u - 1u) - mean;
                diag += d * d;
                off += d.xxy * d.yzz;
            }
            float reg = pc.eps / 9.0;
            float a = diag.x / 9.0 + reg, b = off.x / 9.0, c = off.y / 9.0;
            float d = diag.y / 9.0 + reg, e = off.z / 9.0, f = diag.z / 9.0 + reg;
            // In f32 the explicit inverse of a rank-deficient window's matrix (flat, grey or
            // two-coloured: entries up to 9/ε) loses the quadratic forms to cancellation, and its
            // cofactors' determinant can round to zero; Cholesky is stable, and the quadratic
            // forms are taken on whitened colours M·(c − μ). Every pivot of Σ + ε/9·I is at least
            // its least eigenvalue ε/9, so clamping to that only discards rounding.
            float g00 = sqrt(a);
            float g10 = b / g00, g20 = c / g00;
            float g11 = sqrt(max(d - g10 * g10, reg));
            float g21 = (e - g10 * g20) / g11;
            float g22 = sqrt(max(f - g20 * g20 - g21 * g21, reg));
            // M = G⁻¹, lower triangular.
            float m00 = 1.0 / g00, m11 = 1.0 / g11, m22 = 1.0 / g22;
            float m10 = -g10 * m00 * m11;
            float m21 = -g21 * m11 * m22;
            float m20 = -(g20 * m00 + g21 * m10) * m22;
            s = float[9](mean.x, mean.y, mean.z, m00, m10, m11, m20, m21, m22);
        }
        for (uint j = 0u; j < 9u; j++) {
            stats[p * 9u + j] = s[j];
        }
    }
}
