#version 460

// The text tower's input: x[t] = token_embedding[ids[t]] + positional_embedding[t], rows of
// `width`. The host has checked every id against the vocabulary.
layout(local_size_x = 256, local_size_x_id = 0) in;

layout(set = 0, binding = 0) readonly buffer Ids { uint ids[]; };
layout(set = 0, binding = 1) readonly buffer Table { float table[]; };          // [vocab][width]
layout(set = 0, binding = 2) readonly buffer Positions { float positions[]; };  // [tokens][width]
layout(set = 0, binding = 3) writeonly buffer X { float x[]; };

layout(push_constant) uniform Push {
    uint tokens;
    uint width;
} pc;

void main() {
    uint step = gl_NumWorkGroups.x * gl_WorkGroupSize.x;
    for (uint i = gl_GlobalInvocationID.x; i < pc.tokens * pc.width; i += step) {
        uint t = i / pc.width;
        x[i] = table[ids[t] * pc.width + i % pc.width] + positions[i];
    }
}
