#version 460

// Interleaved RGB in 0-1 ([images][pixels][3]) to the network's planar input ([images][3]
// [pixels]): out[c] = rgb[source[c]] * scale[c] + offset[c] (`vgg::weights::ChannelAffine`,
// e.g. BGR, 0-255, minus the mean pixel for the Keras weights).
layout(local_size_x = 256, local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer Rgb { float rgb[]; };
layout(set = 0, binding = 1) writeonly buffer Dst { float dst[]; };

layout(push_constant) uniform Push {
    uint pixels; // per image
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
    vec3 offset = vec3(pc.offset0, pc.offset1, pc.offset2);
    for (uint i = gl_GlobalInvocationID.x; i < total; i += stride) {
        uint img = i / pc.pixels;
        uint p = i % pc.pixels;
        for (uint c = 0u; c < 3u; ++c) {
            dst[(img * 3u + c) * pc.pixels + p] = rgb[i * 3u + source[c]] * scale[c] + offset[c];
        }
    }
}
