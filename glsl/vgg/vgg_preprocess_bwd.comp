#version 460

// Gradient of `vgg_preprocess_fwd.comp`: planar dL/d(network input) back to interleaved dL/dRGB.
// The channel map is a permutation, so each RGB channel receives exactly one scaled term.
layout(local_size_x = 256, local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer Grad { float grad[]; };
layout(set = 0, binding = 1) writeonly buffer GradRgb { float grad_rgb[]; };

layout(push_constant) uniform Push {
    uint pixels;
    uint images;
    uint source0, source1, source2;
    float scale0, scale1, scale2;
    float offset0, offset1, offset2;
} pc;

void main() {
    uint total = pc.pixels * pc.images;
    uint stride = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    uvec3 source = uvec3(pc.source0, pc.source1, pc.source2);
    vec3 scale = vec3(pc.scale0, pc.scale1, pc.scale2);
    for (uint i = gl_GlobalInvocationID.x; i < total; i += stride) {
        uint img = i / pc.pixels;
        uint p = i % pc.pixels;
        for (uint c = 0u; c < 3u; ++c) {
            grad_rgb[i * 3u + source[c]] = grad[(img * 3u + c) * pc.pixels + p] * scale[c];
        }
    }
}
