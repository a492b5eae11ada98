#version 460

// Per-window statistics of the content view c for the matting Laplacian (Levin et al. 2008):
// for every 3×3 window k, named by its centre pixel, the mean μ_k of c and the inverse of
// Σ_k + ε/9·I, with Σ_k the window's 3×3 colour covariance (divided by 9). Computed once per
// content view; `matting_lz.comp` reads them at every step. Only centres whose window lies
// inside the image have a window; the others get zeros.
layout(local_size_x = 256, local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer Content { float content[]; }; // [H][W][3]
layout(set = 0, binding = 1) writeonly buffer Stats { float stats[]; }; // [H][W][μ 3, A⁻¹ 6]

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
            // The symmetric inverse by cofactors.
            float c00 = d * f - e * e, c01 = c * e - b * f, c02 = b * e - c * d;
            float c11 = a * f - c * c, c12 = b * c - a * e, c22 = a * d - b * b;
            float inv_det = 1.0 / (a * c00 + b * c01 + c * c02);
            s = float[9](mean.x, mean.y, mean.z, c00 * inv_det, c01 * inv_det, c02 * inv_det,
                         c11 * inv_det, c12 * inv_det, c22 * inv_det);
        }
        for (uint j = 0u; j < 9u; j++) {
            stats[p * 9u + j] = s[j];
        }
    }
}
