#version 460

// CLIP's patch embedding as a matmul operand: row t = 1 + gy·grid + gx of `patches`
// ([tokens][3·p·p], the conv's (channel, ky, kx) order) holds the image's patch (gy, gx), and
// row 0, the class token's, is zero (its embedding is added after). With BACKWARD the gradient
// goes the other way: the patches tile the image without overlap, so each pixel takes exactly
// one patch value.
layout(local_size_x = 256, local_size_x_id = 0) in;
layout(constant_id = 1) const bool BACKWARD = false;

layout(set = 0, binding = 0) readonly buffer Src { float src[]; };
layout(set = 0, binding = 1) writeonly buffer Dst { float dst[]; };

layout(push_constant) uniform Push {
    uint size; // the image's side, a whole number of patches
    uint patch_size; // `patch` is a GLSL keyword
} pc;

void main() {
    uint p = pc.patch_size;
    uint grid = pc.size / p;
    uint cols = 3u * p * p;
    uint n = BACKWARD ? 3u * pc.size * pc.size : (grid * grid + 1u) * cols;
    uint step = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    for (uint i = gl_GlobalInvocationID.x; i < n; i += step) {
        if (BACKWARD) {
            // i indexes the planar [3][size][size] image.
            uint ch = i / (pc.size * pc.size);
            uint y = (i / pc.size) % pc.size;
            uint x = i % pc.size;
            uint t = 1u + (y / p) * grid + x / p;
            dst[i] = src[t * cols + (ch * p + y % p) * p + x % p];
        } else {
            uint t = i / cols;
            uint c = i % cols;
            if (t == 0u) {
                dst[i] = 0.0;
            } else {
                uint gy = (t - 1u) / grid;
                uint gx = (t - 1u) % grid;
                uint ch = c / (p * p);
                uint ky = (c / p) % p;
                uint kx = c % p;
                dst[i] = src[(ch * pc.size + gy * p + ky) * pc.size + gx * p + kx];
            }
        }
    }
}
