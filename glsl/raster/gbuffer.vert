#version 450
// G-buffer vertex stage: scene-local positions through one view-projection matrix.

layout(push_constant) uniform Push {
    mat4 view_proj;
    // Scene-wide id of this draw's first triangle.
    uint triangle_base;
    // Region (texture) id of every triangle in the draw.
    uint region;
} pc;

layout(location = 0) in vec3 position;
layout(location = 1) in vec2 uv;
layout(location = 2) in uint semantic;

layout(location = 0) out vec2 v_uv;
layout(location = 1) flat out uint v_semantic;

void main() {
    v_uv = uv;
    v_semantic = semantic;
    gl_Position = pc.view_proj * vec4(position, 1.0);
}
