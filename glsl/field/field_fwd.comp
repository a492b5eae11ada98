#version 460
#extension GL_GOOGLE_include_directive : require
// variant: SHARED_MLP
#ifdef SHARED_MLP
#extension GL_KHR_shader_subgroup_basic : require
#extension GL_KHR_shader_subgroup_ballot : require
#endif

// Field forward for evaluation and baking: one invocation per sample, encoding and MLP fused.
layout(local_size_x = 64, local_size_x_id = 0) in;
layout(constant_id = 1) const uint LEVELS = 16;
layout(constant_id = 2) const uint FEATURES = 2;
layout(constant_id = 3) const uint WIDTH = 64;
layout(constant_id = 4) const uint HIDDEN = 2;

layout(set = 0, binding = 0) readonly buffer Levels { uvec4 levels[]; };
layout(set = 0, binding = 1) readonly buffer Params { float params[]; };
layout(set = 0, binding = 2) readonly buffer Uv { vec2 uv[]; };
layout(set = 0, binding = 3) readonly buffer Region { uint region[]; };
layout(set = 0, binding = 4) writeonly buffer Rgb { float rgb[]; };
// The MLPs, read through a uniform block, the memory GPUs serve same-offset reads from fastest;
// on lavapipe the SHARED_MLP variant also loads each weight once per subgroup octet (see
// field_mlp.glsl).
layout(constant_id = 5) const uint MLP_VEC4 = 1;
layout(set = 0, binding = 5) uniform Mlp { vec4 mlp_w[MLP_VEC4]; };

layout(push_constant) uniform Push {
    uint n;
    uint mlp_offset;      // float index of the first MLP in Params (the Mlp block starts there)
    uint mlp_stride;      // floats between per-region MLPs; 0 when the MLP is shared
} pc;

#include "hash_grid.glsl"
#include "field_mlp.glsl"

void main() {
    // Invocations past the batch evaluate its last sample and store nothing: with SHARED_MLP
    // every lane takes part in the weight exchange.
    bool in_batch = gl_GlobalInvocationID.x < pc.n;
    uint s = min(gl_GlobalInvocationID.x, pc.n - 1u);
    uint r = region[s];
    encode(r, uv[s]);
#ifdef SHARED_MLP
    // One MLP for every sample, whatever the stride says: the octets' fetches assume it.
    vec3 z = mlp_forward(0u);
#else
    vec3 z = mlp_forward(r * pc.mlp_stride);
#endif
    vec3 y = 1.0 / (1.0 + exp(-z));
    if (in_batch) {
        rgb[s * 3u] = y.x;
        rgb[s * 3u + 1u] = y.y;
        rgb[s * 3u + 2u] = y.z;
    }
}
